"""Bundle adjustment with sensor depth: an SfM model of an RGB-D sequence, adjusted so that its points also lie at the
depth the sensor measured where each image sees them.

COLMAP's bundle adjustment sees only the keypoints. On small images (200x150: ~200 SIFT features each, a few dozen
in a point track) that leaves each camera ~1 degree and ~2 cm off (1.7 px on the demo scene), and a field trained on
those poses is blurred by them. A depth camera measures every keypoint's distance: one more residual per observation
that ties the camera to the point along the ray, where the reprojection error is weakest. Poses and points are
solved together by ``scipy.optimize.least_squares`` (a Huber loss, the Jacobian's sparsity given), in metres, with the
first camera held fixed (the depth fixes the scale, the rest of the gauge is rigid).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from opennerf_core.sfm.points import TriangulatedPoints
from opennerf_core.sfm.scale import _smooth_depth_mask


@dataclass
class DepthAdjustmentOptions:
    """Noise model and budget of :func:`adjust_with_depth`."""

    sigma_px: float = 1.0
    """Standard deviation of a keypoint's position, pixels (the reprojection residuals are divided by it)."""
    sigma_depth: float = 0.01
    """Standard deviation of the sensor depth as a fraction of the depth (1 %: a structured-light or stereo camera
    at 1-3 m)."""
    huber: float = 2.0
    """Residuals (in standard deviations) beyond this count linearly: wrong matches and depth at object outlines."""
    max_evaluations: int = 60
    """Function evaluations of the solver (each a Jacobian's worth of them when the model is large)."""
    min_depth_observations: int = 20
    """Fewer observations with a usable depth than this: the model is returned unchanged."""


@dataclass
class DepthAdjustment:
    """The adjusted model and how it fits."""

    poses_c2w: np.ndarray
    """[N, 4, 4], NaN where the input was not registered."""
    points: TriangulatedPoints
    depth_observations: int
    """Observations that had a usable sensor depth."""
    rms_px_before: float
    rms_px_after: float
    """RMS reprojection error of the inlier observations (within ``huber`` sigmas after the adjustment)."""
    depth_rel_before: float
    depth_rel_after: float
    """Median |model depth - sensor depth| / sensor depth over the depth observations."""
    applied: bool
    """False when there was too little depth (the input is returned)."""

    def summary(self) -> str:
        if not self.applied:
            return f"adjustment with depth skipped ({self.depth_observations} observations with depth)"
        return (f"adjusted with sensor depth at {self.depth_observations} observations: reprojection RMS "
                f"{self.rms_px_before:.2f} -> {self.rms_px_after:.2f} px, median depth error "
                f"{100 * self.depth_rel_before:.2f} -> {100 * self.depth_rel_after:.2f} %")


def _observations(points: TriangulatedPoints, registered: np.ndarray, depths: Sequence[np.ndarray | None]):
    """Flat arrays over every observation of a registered image: image, point, uv, sensor depth (NaN unusable)."""
    img, pid, uvs, dep = [], [], [], []
    for i, (uv, index) in enumerate(points.observations):
        if not registered[i] or not len(index):
            continue
        d = np.full(len(index), np.nan)
        depth = depths[i] if i < len(depths) else None
        if depth is not None:
            H, W = depth.shape
            u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, W - 1)
            v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, H - 1)
            sample = depth[v, u].astype(np.float64)
            ok = _smooth_depth_mask(depth)[v, u] & np.isfinite(sample) & (sample > 0)
            d[ok] = sample[ok]
        img.append(np.full(len(index), i))
        pid.append(index)
        uvs.append(uv)
        dep.append(d)
    if not img:
        return np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(img), np.concatenate(pid), np.concatenate(uvs), np.concatenate(dep)


