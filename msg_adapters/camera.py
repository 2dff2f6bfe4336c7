"""sensor_msgs/CameraInfo <-> CameraModel, and undistortion in pure numpy.

Distortion models: ``plumb_bob`` (k1 k2 p1 p2 k3) and ``rational_polynomial`` (k1 k2 p1 p2 k3 k4 k5 k6), as in
OpenCV. Pixel coordinates follow OpenCV/ROS: pixel centres at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_adapters.poses import fill_header, header_dict

DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")
"""Models ``undistort_image`` / ``distort_points`` implement (any model is accepted when D is all zero)."""


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics of one camera, read from a CameraInfo."""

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

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        D = np.zeros(0) if self.D is None else np.asarray(self.D, dtype=np.float64).reshape(-1)
        object.__setattr__(self, "D", D)

    @property
    def is_distorted(self) -> bool:
        """True when some distortion coefficient is non-zero."""
        return bool(np.any(self.D != 0.0))


def camera_info_to_intrinsics(msg: Any) -> CameraModel:
    """sensor_msgs/CameraInfo -> CameraModel; raises ValueError naming a bad field (k, width, height)."""
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)
    if k.size != 9:
        raise ValueError(f"CameraInfo k: expected 9 values, got {k.size}")
    K = k.reshape(3, 3)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"CameraInfo k: expected finite fx > 0 and fy > 0 (an uncalibrated camera?), got {k.tolist()}")
    width, height = int(msg.width), int(msg.height)
    if width <= 0 or height <= 0:
        raise ValueError(f"CameraInfo width/height: expected > 0, got {width} x {height}")
    return CameraModel(K=K, width=width, height=height, distortion_model=str(msg.distortion_model), D=msg.d)


def _coefficients(model: CameraModel) -> np.ndarray:
    """[8] k1 k2 p1 p2 k3 k4 k5 k6 (zero-padded); ValueError for models not implemented."""
    if model.distortion_model not in DISTORTION_MODELS:
        raise ValueError(
            f"distortion_model {model.distortion_model!r} with non-zero D is not supported; "
            f"supported: {', '.join(DISTORTION_MODELS)}"
        )
    coeffs = np.zeros(8)
    n = min(model.D.size, 8)
    coeffs[:n] = model.D[:n]
    return coeffs


def _distort_normalized(x: np.ndarray, y: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted (x, y) -> normalised distorted coordinates (OpenCV model)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = c
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def _to_normalized(uv: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return x, y


def _to_pixels(x: np.ndarray, y: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)


def distort_points(uv: np.ndarray, model: CameraModel) -> np.ndarray:
    """[..., 2] undistorted pixel coordinates -> where they appear in the raw (distorted) image."""
    uv = np.asarray(uv, dtype=np.float64)
    if not model.is_distorted:
        return uv.copy()
    x, y = _to_normalized(uv, model.K)
    return _to_pixels(*_distort_normalized(x, y, _coefficients(model)), model.K)


def undistort_points(uv: np.ndarray, model: CameraModel, iterations: int = 20) -> np.ndarray:
    """[..., 2] raw (distorted) pixel coordinates -> undistorted ones (fixed-point inverse, like cv2)."""
    uv = np.asarray(uv, dtype=np.float64)
    if not model.is_distorted:
        return uv.copy()
    c = _coefficients(model)
    k1, k2, p1, p2, k3, k4, k5, k6 = c
    xd, yd = _to_normalized(uv, model.K)
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (xd - dx) / radial, (yd - dy) / radial
    return _to_pixels(x, y, model.K)


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray, interpolation: str) -> np.ndarray:
    """Sample image [H, W(, C)] at float pixel coords u, v [h, w]; outside the image -> 0."""
    H, W = image.shape[:2]
    if interpolation == "nearest":
        ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        out = image[np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)]
        out[~inside] = 0
        return out
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    if image.ndim == 3:
        fu, fv = fu[..., None], fv[..., None]
    acc = np.zeros(u.shape + image.shape[2:], dtype=np.float64)
    weight_in = np.zeros(u.shape + (1,) * (image.ndim - 2), dtype=np.float64)
    for du, dv, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        uu, vv = u0 + du, v0 + dv
        inside = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
        if image.ndim == 3:
            inside = inside[..., None]
        val = image[np.clip(vv, 0, H - 1), np.clip(uu, 0, W - 1)].astype(np.float64)
        acc += np.where(inside, w * val, 0.0)
        weight_in += np.where(inside, w, 0.0)
    # Pixels whose footprint is mostly outside the raw image become 0 (cv2.remap's constant border).
    acc = np.where(weight_in > 0.5, acc / np.maximum(weight_in, 1e-12), 0.0)
    if np.issubdtype(image.dtype, np.integer):
        info = np.iinfo(image.dtype)
        return np.clip(np.rint(acc), info.min, info.max).astype(image.dtype)
    return acc.astype(image.dtype)


