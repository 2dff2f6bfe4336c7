"""Rigid transforms: quaternions and slerp (scipy's ``Rotation`` / ``Slerp``), checks, and a small TF tree
(``TransformBuffer``).

Conventions: quaternions are ``(x, y, z, w)`` like ROS; a transform ``T_a_b`` ([4, 4] float64) maps points
expressed in frame ``b`` to frame ``a`` (``p_a = T_a_b @ p_b``), i.e. it is the pose of ``b`` in ``a`` — the same
meaning as a ROS ``TransformStamped`` with ``header.frame_id = a`` and ``child_frame_id = b``.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """[4] (x, y, z, w) -> [3, 3] rotation; the quaternion is normalised; NaN or zero norm -> ValueError."""
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    if q.shape != (4,):
        raise ValueError(f"quaternion: expected 4 values (x, y, z, w), got shape {q.shape}")
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"quaternion (x, y, z, w) = {q.tolist()}: expected a finite, non-zero quaternion")
    return Rotation.from_quat(q / norm).as_matrix()


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """[3, 3] (or [4, 4]) rotation -> [4] unit quaternion (x, y, z, w) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (4, 4):
        R = R[:3, :3]
    if R.shape != (3, 3):
        raise ValueError(f"rotation: expected shape (3, 3) or (4, 4), got {R.shape}")
    q = Rotation.from_matrix(R).as_quat()
    return -q if q[3] < 0 else q


def make_transform(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Rotation [3, 3] and translation [3] -> [4, 4] float64 (identity parts where None)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid [4, 4] transform (uses R^T rather than a general inverse)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True when T is a finite [4, 4] rigid transform: orthonormal rotation with det +1, last row (0, 0, 0, 1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3].astype(np.float64)
    return bool(
        np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol)
        and np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) <= tol
    )


def slerp_quaternion(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    """Spherical interpolation between quaternions (x, y, z, w), the short way round; alpha in [0, 1]."""
    rotations = Rotation.from_quat(np.stack([np.asarray(q0, np.float64), np.asarray(q1, np.float64)]))
    q = Slerp([0.0, 1.0], rotations)([float(alpha)]).as_quat()[0]
    # Keep the hemisphere of q0 (scipy may return either sign of the same rotation).
    return -q if np.dot(q, q0) < 0 else q


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, alpha: float) -> np.ndarray:
    """[4, 4] pose between T0 (alpha=0) and T1 (alpha=1): slerp of the rotation, lerp of the translation."""
    T0, T1 = np.asarray(T0, np.float64), np.asarray(T1, np.float64)
    R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))([float(alpha)]).as_matrix()[0]
    return make_transform(R, (1.0 - alpha) * T0[:3, 3] + alpha * T1[:3, 3])


@dataclass
class _Edge:
    """Samples of parent_T_child for one child frame (sorted by stamp), or a single static transform."""

    parent: str
    static: bool = False
    stamps: list[int] = field(default_factory=list)
    matrices: list[np.ndarray] = field(default_factory=list)


def _ns_str(ns: int) -> str:
    return f"{ns} ns ({ns * 1e-9:.6f} s)"