def adjust_with_depth(points: TriangulatedPoints, poses_c2w: np.ndarray, Ks: np.ndarray,
                      depths: Sequence[np.ndarray | None],
                      options: DepthAdjustmentOptions | None = None) -> DepthAdjustment:
    """Adjust a metric SfM model (poses c2w [N, 4, 4] with NaN for unregistered images, their Ks [N, 3, 3], the
    points with their observations) to its images' sensor ``depths`` (z, metres; None or NaN where unknown)."""
    opt = options or DepthAdjustmentOptions()
    poses = np.asarray(poses_c2w, np.float64)
    Ks = np.asarray(Ks, np.float64).reshape(-1, 3, 3)
    registered = np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)
    img, pid, uv, dep = _observations(points, registered, depths)
    has_depth = np.isfinite(dep)
    cams = np.flatnonzero(registered)
    if has_depth.sum() < opt.min_depth_observations or len(cams) < 2:
        return DepthAdjustment(poses.copy(), points, int(has_depth.sum()), np.nan, np.nan, np.nan, np.nan, False)
    used = np.unique(pid)
    slot = np.full(len(points.points), -1)
    slot[used] = np.arange(len(used))
    pslot = slot[pid]
    cam_slot = np.full(len(poses), -1)
    cam_slot[cams[1:]] = np.arange(len(cams) - 1)  # the first registered camera is fixed
    cslot = cam_slot[img]
    w2c = np.linalg.inv(poses[cams])
    fixed_R, fixed_t = w2c[0, :3, :3], w2c[0, :3, 3]
    x0 = np.concatenate([Rotation.from_matrix(w2c[1:, :3, :3]).as_rotvec().ravel() if len(cams) > 1 else [],
                         w2c[1:, :3, 3].ravel(), points.points[used].ravel()])
    n_cam = len(cams) - 1
    K_obs = Ks[img]
    d_obs = dep[has_depth]

    def unpack(x):
        rot = Rotation.from_rotvec(x[: 3 * n_cam].reshape(-1, 3)).as_matrix() if n_cam else np.zeros((0, 3, 3))
        trans = x[3 * n_cam : 6 * n_cam].reshape(-1, 3)
        R = np.concatenate([fixed_R[None], rot])  # index 0: the fixed camera
        t = np.concatenate([fixed_t[None], trans])
        return R, t, x[6 * n_cam :].reshape(-1, 3)

    ci = cslot + 1  # into unpack's R, t (the fixed camera is 0)

    def residuals(x):
        R, t, X = unpack(x)
        pc = np.einsum("nij,nj->ni", R[ci], X[pslot]) + t[ci]
        z = pc[:, 2]
        zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
        u = K_obs[:, 0, 0] * pc[:, 0] / zs + K_obs[:, 0, 1] * pc[:, 1] / zs + K_obs[:, 0, 2]
        v = K_obs[:, 1, 1] * pc[:, 1] / zs + K_obs[:, 1, 2]
        reproj = np.stack([u - uv[:, 0], v - uv[:, 1]], axis=1).ravel() / opt.sigma_px
        rdepth = (z[has_depth] - d_obs) / (opt.sigma_depth * d_obs)
        return np.concatenate([reproj, rdepth])

    m = len(img)
    sparsity = lil_matrix((2 * m + int(has_depth.sum()), len(x0)), dtype=np.uint8)
    rows = np.arange(m)
    depth_rows = 2 * m + np.arange(int(has_depth.sum()))
    for r_rows, obs in ((2 * rows, rows), (2 * rows + 1, rows), (depth_rows, np.flatnonzero(has_depth))):
        c = cslot[obs]
        moving = c >= 0
        for k in range(3):
            sparsity[r_rows[moving], 3 * c[moving] + k] = 1
            sparsity[r_rows[moving], 3 * n_cam + 3 * c[moving] + k] = 1
            sparsity[r_rows, 6 * n_cam + 3 * pslot[obs] + k] = 1

    def fit(x):
        r = residuals(x)
        reproj = r[: 2 * m].reshape(-1, 2)
        inlier = np.linalg.norm(reproj, axis=1) <= opt.huber * np.sqrt(2)
        rms = float(np.sqrt(np.mean(np.sum((reproj[inlier] * opt.sigma_px) ** 2, axis=1)))) if inlier.any() else np.nan
        return rms, float(np.median(np.abs(r[2 * m :]) * opt.sigma_depth))

    before = fit(x0)
    sol = least_squares(residuals, x0, jac_sparsity=sparsity.tocsr(), method="trf", loss="huber", f_scale=opt.huber,
                        x_scale="jac", max_nfev=opt.max_evaluations)
    after = fit(sol.x)
    R, t, X = unpack(sol.x)
    out = np.full_like(poses, np.nan)
    for k, i in enumerate(cams):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[k], t[k]
        out[i] = np.linalg.inv(T)
    new_points = points.points.copy()
    new_points[used] = X
    adjusted = TriangulatedPoints(new_points, points.errors.copy(), points.observations, points.colors)
    return DepthAdjustment(out, adjusted, int(has_depth.sum()), before[0], after[0], before[1], after[1], True)


__all__ = ["DepthAdjustment", "DepthAdjustmentOptions", "adjust_with_depth"]
