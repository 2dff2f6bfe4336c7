"""Frames without (trusted) poses -> frames posed by structure from motion, in metric scale where possible."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opennerf_core.sfm.alignment import AlignmentResult, align_trajectory, level_rotation
from opennerf_core.sfm.errors import SfmError
from opennerf_core.sfm.mapping import SfmResult, run_sfm
from opennerf_core.sfm.model_io import find_model_dir, read_model, registered_images
from opennerf_core.sfm.options import SfmOptions
from opennerf_core.sfm.scale import scale_from_depth, scale_from_reference
from opennerf_core.types import Frame


@dataclass
class PosedFrames:
    """The frames that got a pose, and how the poses were made."""

    frames: list[Frame]
    """Registered frames (input order) with ``pose_c2w`` and ``K`` from the model."""
    dropped: list[int]
    """Input positions of the frames that got no pose."""
    warning: str
    """One line naming the dropped frames ("" when none were)."""
    scale_source: str
    """"depth" (median ratio of sensor depth to model depth), "reference" (the source's own trajectory), "model"
    (a model read from disk, used as it is) or "none" (arbitrary: distances are in SfM units)."""
    scale: float
    """Factor applied to the model (model units x scale = metres, for "depth" and "reference")."""
    scale_samples: int
    """Depth ratios the scale is the median of (0 unless ``scale_source`` is "depth")."""
    alignment: AlignmentResult | None
    """The posed trajectory against the source's own poses (Sim(3), ATE), where the source had poses."""
    sfm: SfmResult | None
    """The SfM run (None when a model was read from disk)."""
    distortion: list = dataclasses.field(default_factory=list)
    """Per posed frame: None, or the lens (CameraInfo ``distortion_model``, D) the model estimated for its camera;
    such a frame's images are still the raw ones, to be undistorted before use (empty: all pinhole)."""

    def scale_line(self) -> str:
        """One line on the metric scale, for the user."""
        if self.scale_source == "depth":
            return f"metric scale from sensor depth: x{self.scale:.4g} (median of {self.scale_samples} ratios)"
        if self.scale_source == "reference":
            return f"metric scale from the source's own trajectory: x{self.scale:.4g}"
        if self.scale_source == "model":
            return "poses and scale as in the given COLMAP model"
        return ("no depth and no metric trajectory: the scale is arbitrary, distances are in SfM units "
                "(the first two cameras' distance sets it)")


def _finite(a: np.ndarray | None) -> bool:
    return a is not None and bool(np.all(np.isfinite(a)))


def pose_frames_with_sfm(
    frames: Sequence[Frame],
    images: Sequence[str | Path] | None = None,
    names: Sequence[str] | None = None,
    options: SfmOptions | None = None,
    workdir: str | Path | None = None,
    model_dir: str | Path | None = None,
    progress: bool = True,
    level: bool = True,
) -> PosedFrames:
    """Run :func:`run_sfm` on ``frames`` (their images, or the files ``images`` in the same order) and return them
    posed.

    Intrinsics are held fixed when every frame has a finite ``K`` (CameraInfo), else one shared camera is
    estimated. Scale: from the frames' sensor depth when any has depth, else from the frames' own finite poses (a
    reference trajectory such as odometry or TF), else arbitrary. With ``level``, the model is rotated so the
    cameras' mean up direction is world +z (there is no gravity in an SfM model). The transformed model is written
    to ``model_dir`` when given; the frames' own poses, where finite, are the reference the ATE is measured on.
    """
    frames = list(frames)
    if not frames:
        raise SfmError("no frames to pose")
    cameras = np.stack([f.K for f in frames]) if all(_finite(f.K) for f in frames) else None
    result = run_sfm(images if images is not None else [f.rgb for f in frames], cameras, options, workdir=workdir,
                     names=names, progress=progress)
    reg = result.registered
    reference = np.stack([f.pose_c2w for f in frames])
    has_reference = all(_finite(reference[i]) for i in np.flatnonzero(reg))
    scale, samples, source = 1.0, 0, "none"
    if any(f.depth is not None for f in frames):
        scale, samples = scale_from_depth(result.points, result.poses_c2w, [f.depth for f in frames])
        source = "depth"
    elif has_reference and reg.sum() >= 2:
        scale = scale_from_reference(result.poses_c2w[reg], reference[reg])
        source = "reference"
    R = level_rotation(result.poses_c2w[reg]) if level else np.eye(3)
    poses = result.poses_c2w.copy()
    poses[:, :3, 3] = scale * poses[:, :3, 3] @ R.T
    poses[:, :3, :3] = R @ poses[:, :3, :3]
    result.poses_c2w = poses
    result.points = result.points.transformed(scale, R, np.zeros(3))
    if model_dir is not None:
        import pycolmap

        sim = np.concatenate([scale * R, np.zeros((3, 1))], axis=1)
        result.reconstruction.transform(pycolmap.Sim3d(sim))
        result.model_dir = Path(model_dir)
        result.model_dir.mkdir(parents=True, exist_ok=True)
        result.reconstruction.write(result.model_dir)
    alignment = align_trajectory(poses[reg], reference[reg]) if has_reference and reg.sum() >= 3 else None
    posed = [dataclasses.replace(frames[i], pose_c2w=poses[i].copy(), K=result.K[i].copy())
             for i in np.flatnonzero(reg)]
    warning = "; ".join(w for w in (result.dropped_warning(), result.fold_warning()) if w)
    return PosedFrames(frames=posed, dropped=result.dropped, warning=warning, scale_source=source,
                       scale=scale, scale_samples=samples, alignment=alignment, sfm=result,
                       distortion=[result.distortion[i] for i in np.flatnonzero(reg)] if result.distortion else [])


def pose_frames_from_model(frames: Sequence[Frame], names: Sequence[str], model_path: str | Path) -> PosedFrames:
    """Pose ``frames`` (named ``names`` in the model, input order) from a COLMAP model on disk, used as it is
    (``--poses colmap:DIR``); frames the model lacks are dropped."""
    frames = list(frames)
    model = registered_images(read_model(model_path), find_model_dir(model_path))
    if not model:
        raise SfmError(f"{model_path}: the COLMAP model has no registered images")
    posed, dropped, lenses = [], [], []
    for i, (frame, name) in enumerate(zip(frames, names, strict=True)):
        image = model.get(name)
        if image is None:
            dropped.append(i)
            continue
        if image.size != (frame.width, frame.height):
            raise SfmError(f"{model_path}: image {name} is {image.size[0]}x{image.size[1]} in the model but "
                           f"{frame.width}x{frame.height} in the source")
        posed.append(dataclasses.replace(frame, pose_c2w=image.pose_c2w, K=image.K))
        lenses.append(image.distortion)
    if not posed:
        some = ", ".join(sorted(model)[:3])
        raise SfmError(f"{model_path}: none of the source's {len(frames)} images is in the model (model images: "
                       f"{some} ...; source: {', '.join(names[:3])} ...)")
    warning = ""
    if dropped:
        warning = (f"{len(dropped)} of {len(frames)} images are not in the COLMAP model and are dropped: "
                   + ", ".join(names[i] for i in dropped[:20]))
    return PosedFrames(frames=posed, dropped=dropped, warning=warning, scale_source="model", scale=1.0,
                       scale_samples=0, alignment=None, sfm=None, distortion=lenses)
