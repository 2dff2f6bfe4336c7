"""Sim(3) alignment of trajectories (Umeyama 1991) and the absolute trajectory error after it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` between corresponding points ``src``, ``dst`` [N, 3].

    Returns ``(s, R [3, 3], t [3])``; ``s`` is 1 when ``with_scale`` is False. Needs N >= 3 points not all on a line
    (raises ValueError otherwise)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"umeyama: expected src and dst [N, 3] of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"umeyama: need at least 3 corresponding points, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)  # [3, 3]
    U, D, Vt = np.linalg.svd(cov)
    if D[1] < 1e-12 * max(D[0], 1e-300):
        raise ValueError("umeyama: the points are (nearly) collinear; a rotation about their line is undetermined")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0  # a reflection is not a rotation
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


@dataclass
class AlignmentResult:
    """``estimate`` mapped onto ``reference`` by a similarity, and the residual position errors."""

    scale: float
    """s of ``reference ~ s R estimate + t``."""
    R: np.ndarray
    """[3, 3] rotation."""
    t: np.ndarray
    """[3] translation."""
    errors: np.ndarray
    """[N] position error of each aligned camera centre, in the reference's units."""
    rotation_errors_deg: np.ndarray
    """[N] angle of R_ref^T (R R_est) per camera, degrees."""

    @property
    def ate_rmse(self) -> float:
        """Absolute trajectory error: RMS of :attr:`errors`."""
        return float(np.sqrt(np.mean(self.errors**2)))

    def apply(self, poses_c2w: np.ndarray) -> np.ndarray:
        """[N, 4, 4] camera-to-world poses in the estimate's frame -> in the reference's frame (rotation and
        position; the camera frame is not scaled)."""
        poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4).copy()
        poses[:, :3, :3] = self.R @ poses[:, :3, :3]
        poses[:, :3, 3] = self.scale * poses[:, :3, 3] @ self.R.T + self.t
        return poses


def align_trajectory(estimate_c2w: np.ndarray, reference_c2w: np.ndarray, with_scale: bool = True) -> AlignmentResult:
    """Align the camera centres of ``estimate_c2w`` to ``reference_c2w`` (both [N, 4, 4], same order) with
    :func:`umeyama` and measure the remaining error (ATE as in the TUM benchmark and evo's ``evo_ape -as``)."""
    est = np.asarray(estimate_c2w, dtype=np.float64).reshape(-1, 4, 4)
    ref = np.asarray(reference_c2w, dtype=np.float64).reshape(-1, 4, 4)
    if est.shape != ref.shape:
        raise ValueError(f"align_trajectory: {len(est)} estimated poses for {len(ref)} reference poses")
    s, R, t = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=with_scale)
    aligned = est[:, :3, 3] @ (s * R).T + t
    errors = np.linalg.norm(aligned - ref[:, :3, 3], axis=1)
    rel = np.einsum("nji,jk,nkl->nil", ref[:, :3, :3], R, est[:, :3, :3])  # R_ref^T R R_est
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return AlignmentResult(scale=s, R=R, t=t, errors=errors, rotation_errors_deg=np.degrees(np.arccos(cos)))


def trajectory_extent(poses_c2w: np.ndarray) -> float:
    """Diagonal of the camera centres' bounding box (the length ATE is compared with)."""
    centres = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3]
    return float(np.linalg.norm(centres.max(0) - centres.min(0))) if len(centres) else 0.0


def level_rotation(poses_c2w: np.ndarray) -> np.ndarray:
    """[3, 3] rotation that turns the cameras' mean up direction (optical -y) into world +z.

    An SfM model's frame is arbitrary; a camera held upright (no roll on average) then has the floor below it, as
    gravity-aligned parts of the pipeline (query boxes) expect. Returns the identity when the mean is degenerate."""
    poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
    up = -poses[:, :3, 1].mean(0)
    norm = np.linalg.norm(up)
    if norm < 1e-6:
        return np.eye(3)
    up /= norm
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s, c = np.linalg.norm(axis), float(np.dot(up, z))
    if s < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * Kx + (1 - c) * Kx @ Kx  # Rodrigues


def relative_rotation_errors_deg(estimate_c2w: np.ndarray, reference_c2w: np.ndarray) -> np.ndarray:
    """[N-1] angle between the estimated and the reference rotation of each camera relative to the one before it,
    degrees: free of the alignment, whose rotation a short arc of camera centres determines poorly."""
    est = np.asarray(estimate_c2w, dtype=np.float64).reshape(-1, 4, 4)[:, :3, :3]
    ref = np.asarray(reference_c2w, dtype=np.float64).reshape(-1, 4, 4)[:, :3, :3]
    rel_est = np.einsum("nji,njk->nik", est[:-1], est[1:])
    rel_ref = np.einsum("nji,njk->nik", ref[:-1], ref[1:])
    diff = np.einsum("nji,njk->nik", rel_ref, rel_est)
    cos = np.clip((np.trace(diff, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))
