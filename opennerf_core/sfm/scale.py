"""Metric scale of an SfM model: from sensor depth (robust median ratio) or from a metric trajectory."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from opennerf_core.sfm.alignment import umeyama
from opennerf_core.sfm.errors import SfmError
from opennerf_core.sfm.points import TriangulatedPoints

DEPTH_SMOOTH_RATIO = 1.05
"""A depth sample counts when the 3x3 neighbourhood's largest valid depth is within this factor of its smallest."""


def _smooth_depth_mask(depth: np.ndarray) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood is valid and nearly flat in depth. Keypoints gather on object outlines, where
    the sensor pixel a keypoint rounds to often belongs to the background: those samples are left out, or the
    median ratio is biased upward."""
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(d, kernel)
    big = np.float32(1e30)  # stands for "no valid depth" under the erosion (cv2 pads with the largest value)
    lo = cv2.erode(np.where(d > 0, d, big), kernel).astype(np.float64)
    return (d > 0) & (lo < big) & (hi <= DEPTH_SMOOTH_RATIO * lo)


def scale_from_depth(
    tri: TriangulatedPoints,
    poses_c2w: np.ndarray,
    depths: Sequence[np.ndarray | None],
    min_samples: int = 20,
) -> tuple[float, int]:
    """Median of sensor depth / model depth over the observed points (the sensor depth at the observed pixel,
    metres; 0 / NaN invalid) that lie on smooth depth, away from depth edges. Returns ``(scale, number of
    ratios)``: model units x scale = metres.

    The median ignores the remaining outliers (wrong matches). Where fewer than ``min_samples`` observations lie
    on smooth depth, every valid one counts; raises SfmError when fewer than ``min_samples`` observations have a
    valid sensor depth at all."""
    poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
    ratios, smooth = [], []
    for i, (uv, index) in enumerate(tri.observations):
        depth = depths[i] if i < len(depths) else None
        if depth is None or not len(index) or not np.all(np.isfinite(poses[i])):
            continue
        H, W = depth.shape
        w2c = np.linalg.inv(poses[i])
        z = (tri.points[index] @ w2c[:3, :3].T + w2c[:3, 3])[:, 2]
        u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, W - 1)
        v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, H - 1)
        d = depth[v, u].astype(np.float64)
        ok = np.isfinite(d) & (d > 0) & (z > 0)
        ratios.append(d[ok] / z[ok])
        smooth.append(_smooth_depth_mask(depth)[v, u][ok])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    flat = np.concatenate(smooth) if smooth else np.zeros(0, dtype=bool)
    if flat.sum() >= min_samples:
        r = r[flat]
    if len(r) < min_samples:
        raise SfmError(f"scale from depth: only {len(r)} observed points have a valid sensor depth; expected at "
                       f"least {min_samples}")
    return float(np.median(r)), int(len(r))


def scale_from_reference(estimate_c2w: np.ndarray, reference_c2w: np.ndarray) -> float:
    """Scale that maps the model's camera centres onto a metric trajectory of the same frames (odometry, TF): the
    Umeyama similarity's scale; the ratio of path lengths when the centres lie on a line."""
    est = np.asarray(estimate_c2w, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3]
    ref = np.asarray(reference_c2w, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3]
    if len(est) != len(ref) or len(est) < 2:
        raise SfmError(f"scale from a trajectory: need at least 2 matching poses, got {len(est)} and {len(ref)}")
    try:
        return umeyama(est, ref, with_scale=True)[0]
    except ValueError:
        path_est = np.linalg.norm(np.diff(est, axis=0), axis=1).sum()
        path_ref = np.linalg.norm(np.diff(ref, axis=0), axis=1).sum()
        if path_est <= 0:
            raise SfmError("scale from a trajectory: the model's cameras do not move") from None
        return float(path_ref / path_est)
