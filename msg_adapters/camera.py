"""sensor_msgs/CameraInfo <-> CameraModel, and undistortion + rectification through OpenCV as ROS's image_proc does
it: the maps of ``cv2.initUndistortRectifyMap`` (``cv2.fisheye.initUndistortRectifyMap`` for ``equidistant``) are
built once per calibration from K, D, R and P, and each image costs one ``cv2.remap``.

Distortion models: ``plumb_bob`` (k1 k2 p1 p2 [k3]), ``rational_polynomial`` (k1 k2 p1 p2 k3 k4 k5 k6) and
``equidistant`` (k1 k2 k3 k4, OpenCV's fisheye model). The rectified image is the image of an ideal pinhole camera
with matrix ``new_K`` (P's left 3x3), rotated by R from the raw camera (R is the identity for a monocular camera);
P's last column (a stereo baseline) does not change the image. Pixel coordinates follow OpenCV/ROS: a pixel's centre
is at integer coordinates (u = column index, v = row index).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from msg_adapters.errors import InvalidCalibrationError, UnsupportedDistortionModelError
from msg_adapters.poses import fill_header, header_dict

DISTORTION_MODELS: dict[str, tuple[int, ...]] = {
    "plumb_bob": (4, 5),
    "rational_polynomial": (8,),
    "equidistant": (4,),
}
"""Supported models -> the coefficient counts each accepts. A D that is empty or all zero means no distortion under
any model name, except ``equidistant``, whose zero coefficients still describe a fisheye (f * theta) lens."""

REMAP_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)
"""Image dtypes ``cv2.remap`` resamples (bool images go through uint8)."""

_POINT_CRITERIA = (3, 100, 1e-10)  # cv2.TERM_CRITERIA_COUNT | EPS: iterate to convergence, not cv2's fixed 5 steps


def _matrix(field: str, values: Any, shape: tuple[int, int]) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.size != shape[0] * shape[1]:
        raise InvalidCalibrationError(field, f"expected {shape[0] * shape[1]} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise InvalidCalibrationError(field, f"expected finite values, got {a.tolist()}")
    return a.reshape(shape)


def _check_focal(field: str, M: np.ndarray) -> None:
    if M[0, 0] <= 0 or M[1, 1] <= 0:
        raise InvalidCalibrationError(
            field, f"expected fx > 0 and fy > 0 (an uncalibrated camera?), got fx={M[0, 0]}, fy={M[1, 1]}"
        )


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One calibrated camera, read from a CameraInfo (image_geometry's ``PinholeCameraModel``). Construction checks
    every field: NaN/inf, focal lengths <= 0, a wrong coefficient count or an unsupported model with non-zero D raise
    a :class:`msg_adapters.errors.CameraModelError` naming the field."""

    K: np.ndarray
    """[3, 3] float64 pinhole matrix of the raw (distorted) image."""
    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    distortion_model: str = "plumb_bob"
    """CameraInfo.distortion_model."""
    D: np.ndarray = None  # type: ignore[assignment]
    """[N] float64 distortion coefficients (empty = none)."""
    R: np.ndarray = None  # type: ignore[assignment]
    """[3, 3] rectification rotation (rectified <- raw camera frame); None or all zero = identity."""
    P: np.ndarray = None  # type: ignore[assignment]
    """[3, 4] projection matrix of the rectified image; None or all zero = [K | 0] (what OpenCV does without P)."""

    def __post_init__(self) -> None:
        K = _matrix("k", self.K, (3, 3))
        _check_focal("k", K)
        width, height = int(self.width), int(self.height)
        if width <= 0 or height <= 0:
            raise InvalidCalibrationError("width/height", f"expected > 0, got {width} x {height}")
        D = np.zeros(0) if self.D is None else np.asarray(self.D, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(D)):
            raise InvalidCalibrationError("d", f"expected finite coefficients, got {D.tolist()}")
        model = str(self.distortion_model)
        if model == "equidistant" or np.any(D != 0.0):
            counts = DISTORTION_MODELS.get(model)
            if counts is None:
                raise UnsupportedDistortionModelError(model, tuple(DISTORTION_MODELS))
            if model == "equidistant" and D.size == 0:
                D = np.zeros(4)
            if D.size not in counts:
                expected = " or ".join(str(c) for c in counts)
                raise InvalidCalibrationError("d", f"distortion_model {model!r} has {expected} coefficients, "
                                                   f"got {D.size}: {D.tolist()}")
        R = np.eye(3) if self.R is None else _matrix("r", self.R, (3, 3))
        if not R.any():
            R = np.eye(3)
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.linalg.det(R) > 0):
            raise InvalidCalibrationError("r", f"expected a rotation matrix (orthonormal, det +1), got {R.tolist()}")
        P = None if self.P is None else _matrix("p", self.P, (3, 4))
        if P is None or not P.any():
            P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        _check_focal("p", P)
        for name, value in (("K", K), ("width", width), ("height", height), ("distortion_model", model), ("D", D),
                            ("R", R), ("P", P)):
            object.__setattr__(self, name, value)

    @property
    def is_distorted(self) -> bool:
        """True when the lens model bends rays: some coefficient is non-zero, or the model is a fisheye."""
        return self.distortion_model == "equidistant" or bool(np.any(self.D != 0.0))

    @property
    def new_K(self) -> np.ndarray:
        """[3, 3] pinhole matrix of the rectified image (P's left 3x3)."""
        return self.P[:, :3].copy()

    @property
    def needs_rectification(self) -> bool:
        """True when the rectified image differs from the raw one (distortion, R not identity or new_K != K)."""
        return (self.is_distorted or not np.allclose(self.R, np.eye(3), rtol=0, atol=1e-12)
                or not np.allclose(self.P[:, :3], self.K, rtol=1e-12, atol=0))

    @property
    def raw_T_rectified(self) -> np.ndarray:
        """[4, 4] pose of the rectified camera frame in the raw camera (optical) frame: ``c2w_rectified =
        c2w_raw @ raw_T_rectified`` (identity unless R rotates)."""
        T = np.eye(4)
        T[:3, :3] = self.R.T
        return T

    @property
    def uses_fisheye(self) -> bool:
        return self.distortion_model == "equidistant"

    def cache_key(self) -> tuple:
        """Identifies the calibration (a stream sends the same one with every image)."""
        return (self.width, self.height, self.distortion_model, self.K.tobytes(), self.D.tobytes(), self.R.tobytes(),
                self.P[:, :3].tobytes())


