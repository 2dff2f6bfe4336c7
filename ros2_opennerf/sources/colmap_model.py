"""A COLMAP model (``sparse/0``, binary or text, read with pycolmap) with its ``images/`` folder."""

from __future__ import annotations

from pathlib import Path

from opennerf_core.sfm.errors import SfmError
from opennerf_core.sfm.model_io import find_model_dir, read_model, registered_images
from ros2_opennerf.sources.base import FolderFrames, SourceError, make_frame, read_depth_png, read_rgb
from ros2_opennerf.sources.lens import undistort_frame


def is_colmap_folder(path: str | Path) -> bool:
    try:
        find_model_dir(path)
    except SfmError:
        return False
    return True


def read_colmap_folder(path: str | Path, image_dir: str | Path | None = None) -> FolderFrames:
    """The registered images of the model at or below ``path`` (sorted by name), read from ``image_dir`` (default:
    ``images/`` beside ``sparse/``, or in ``path``); optional ``depth/<stem>.png`` (16-bit millimetres)."""
    path = Path(path)
    try:
        model_dir = find_model_dir(path)
        images = registered_images(read_model(model_dir), model_dir)
    except SfmError as exc:
        raise SourceError(str(exc)) from None
    if not images:
        raise SourceError(f"{model_dir}: the COLMAP model has no registered images")
    if image_dir is None:
        candidates = [path / "images", *(p / "images" for p in model_dir.parents)]
        image_dir = next((c for c in candidates if c.is_dir()), None)
        if image_dir is None:
            raise SourceError(f"{path}: no images/ folder beside the COLMAP model {model_dir}")
    image_dir = Path(image_dir)
    depth_dir = image_dir.parent / "depth"
    frames, names, paths = [], [], []
    for i, name in enumerate(sorted(images)):
        image = images[name]
        file = image_dir / name
        if not file.is_file():
            raise SourceError(f"{path}: image {name} of the model is not in {image_dir}")
        rgb = read_rgb(file)
        if rgb.shape[:2] != (image.size[1], image.size[0]):
            raise SourceError(f"{file}: {rgb.shape[1]}x{rgb.shape[0]}, its camera in the model "
                              f"{image.size[0]}x{image.size[1]}")
        depth_file = depth_dir / f"{Path(name).stem}.png"
        depth = read_depth_png(depth_file, rgb.shape[:2]) if depth_file.is_file() else None
        frame = make_frame(i, rgb, K=image.K, pose_c2w=image.pose_c2w, depth=depth)
        frames.append(frame if image.distortion is None else undistort_frame(frame, *image.distortion, where=str(file)))
        names.append(name)
        paths.append(file)
    return FolderFrames(kind="colmap", path=path, frames=frames, names=names, image_paths=paths, image_dir=image_dir,
                        undistorted=any(images[name].distortion is not None for name in names),
                        poses_from="the COLMAP model")
