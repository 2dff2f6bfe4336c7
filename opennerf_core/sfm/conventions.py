"""Conversions between the project's conventions and COLMAP's.

Pixels: the project (ROS / OpenCV, as in ``K``) puts pixel centres at integer coordinates; COLMAP puts them at
``+0.5`` (the top-left pixel's centre is (0.5, 0.5)). So ``cx_colmap = cx + 0.5``, ``cy_colmap = cy + 0.5`` and a
COLMAP keypoint ``(u, v)`` is the project's ``(u - 0.5, v - 0.5)``. Focal lengths are the same.

Poses: COLMAP stores ``cam_from_world`` (world-to-camera) of a camera frame with x right, y down, z forward, which is
the optical frame of REP 103; the project uses camera(optical)-to-world ``pose_c2w``.
"""

from __future__ import annotations

import numpy as np

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP's pixel-centre coordinate minus the project's (OpenCV's)."""


def K_to_colmap_params(K: np.ndarray, model: str = "PINHOLE") -> list[float]:
    """Project ``K`` [3, 3] -> COLMAP camera parameters of ``model`` (PINHOLE: fx, fy, cx, cy; SIMPLE_PINHOLE:
    f, cx, cy with f the mean of fx and fy), principal point shifted by +0.5."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K: expected a finite [3, 3] pinhole matrix with positive focal lengths, got {K!r}")
    cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
    if model == "PINHOLE":
        return [float(K[0, 0]), float(K[1, 1]), float(cx), float(cy)]
    if model == "SIMPLE_PINHOLE":
        return [float(0.5 * (K[0, 0] + K[1, 1])), float(cx), float(cy)]
    raise ValueError(f"camera model {model!r}: expected PINHOLE or SIMPLE_PINHOLE (given intrinsics are pinhole)")


COLMAP_LENS_MODELS: dict[str, str | None] = {
    "SIMPLE_PINHOLE": None,
    "PINHOLE": None,
    "SIMPLE_RADIAL": "plumb_bob",
    "RADIAL": "plumb_bob",
    "OPENCV": "plumb_bob",
    "FULL_OPENCV": "rational_polynomial",
    "OPENCV_FISHEYE": "equidistant",
}
"""COLMAP camera models read here -> the CameraInfo ``distortion_model`` whose D is the same lens (None: pinhole).
COLMAP defines these distortions as OpenCV does, on the normalised coordinates: SIMPLE_RADIAL's k and RADIAL's
k1, k2 are plumb_bob's k1, k2 with the rest 0; OPENCV is plumb_bob (k1 k2 p1 p2); FULL_OPENCV is
rational_polynomial (k1 k2 p1 p2 k3 k4 k5 k6); OPENCV_FISHEYE is equidistant (k1..k4)."""


def _supported_model(camera) -> str:
    """The camera's model name; ValueError naming it and the supported ones when it is not in
    :data:`COLMAP_LENS_MODELS`."""
    if camera.model_name not in COLMAP_LENS_MODELS:
        raise ValueError(f"COLMAP camera {camera.camera_id}: model {camera.model_name}; expected one of "
                         f"{', '.join(COLMAP_LENS_MODELS)} (undistort the model first, e.g. with `colmap "
                         "image_undistorter`)")
    return camera.model_name


def colmap_camera_distortion(camera) -> tuple[str, np.ndarray] | None:
    """A pycolmap ``Camera`` -> (CameraInfo ``distortion_model``, D) of its lens, or None for a pinhole camera
    (or a lens model whose coefficients are all 0). ValueError for a model not in :data:`COLMAP_LENS_MODELS`."""
    name = _supported_model(camera)
    ros_model = COLMAP_LENS_MODELS[name]
    if ros_model is None:
        return None
    extra = np.asarray(camera.params, dtype=np.float64)[list(camera.extra_params_idxs())]
    if not np.all(np.isfinite(extra)):
        raise ValueError(f"COLMAP camera {camera.camera_id}: distortion {extra.tolist()}; expected finite values")
    if name in ("SIMPLE_RADIAL", "RADIAL"):
        D = np.zeros(5)
        D[: len(extra)] = extra
    else:
        D = extra
    if ros_model != "equidistant" and not D.any():
        return None
    return ros_model, D


def colmap_camera_to_K(camera) -> np.ndarray:
    """A pycolmap ``Camera`` -> the project's ``K`` [3, 3] of its pinhole part (principal point shifted by -0.5);
    its lens distortion, if any, is :func:`colmap_camera_distortion`.

    ValueError for a model not in :data:`COLMAP_LENS_MODELS`, or for focal lengths or a size that are not positive
    and finite (a corrupt model: pycolmap reads what it can, zeros included, without complaint)."""
    _supported_model(camera)
    fx, fy = float(camera.focal_length_x), float(camera.focal_length_y)
    if not (np.isfinite([fx, fy]).all() and fx > 0 and fy > 0 and camera.width > 0 and camera.height > 0):
        raise ValueError(
            f"COLMAP camera {camera.camera_id}: focal lengths {fx:g}, {fy:g} and size {camera.width}x{camera.height};"
            " expected positive values (a truncated or corrupt cameras file?)"
        )
    return np.array(
        [
            [camera.focal_length_x, 0.0, camera.principal_point_x - COLMAP_PIXEL_OFFSET],
            [0.0, camera.focal_length_y, camera.principal_point_y - COLMAP_PIXEL_OFFSET],
            [0.0, 0.0, 1.0],
        ]
    )


def cam_from_world_to_c2w(cam_from_world) -> np.ndarray:
    """A pycolmap ``Rigid3d`` world-to-camera -> [4, 4] camera(optical)-to-world."""
    w2c = np.eye(4)
    w2c[:3, :] = np.asarray(cam_from_world.matrix(), dtype=np.float64)
    return np.linalg.inv(w2c)


def c2w_to_cam_from_world(pose_c2w: np.ndarray):
    """[4, 4] camera(optical)-to-world -> a pycolmap ``Rigid3d`` world-to-camera."""
    import pycolmap

    w2c = np.linalg.inv(np.asarray(pose_c2w, dtype=np.float64))
    return pycolmap.Rigid3d(w2c[:3, :])


def keypoints_from_colmap(uv_colmap: np.ndarray) -> np.ndarray:
    """[N, 2] COLMAP image coordinates -> the project's pixel coordinates."""
    return np.asarray(uv_colmap, dtype=np.float64) - COLMAP_PIXEL_OFFSET