def camera_info_to_intrinsics(msg: Any) -> CameraModel:
    """sensor_msgs/CameraInfo -> CameraModel; a :class:`msg_adapters.errors.CameraModelError` names a bad field."""
    r, p = getattr(msg, "r", None), getattr(msg, "p", None)
    return CameraModel(
        K=msg.k, width=int(msg.width), height=int(msg.height), distortion_model=str(msg.distortion_model), D=msg.d,
        R=None if r is None or len(r) == 0 else r, P=None if p is None or len(p) == 0 else p,
    )


class RectificationMaps(NamedTuple):
    """Where each rectified pixel reads the raw image, in two encodings of the same map."""

    map_x: np.ndarray
    """[H, W] float32 raw column (nearest-neighbour remaps round it: ids and depth keep their values)."""
    map_y: np.ndarray
    """[H, W] float32 raw row."""
    fixed_xy: np.ndarray
    """[H, W, 2] int16 fixed-point map (cv2.convertMaps): image_proc's fast bilinear remap."""
    fixed_frac: np.ndarray
    """[H, W] uint16 interpolation-table index of the fixed-point map."""
    depth_scale: np.ndarray | None
    """[H, W] float32 rectified z over raw z of the point each rectified pixel sees (None when R is the identity:
    both cameras share the optical axis, so z-depth is unchanged)."""


_MAPS: OrderedDict[tuple, RectificationMaps] = OrderedDict()
_MAPS_SIZE = 8
_MAPS_LOCK = threading.Lock()


def _cv_distortion(model: CameraModel) -> np.ndarray:
    return model.D if model.D.size else np.zeros(5)