class TransformBuffer:
    """A TF tree: each child frame has one parent; dynamic edges keep time-stamped samples, static edges one.

    ``lookup(target, source, stamp)`` chains edges through the common ancestor in either direction and
    interpolates every dynamic edge between the samples that bracket ``stamp`` (slerp + lerp).
    Adding an edge for a child that already has a different parent re-parents it (its old samples are dropped),
    as happens when a bag's tree changes.
    """

    def __init__(self, max_samples_per_edge: int = 10000) -> None:
        if max_samples_per_edge < 1:
            raise ValueError(f"max_samples_per_edge: expected >= 1, got {max_samples_per_edge}")
        self.max_samples_per_edge = max_samples_per_edge
        """Oldest samples of a dynamic edge are dropped beyond this many (bounds memory on long streams)."""
        self._edges: dict[str, _Edge] = {}

    def add(self, parent: str, child: str, stamp_ns: int, T: np.ndarray, static: bool = False) -> None:
        """Record parent_T_child ([4, 4], maps child points to parent) at stamp_ns; static ones hold at any time."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if not parent or not child:
            raise ValueError(f"transform {parent!r} -> {child!r}: frame names must be non-empty")
        if parent == child:
            raise ValueError(f"transform {parent!r} -> {child!r}: a frame cannot be its own parent")
        T = np.asarray(T, dtype=np.float64)
        if not is_rigid(T, tol=1e-4):
            raise ValueError(f"transform {parent!r} -> {child!r}: expected a rigid [4, 4] matrix, got {T.tolist()}")
        if self._creates_cycle(parent, child):
            raise ValueError(f"transform {parent!r} -> {child!r}: {parent!r} is already below {child!r} (a cycle)")
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent or edge.static != static:
            edge = _Edge(parent=parent, static=static)
            self._edges[child] = edge
        if static:
            edge.stamps, edge.matrices = [int(stamp_ns)], [T.copy()]
            return
        i = bisect.bisect_left(edge.stamps, int(stamp_ns))
        if i < len(edge.stamps) and edge.stamps[i] == int(stamp_ns):
            edge.matrices[i] = T.copy()  # a repeated stamp replaces the sample
        else:
            edge.stamps.insert(i, int(stamp_ns))
            edge.matrices.insert(i, T.copy())
        if len(edge.stamps) > self.max_samples_per_edge:
            drop = len(edge.stamps) - self.max_samples_per_edge
            del edge.stamps[:drop], edge.matrices[:drop]

    def frames(self) -> list[str]:
        """All known frame names, sorted."""
        names = set(self._edges)
        names.update(e.parent for e in self._edges.values())
        return sorted(names)

    def parent_of(self, frame: str) -> str | None:
        """The parent of ``frame``, or None for a root / unknown frame."""
        edge = self._edges.get(frame.lstrip("/"))
        return edge.parent if edge else None

    def time_range(self, child: str) -> tuple[int, int] | None:
        """(first, last) stamp of the dynamic edge above ``child``; None for static edges and roots."""
        edge = self._edges.get(child.lstrip("/"))
        if edge is None or edge.static:
            return None
        return edge.stamps[0], edge.stamps[-1]

    def can_transform(self, target_frame: str, source_frame: str, stamp_ns: int | None, tolerance_ns: int = 0) -> bool:
        try:
            self.lookup(target_frame, source_frame, stamp_ns, tolerance_ns)
        except LookupError:
            return False
        return True

    def lookup(self, target_frame: str, source_frame: str, stamp_ns: int | None, tolerance_ns: int = 0) -> np.ndarray:
        """[4, 4] target_T_source at stamp_ns (None = each edge's latest sample); raises LookupError saying why.

        A dynamic edge is interpolated between its bracketing samples; a stamp up to ``tolerance_ns`` outside an
        edge's sampled range uses the nearest sample.
        """
        target, source = target_frame.lstrip("/"), source_frame.lstrip("/")
        known = self.frames()
        for name in (target, source):
            if name not in known:
                listed = ", ".join(known) if known else "(none yet)"
                raise LookupError(f"frame {name!r} is unknown; known frames: {listed}")
        if target == source:
            return np.eye(4)
        up_source = self._chain_to_root(source)  # [source, parent, ..., root]
        up_target = self._chain_to_root(target)
        if up_source[-1] != up_target[-1]:
            raise LookupError(
                f"frames {target!r} and {source!r} are not connected: {source!r} has root {up_source[-1]!r}, "
                f"{target!r} has root {up_target[-1]!r}"
            )
        on_target_side = set(up_target)
        common = next(f for f in up_source if f in on_target_side)
        common_T_source = self._compose_up(up_source[: up_source.index(common)], stamp_ns, tolerance_ns)
        common_T_target = self._compose_up(up_target[: up_target.index(common)], stamp_ns, tolerance_ns)
        return invert_transform(common_T_target) @ common_T_source

    def _chain_to_root(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self._edges:
            chain.append(self._edges[chain[-1]].parent)
        return chain

    def _creates_cycle(self, parent: str, child: str) -> bool:
        edge = self._edges.get(child)
        if edge is not None and edge.parent == parent:
            return False
        return child in self._chain_to_root(parent)

    def _compose_up(self, children: list[str], stamp_ns: int | None, tolerance_ns: int) -> np.ndarray:
        """ancestor_T_children[0] for a chain of child frames walking up to the ancestor."""
        T = np.eye(4)
        for child in children:
            T = self._edge_at(child, stamp_ns, tolerance_ns) @ T
        return T

    def _edge_at(self, child: str, stamp_ns: int | None, tolerance_ns: int) -> np.ndarray:
        edge = self._edges[child]
        if edge.static or stamp_ns is None:
            return edge.matrices[-1]
        stamps = edge.stamps
        first, last = stamps[0], stamps[-1]
        if stamp_ns < first - tolerance_ns or stamp_ns > last + tolerance_ns:
            raise LookupError(
                f"transform {edge.parent!r} -> {child!r} at {_ns_str(stamp_ns)}: available from {_ns_str(first)} "
                f"to {_ns_str(last)} ({len(stamps)} samples), tolerance {tolerance_ns} ns"
            )
        if stamp_ns <= first:
            return edge.matrices[0]
        if stamp_ns >= last:
            return edge.matrices[-1]
        i = bisect.bisect_right(stamps, stamp_ns)  # stamps[i-1] <= stamp < stamps[i]
        t0, t1 = stamps[i - 1], stamps[i]
        if stamp_ns == t0:
            return edge.matrices[i - 1]
        return interpolate_pose(edge.matrices[i - 1], edge.matrices[i], (stamp_ns - t0) / (t1 - t0))
