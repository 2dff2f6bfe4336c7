"""Pinhole camera geometry in the optical convention (x right, y down, z forward): rays, back-projection,
projection, scene boxes and the cameras' common focus.

Pixel convention (ROS / OpenCV, as in CameraInfo's K): a pixel's centre is at integer coordinates, u = column index,
v = row index; pixel (u, v) covers [u - 0.5, u + 0.5) x [v - 0.5, v + 0.5), and (cx, cy) is where the optical axis
meets the image.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def pixel_rays(K: Tensor, c2w: Tensor, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rays through image points.

    K [B, 3, 3] or [3, 3], c2w [B, 4, 4] or [4, 4] (per ray or shared), u, v [B] pixel columns/rows (integers are
    pixel centres; floats any point of the image). Returns origins [B, 3], unit directions [B, 3] and ``cos`` [B], the
    cosine between each ray and the optical axis (z-depth = t * cos).
    """
    if K.dim() == 2:
        K = K.expand(u.shape[0], 3, 3)
    if c2w.dim() == 2:
        c2w = c2w.expand(u.shape[0], 4, 4)
    y = (v.to(K.dtype) - K[:, 1, 2]) / K[:, 1, 1]
    x = (u.to(K.dtype) - K[:, 0, 2] - K[:, 0, 1] * y) / K[:, 0, 0]
    d_cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # [B, 3]
    d_cam = d_cam / d_cam.norm(dim=-1, keepdim=True)
    dirs = torch.einsum("bij,bj->bi", c2w[:, :3, :3], d_cam)
    return c2w[:, :3, 3], dirs, d_cam[:, 2]


def image_rays(K: np.ndarray, c2w: np.ndarray, width: int, height: int) -> tuple[Tensor, Tensor, Tensor]:
    """All rays of a width x height image, row-major: origins, directions [H*W, 3], cos [H*W]."""
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    Kt = torch.as_tensor(K, dtype=torch.float32)
    Tt = torch.as_tensor(c2w, dtype=torch.float32)
    return pixel_rays(Kt, Tt, u.reshape(-1), v.reshape(-1))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of the same camera resampled by (sx, sy) (an image resized from W x H to W sx x H sy).

    The image's edges stay put, pixel centres at integers move: u -> (u + 0.5) sx - 0.5, so
    cx' = (cx + 0.5) sx - 0.5 (the mapping cv2.resize samples with)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, :2] *= sx  # fx and skew
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 1] *= sy
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def backproject_depth(
    depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] (z, metres; 0/NaN invalid) -> world points [N, 3] and their (row, col) [N, 2] pixel indices."""
    rows = np.arange(0, depth.shape[0], stride)
    cols = np.arange(0, depth.shape[1], stride)
    vv, uu = np.meshgrid(rows, cols, indexing="ij")
    z = depth[vv, uu].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    vv, uu, z = vv[ok], uu[ok], z[ok]
    yn = (vv - K[1, 2]) / K[1, 1]  # pixel centres are at integer coordinates
    x = (uu - K[0, 2] - K[0, 1] * yn) / K[0, 0] * z
    cam = np.stack([x, yn * z, z], axis=-1)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    return world, np.stack([vv, uu], axis=-1)


def project_points(
    points: np.ndarray, K: np.ndarray, c2w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points [N, 3] -> pixel (u, v) [N, 2] floats, z-depth [N], and in-front mask [N].

    Pixel centres are at integer coordinates: ``np.rint(uv)`` is the pixel a point falls in."""
    w2c = np.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = cam[:, 0] / zs * K[0, 0] + cam[:, 1] / zs * K[0, 1] + K[0, 2]
    v = cam[:, 1] / zs * K[1, 1] + K[1, 2]
    return np.stack([u, v], axis=-1), z, front


def scene_box_from_points(points: np.ndarray, margin: float = 0.1, trim: float = 0.5) -> np.ndarray:
    """Axis-aligned box [2, 3] around the points, ignoring the ``trim`` percent outliers at each end, padded by
    ``margin`` of its size."""
    if points.shape[0] < 4:
        raise ValueError(f"need at least 4 points to bound the scene, got {points.shape[0]}")
    lo = np.percentile(points, trim, axis=0)
    hi = np.percentile(points, 100.0 - trim, axis=0)
    pad = (hi - lo).max() * margin
    return np.stack([lo - pad, hi + pad]).astype(np.float32)


def optical_axes_focus(poses_c2w: np.ndarray, min_angle_deg: float = 10.0) -> np.ndarray | None:
    """The point nearest (least squares) to all cameras' optical axes, or None when the axes are nearly parallel
    (a camera moving straight ahead has no common focus)."""
    if len(poses_c2w) < 2:
        return None
    origins = poses_c2w[:, :3, 3]
    axes = poses_c2w[:, :3, 2] / np.linalg.norm(poses_c2w[:, :3, 2], axis=1, keepdims=True)
    spread = np.degrees(np.arccos(np.clip(np.min(axes @ axes.mean(axis=0) / np.linalg.norm(axes.mean(axis=0))),
                                          -1, 1)))
    if spread < min_angle_deg:
        return None
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(origins, axes):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    if np.linalg.cond(A) > 1e6:
        return None
    focus = np.linalg.solve(A, b)
    # The focus must lie in front of most cameras.
    if np.mean(np.einsum("ij,ij->i", focus - origins, axes) > 0) < 0.8:
        return None
    return focus