def rectification_maps(model: CameraModel) -> RectificationMaps:
    """The undistort-rectify maps of ``model``, built once per calibration (an LRU cache of a few cameras)."""
    import cv2

    key = model.cache_key()
    with _MAPS_LOCK:
        maps = _MAPS.get(key)
        if maps is not None:
            _MAPS.move_to_end(key)
            return maps
    size = (model.width, model.height)
    if model.uses_fisheye:
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(model.K, model.D, model.R, model.new_K, size,
                                                           cv2.CV_32FC1)
    else:
        map_x, map_y = cv2.initUndistortRectifyMap(model.K, _cv_distortion(model), model.R, model.new_K, size,
                                                   cv2.CV_32FC1)
    fixed_xy, fixed_frac = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
    depth_scale = None
    if not np.allclose(model.R, np.eye(3), rtol=0, atol=1e-12):
        # A rectified pixel's ray r (z = 1 in the rectified frame) is R^T r in the raw frame: z_rect = z_raw / (R^T r)_z
        v, u = np.mgrid[0 : model.height, 0 : model.width].astype(np.float64)
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(model.new_K).T
        depth_scale = (1.0 / (rays @ model.R)[..., 2]).astype(np.float32)
    maps = RectificationMaps(map_x, map_y, fixed_xy, fixed_frac, depth_scale)
    with _MAPS_LOCK:
        _MAPS[key] = maps
        while len(_MAPS) > _MAPS_SIZE:
            _MAPS.popitem(last=False)
    return maps


def undistort_image(
    image: np.ndarray, model: CameraModel, interpolation: str = "linear"
) -> tuple[np.ndarray, np.ndarray]:
    """Raw image [H, W(, C)] -> (rectified image of the same shape and dtype, its K [3, 3] = ``model.new_K``).

    ``interpolation="nearest"`` for id images and depth, whose values must not be blended. Pixels that see nothing
    of the raw image are 0 (NaN for float images, as image_geometry does). When the camera needs no rectification
    the input image itself is returned (no copy).
    """
    if interpolation not in ("linear", "nearest"):
        raise ValueError(f"interpolation: expected 'linear' or 'nearest', got {interpolation!r}")
    image = np.asarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and not 1 <= image.shape[2] <= 4):
        raise ValueError(f"image: expected [H, W] or [H, W, C] with C <= 4, got shape {image.shape}")
    if image.shape[0] != model.height or image.shape[1] != model.width:
        raise ValueError(
            f"image: shape {image.shape[:2]} does not match the camera model's height x width "
            f"{model.height} x {model.width}"
        )
    if not model.needs_rectification:
        return image, model.new_K
    import cv2

    is_bool = image.dtype == np.bool_
    src = image.view(np.uint8) if is_bool else image
    if src.dtype.type not in REMAP_DTYPES:
        names = ", ".join(np.dtype(t).name for t in REMAP_DTYPES)
        raise ValueError(f"image: dtype {image.dtype} cannot be rectified; expected bool or one of {names}")
    maps = rectification_maps(model)
    border = float("nan") if src.dtype.kind == "f" else 0
    src = np.ascontiguousarray(src)
    if interpolation == "nearest":
        out = cv2.remap(src, maps.map_x, maps.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=border)
    else:
        out = cv2.remap(src, maps.fixed_xy, maps.fixed_frac, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=border)
    out = out.reshape(image.shape)  # cv2 drops a trailing channel axis of 1
    return (out.view(np.bool_) if is_bool else out), model.new_K


def undistort_depth(depth: np.ndarray, model: CameraModel) -> np.ndarray:
    """Raw depth image [H, W] (uint16 millimetres or float metres, 0/NaN invalid) -> the rectified image's depth:
    nearest-neighbour remap, and z re-measured along the rectified optical axis when R rotates the camera."""
    out, _ = undistort_image(depth, model, interpolation="nearest")
    scale = rectification_maps(model).depth_scale if model.needs_rectification else None
    if scale is None:
        return out
    if out.dtype.kind == "f":
        return (out * scale).astype(out.dtype)
    info = np.iinfo(out.dtype)
    return np.clip(np.rint(out * scale.astype(np.float64)), info.min, info.max).astype(out.dtype)


