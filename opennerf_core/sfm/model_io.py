"""Reading COLMAP models (``sparse/0``, binary or text) into the project's conventions."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opennerf_core.sfm.conventions import cam_from_world_to_c2w, colmap_camera_distortion, colmap_camera_to_K
from opennerf_core.sfm.errors import SfmError

MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin")
MODEL_TEXT_FILES = ("cameras.txt", "images.txt", "points3D.txt")


@dataclass
class ModelImage:
    """One registered image of a COLMAP model."""

    name: str
    """The image's name in the model (its path below the model's image folder)."""
    K: np.ndarray
    """[3, 3] intrinsics, project pixel convention."""
    pose_c2w: np.ndarray
    """[4, 4] camera(optical)-to-world."""
    size: tuple[int, int]
    """(width, height) of the camera."""
    distortion: tuple[str, np.ndarray] | None = None
    """The camera's lens as (CameraInfo ``distortion_model``, D), None for a pinhole camera: the image must be
    undistorted with it to be the pinhole image of ``K``."""


def find_model_dir(path: str | Path) -> Path:
    """The folder holding a COLMAP model at or below ``path``: ``path`` itself, ``path/colmap``, ``path/sparse/0``
    or ``path/sparse``; raises SfmError naming what was looked for."""
    path = Path(path)
    for candidate in (path, path / "colmap", path / "sparse" / "0", path / "sparse", path / "colmap" / "sparse" / "0"):
        if all((candidate / f).is_file() for f in MODEL_FILES) or all(
            (candidate / f).is_file() for f in MODEL_TEXT_FILES
        ):
            return candidate
    raise SfmError(f"{path}: no COLMAP model (expected cameras, images and points3D .bin or .txt in {path}, "
                   f"{path}/colmap, {path}/sparse/0 or {path}/sparse)")


def read_model(path: str | Path):
    """A pycolmap Reconstruction from the model at or below ``path`` (see :func:`find_model_dir`); SfmError naming
    the folder when it cannot be read (a truncated cameras.bin included)."""
    import pycolmap

    model_dir = find_model_dir(path)
    try:
        reconstruction = pycolmap.Reconstruction(model_dir)
    except Exception as exc:  # pycolmap raises plain RuntimeErrors for corrupt files
        raise SfmError(f"{model_dir}: cannot read the COLMAP model ({exc})") from None
    if all((model_dir / f).is_file() for f in MODEL_FILES):  # the binary model is the one read
        cameras_bin = model_dir / "cameras.bin"
        # pycolmap reads a truncated cameras.bin without complaint (the missing numbers repeat the last one read):
        # its size must be what its cameras take (a count, then id, model, width, height and the parameters each).
        expected = 8 + sum(24 + 8 * len(c.params) for c in reconstruction.cameras.values())
        if cameras_bin.stat().st_size != expected:
            raise SfmError(f"{model_dir}: cannot read the COLMAP model (cameras.bin is {cameras_bin.stat().st_size} "
                           f"bytes, the {len(reconstruction.cameras)} camera(s) it lists take {expected}: truncated "
                           "or corrupt)")
    return reconstruction


def registered_images(reconstruction, model_dir: str | Path | None = None) -> dict[str, ModelImage]:
    """name -> :class:`ModelImage` for every image of ``reconstruction`` that has a pose; SfmError (naming
    ``model_dir``, the folder it was read from, when given) for a camera that is not a valid pinhole camera."""
    out = {}
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        camera = reconstruction.camera(image.camera_id)
        try:
            K, lens = colmap_camera_to_K(camera), colmap_camera_distortion(camera)
        except ValueError as exc:
            raise SfmError(str(exc) if model_dir is None else f"{model_dir}: {exc}") from None
        out[image.name] = ModelImage(
            name=image.name, K=K, pose_c2w=cam_from_world_to_c2w(image.cam_from_world()),
            size=(int(camera.width), int(camera.height)), distortion=lens,
        )
    return out
