"""Frames from a camera whose lens bends rays -> the pinhole frames the field trains on, undistorted through OpenCV
as ROS's image_proc does it (:mod:`msg_adapters.camera`): colour bilinear, depth and id images nearest, the same
``K`` (so the undistorted image keeps its focal length and principal point; pixels that see nothing of the raw image
are 0)."""

from __future__ import annotations

import dataclasses

import numpy as np

import msg_adapters
from opennerf_core.sfm import PosedFrames
from opennerf_core.types import Frame
from ros2_opennerf.sources.base import SourceError


def undistort_frame(frame: Frame, distortion_model: str, D: np.ndarray, where: str = "") -> Frame:
    """``frame`` (raw images, its pinhole ``K``) seen through the lens (``distortion_model``, ``D``: CameraInfo's
    names and coefficients) -> the undistorted frame. SourceError naming ``where`` for a lens OpenCV refuses."""
    try:
        camera = msg_adapters.CameraModel(K=frame.K, width=frame.width, height=frame.height,
                                          distortion_model=distortion_model, D=D)
        rgb, K = msg_adapters.undistort_image(frame.rgb, camera)
        images = {
            name: None if value is None else msg_adapters.undistort_depth(value, camera) if "depth" in name
            else msg_adapters.undistort_image(value, camera, interpolation="nearest")[0]
            for name, value in (("depth", frame.depth), ("gt_depth", frame.gt_depth), ("gt_objects", frame.gt_objects),
                                ("gt_parts", frame.gt_parts))
        }
    except (msg_adapters.CameraModelError, ValueError) as exc:
        raise SourceError(f"{where or f'frame {frame.index}'}: cannot undistort with {distortion_model} "
                          f"{np.asarray(D).tolist()}: {exc}") from None
    return dataclasses.replace(frame, rgb=rgb, K=K, **images)


def undistorted(posed: PosedFrames, names: list[str] | None = None) -> PosedFrames:
    """``posed`` with every frame whose camera has a lens (``posed.distortion``) undistorted; ``names`` (the
    frames' names, posed order) name a frame in an error."""
    if not any(lens is not None for lens in posed.distortion):
        return posed
    frames = [frame if lens is None else undistort_frame(frame, *lens, where=names[i] if names else "")
              for i, (frame, lens) in enumerate(zip(posed.frames, posed.distortion, strict=True))]
    return dataclasses.replace(posed, frames=frames, distortion=[None] * len(frames))