def _points(uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    if uv.shape[-1:] != (2,):
        raise ValueError(f"uv: expected [..., 2] pixel coordinates, got shape {uv.shape}")
    return uv


def undistort_points(uv: np.ndarray, model: CameraModel) -> np.ndarray:
    """[..., 2] raw (distorted) pixel coordinates -> their coordinates in the rectified image (as
    image_geometry's ``rectifyPoint``: ``cv2.undistortPoints`` with R and P, iterated to convergence)."""
    import cv2

    uv = _points(uv)
    if not model.needs_rectification or uv.size == 0:
        return uv.copy()
    src = uv.reshape(-1, 1, 2)
    if model.uses_fisheye:
        out = cv2.fisheye.undistortPoints(src, model.K, model.D, R=model.R, P=model.new_K, criteria=_POINT_CRITERIA)
    else:
        out = cv2.undistortPoints(src, model.K, _cv_distortion(model), R=model.R, P=model.new_K,
                                  criteria=_POINT_CRITERIA)
    return out.reshape(uv.shape)


def distort_points(uv: np.ndarray, model: CameraModel) -> np.ndarray:
    """[..., 2] rectified pixel coordinates -> where they appear in the raw image (``cv2.projectPoints`` of their
    rays through K and D; NaN for rays that point behind the raw camera)."""
    import cv2

    uv = _points(uv)
    if not model.needs_rectification or uv.size == 0:
        return uv.copy()
    flat = uv.reshape(-1, 2)
    rays = np.concatenate([flat, np.ones((len(flat), 1))], axis=1) @ np.linalg.inv(model.new_K).T  # rectified frame
    rays = rays @ model.R  # raw camera frame (R^T applied to each row)
    zero = np.zeros(3)
    if model.uses_fisheye:
        out, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), zero, zero, model.K, model.D)
    else:
        out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), zero, zero, model.K, _cv_distortion(model))
    out = out.reshape(-1, 2)
    out[rays[:, 2] <= 0] = np.nan
    return out.reshape(uv.shape)


def intrinsics_to_camera_info_dict(
    K: np.ndarray,
    width: int,
    height: int,
    D: np.ndarray | None = None,
    frame_id: str = "",
    stamp_ns: int = 0,
    distortion_model: str = "plumb_bob",
    R: np.ndarray | None = None,
    P: np.ndarray | None = None,
) -> dict:
    """K [3, 3], size and optional D, R [3, 3] and P [3, 4] -> sensor_msgs/CameraInfo dict (defaults: D zeros of the
    model's length, R = identity, P = [K | 0])."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    if D is None:
        d = [0.0] * max(DISTORTION_MODELS.get(distortion_model, (5,)))
    else:
        d = [float(v) for v in np.asarray(D, dtype=np.float64).reshape(-1)]
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    if P is None:
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
    P = np.asarray(P, dtype=np.float64)
    if R.shape != (3, 3) or P.shape != (3, 4):
        raise ValueError(f"R, P: expected shapes (3, 3) and (3, 4), got {R.shape} and {P.shape}")
    return {
        "header": header_dict(stamp_ns, frame_id),
        "height": int(height),
        "width": int(width),
        "distortion_model": distortion_model,
        "d": d,
        "k": K.reshape(-1).tolist(),
        "r": R.reshape(-1).tolist(),
        "p": P.reshape(-1).tolist(),
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def intrinsics_to_camera_info(
    K: np.ndarray,
    width: int,
    height: int,
    D: np.ndarray | None = None,
    frame_id: str = "",
    stamp_ns: int = 0,
    distortion_model: str = "plumb_bob",
    R: np.ndarray | None = None,
    P: np.ndarray | None = None,
) -> Any:
    """K [3, 3], size and optional D, R, P -> rclpy sensor_msgs/CameraInfo (see ``intrinsics_to_camera_info_dict``)."""
    from sensor_msgs.msg import CameraInfo

    d = intrinsics_to_camera_info_dict(K, width, height, D, frame_id, stamp_ns, distortion_model, R, P)
    msg = CameraInfo(height=d["height"], width=d["width"], distortion_model=distortion_model)
    fill_header(msg.header, stamp_ns, frame_id)
    msg.d, msg.k, msg.r, msg.p = d["d"], d["k"], d["r"], d["p"]
    return msg
