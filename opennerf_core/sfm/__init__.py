"""Structure from motion and sparse geometry with pycolmap (COLMAP's bindings), free of ROS.

- :func:`run_sfm` (``mapping``): poses and one shared (or the given) pinhole camera from images alone.
- :func:`triangulate_with_poses` (``triangulation``): sparse points from images with known poses and intrinsics;
  :func:`sparse_depth_maps` (``sparse_depth``) turns them into per-view depth targets (DS-NeRF style);
  :func:`with_stereo_depth` (``stereo``) fills in dense targets between them from rectified stereo pairs (OpenCV);
  :func:`fit_bounding_planes` and :func:`plane_depth_targets` (``bounding_planes``) find the floor and walls among
  those targets and give the masks that lie on them the plane's depth.
- :func:`umeyama`, :func:`align_trajectory` (``alignment``): Sim(3) alignment and the absolute trajectory error.
- :func:`scale_from_depth`, :func:`scale_from_reference` (``scale``): metric scale of an SfM model.
- :func:`write_tum`, :func:`read_tum` (``tum``): TUM trajectory files.

Conventions (``conventions``): the project's pixel centres are at integer coordinates (ROS / OpenCV, as in ``K``);
COLMAP's are at +0.5, so ``cx_colmap = cx + 0.5`` and keypoints convert with ``u = u_colmap - 0.5``. COLMAP stores
world-to-camera poses (``cam_from_world``) of a camera frame that is the optical frame (x right, y down, z forward);
everything here returns camera(optical)-to-world ``[4, 4]`` matrices.

pycolmap is imported only by the modules that run it, so the alignment and TUM helpers load without it.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "SfmError": "errors",
    "TooFewRegisteredError": "errors",
    "SfmOptions": "options",
    "SfmResult": "mapping",
    "run_sfm": "mapping",
    "TriangulatedPoints": "triangulation",
    "triangulate_with_poses": "triangulation",
    "sparse_depth_maps": "sparse_depth",
    "StereoOptions": "stereo",
    "stereo_depth_maps": "stereo",
    "with_stereo_depth": "stereo",
    "BoundingPlaneOptions": "bounding_planes",
    "PlaneTargetOptions": "bounding_planes",
    "fit_bounding_planes": "bounding_planes",
    "plane_depth_targets": "bounding_planes",
    "umeyama": "alignment",
    "align_trajectory": "alignment",
    "AlignmentResult": "alignment",
    "trajectory_extent": "alignment",
    "scale_from_depth": "scale",
    "scale_from_reference": "scale",
    "write_tum": "tum",
    "PosedFrames": "pose_frames",
    "pose_frames_with_sfm": "pose_frames",
    "pose_frames_from_model": "pose_frames",
    "level_rotation": "alignment",
    "relative_rotation_errors_deg": "alignment",
    "read_model": "model_io",
    "registered_images": "model_io",
    "read_tum": "tum",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    # Lazy: `from opennerf_core.sfm import write_tum` must not import pycolmap.
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
