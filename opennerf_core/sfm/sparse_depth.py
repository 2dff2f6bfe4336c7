"""Per-view depth targets from sparse points (DS-NeRF's depth supervision without a depth camera)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from opennerf_core.sfm.points import TriangulatedPoints


def sparse_depth_maps(
    tri: TriangulatedPoints,
    K: np.ndarray | Sequence[np.ndarray],
    poses_c2w: np.ndarray | Sequence[np.ndarray],
    sizes: Sequence[tuple[int, int]],
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One ``(depth [H, W] float32, weight [H, W] float32)`` per image of ``tri`` (input order).

    ``depth`` is the z-depth (metres, or the SfM model's units) of each point the image observes, written at the
    pixel its projection with ``K`` ([N, 3, 3] or one [3, 3]) and ``poses_c2w`` [N, 4, 4] falls in (pixel centres at
    integers, so the nearest pixel is the rounded projection); NaN where no point lands; where several do, the
    nearest wins. ``weight`` is DS-NeRF's reprojection-error weight ``exp(-(e / mean e)^2)`` in (0, 1], 0 where the
    depth is NaN. ``sizes`` are (width, height) per image.
    """
    poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
    n = len(tri.observations)
    Ks = np.asarray(K, dtype=np.float64)
    Ks = np.broadcast_to(Ks, (n, 3, 3)) if Ks.shape == (3, 3) else Ks
    if Ks.shape != (n, 3, 3) or len(poses) != n or len(sizes) != n:
        raise ValueError(f"sparse_depth_maps: {n} images in tri; expected as many K ({Ks.shape}), poses "
                         f"({poses.shape}) and sizes ({len(sizes)})")
    mean_error = float(np.mean(tri.errors)) if len(tri.errors) else 1.0
    mean_error = max(mean_error, 1e-6)
    out = []
    for i, (_, index) in enumerate(tri.observations):
        W, H = (int(v) for v in sizes[i])
        depth = np.full((H, W), np.nan, dtype=np.float32)
        weight = np.zeros((H, W), dtype=np.float32)
        if len(index):
            w2c = np.linalg.inv(poses[i])
            p_cam = tri.points[index] @ w2c[:3, :3].T + w2c[:3, 3]  # [k, 3]
            z = p_cam[:, 2]
            uvw = p_cam @ Ks[i].T
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.rint(uvw[:, 0] / uvw[:, 2])
                v = np.rint(uvw[:, 1] / uvw[:, 2])
            ok = (z > 0) & np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            u, v, z, err = u[ok].astype(np.int64), v[ok].astype(np.int64), z[ok], tri.errors[index][ok]
            order = np.argsort(-z)  # far first: the nearest point written last wins its pixel
            u, v, z, err = u[order], v[order], z[order], err[order]
            depth[v, u] = z
            weight[v, u] = np.exp(-((err / mean_error) ** 2))
        out.append((depth, weight))
    return out