def undistort_image(
    image: np.ndarray, model: CameraModel, interpolation: str = "linear"
) -> tuple[np.ndarray, np.ndarray]:
    """Raw image [H, W(, C)] -> (undistorted image of the same shape and dtype, its K [3, 3]).

    The undistorted image keeps the raw K (like cv2.undistort without a new camera matrix). Use
    ``interpolation="nearest"`` for id images and depth, whose values must not be blended. With all-zero D the
    input image itself is returned (no copy).
    """
    if interpolation not in ("linear", "nearest"):
        raise ValueError(f"interpolation: expected 'linear' or 'nearest', got {interpolation!r}")
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"image: expected [H, W] or [H, W, C], got shape {image.shape}")
    if image.shape[0] != model.height or image.shape[1] != model.width:
        raise ValueError(
            f"image: shape {image.shape[:2]} does not match the camera model's height x width "
            f"{model.height} x {model.width}"
        )
    if not model.is_distorted:
        return image, model.K.copy()
    src = _remap_for(model)
    return _sample(image, src[..., 0], src[..., 1], interpolation), model.K.copy()


_REMAP_CACHE: dict[tuple, np.ndarray] = {}
_REMAP_CACHE_SIZE = 4


def _remap_for(model: CameraModel) -> np.ndarray:
    """[H, W, 2] raw-image coordinates read by each undistorted pixel (cached: a stream reuses one calibration)."""
    key = (model.width, model.height, model.distortion_model, model.K.tobytes(), model.D.tobytes())
    src = _REMAP_CACHE.get(key)
    if src is None:
        vv, uu = np.mgrid[0 : model.height, 0 : model.width].astype(np.float64)
        # Each output (undistorted) pixel reads the raw image where the forward model sends it.
        src = distort_points(np.stack([uu, vv], axis=-1), model)
        if len(_REMAP_CACHE) >= _REMAP_CACHE_SIZE:
            _REMAP_CACHE.pop(next(iter(_REMAP_CACHE)))
        _REMAP_CACHE[key] = src
    return src


def intrinsics_to_camera_info_dict(
    K: np.ndarray,
    width: int,
    height: int,
    D: np.ndarray | None = None,
    frame_id: str = "",
    stamp_ns: int = 0,
    distortion_model: str = "plumb_bob",
) -> dict:
    """K [3, 3], size and optional D -> sensor_msgs/CameraInfo dict (R = identity, P = [K | 0])."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    d = [0.0] * 5 if D is None else [float(v) for v in np.asarray(D, dtype=np.float64).reshape(-1)]
    P = np.zeros((3, 4))
    P[:, :3] = K
    return {
        "header": header_dict(stamp_ns, frame_id),
        "height": int(height),
        "width": int(width),
        "distortion_model": distortion_model,
        "d": d,
        "k": K.reshape(-1).tolist(),
        "r": np.eye(3).reshape(-1).tolist(),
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
) -> Any:
    """K [3, 3], size and optional D -> rclpy sensor_msgs/CameraInfo (R = identity, P = [K | 0])."""
    from sensor_msgs.msg import CameraInfo

    d = intrinsics_to_camera_info_dict(K, width, height, D, frame_id, stamp_ns, distortion_model)
    msg = CameraInfo(height=d["height"], width=d["width"], distortion_model=distortion_model)
    fill_header(msg.header, stamp_ns, frame_id)
    msg.d, msg.k, msg.r, msg.p = d["d"], d["k"], d["r"], d["p"]
    return msg
