"""Open-vocabulary querying: relevancy from embeddings, the part-level rule, 3D decomposition by threshold and the
box a planner grasps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_NEGATIVES = ("object", "things", "stuff", "texture")
"""LERF's canonical phrases for the pairwise relevancy option."""

QUERY_LEVELS = ("auto", "object", "part", "background")


@dataclass
class QueryConfig:
    """How a query becomes relevancy and a segmentation."""

    part_min_pixels: int = 100
    """The paper's N: use the part level only where at least this many pixels (points) beat the object level's
    maximum relevancy."""
    relative_threshold: float = 0.5
    """Default decomposition threshold, relative: keep what lies above median + this * (max - median) of the
    relevancy over the scene's surface points (an absolute threshold > 0 in a request overrides it)."""
    mode: str = "dot"
    """"dot": the paper's dot product with the normalised text embedding; "pairwise": LERF's min over negatives of
    softmax(10 * [e.t, e.n])."""
    pairwise_temperature: float = 10.0
    """Scale of the dot products inside the pairwise softmax."""


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, 1e-12)


def relevancy(embeddings: np.ndarray, text: np.ndarray) -> np.ndarray:
    """[..., D] rendered embeddings . [D] normalised text embedding -> [...]."""
    return embeddings @ normalize(np.asarray(text, dtype=np.float32))


def pairwise_relevancy(
    pos: np.ndarray, neg: np.ndarray, temperature: float = 10.0
) -> np.ndarray:
    """LERF-style: pos [...] = e.t and neg [..., M] = e.n_m -> min_m softmax(T [pos, neg_m])[0]."""
    diff = temperature * (neg - pos[..., None])
    return np.min(1.0 / (1.0 + np.exp(diff)), axis=-1)


def choose_level(rel_object: np.ndarray, rel_part: np.ndarray | None, min_count: int = 100) -> str:
    """The paper's rule: "part" when at least ``min_count`` values of the part level exceed the object level's
    maximum, else "object"."""
    if rel_part is None or rel_object.size == 0:
        return "object"
    return "part" if int(np.count_nonzero(rel_part > rel_object.max())) >= min_count else "object"


def decomposition_threshold(values: np.ndarray, relative: float, absolute: float = 0.0) -> float:
    """Absolute threshold when > 0, else median + relative * (max - median) of ``values``."""
    if absolute > 0:
        return float(absolute)
    if values.size == 0:
        return float("inf")
    med, top = float(np.median(values)), float(values.max())
    return med + relative * (top - med)


@dataclass
class OrientedBox:
    center: np.ndarray
    """[3]"""
    rotation: np.ndarray
    """[3, 3] columns are the box axes (right-handed)"""
    size: np.ndarray
    """[3] full extents along the axes"""

    def quaternion_xyzw(self) -> np.ndarray:
        R = self.rotation
        w = np.sqrt(max(1e-12, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
        if w > 1e-3:
            return np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                             (R[1, 0] - R[0, 1]) / (4 * w), w])
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(max(1e-12, 1.0 + R[i, i] - R[j, j] - R[k, k])) * 2.0
        q = np.zeros(4)
        q[i] = s / 4.0
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
        return q / np.linalg.norm(q)


def oriented_box(points: np.ndarray, up: np.ndarray | None = None) -> OrientedBox:
    """A gravity-aligned oriented box: PCA in the plane normal to ``up`` (default world z), extents from the points
    (2nd..98th percentile, robust to a few stray points)."""
    if points.shape[0] == 0:
        return OrientedBox(np.zeros(3), np.eye(3), np.zeros(3))
    up = np.array([0.0, 0.0, 1.0]) if up is None else normalize(np.asarray(up, dtype=np.float64))
    c = points.mean(axis=0)
    d = points - c
    flat = d - np.outer(d @ up, up)
    cov = flat.T @ flat / max(1, len(points))
    vals, vecs = np.linalg.eigh(cov)
    a0 = vecs[:, int(np.argmax(vals))]
    a0 = normalize(a0 - (a0 @ up) * up)
    if not np.all(np.isfinite(a0)) or np.linalg.norm(a0) < 0.5:
        a0 = normalize(np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0]))
    a1 = np.cross(up, a0)
    R = np.stack([a0, a1, up], axis=1)
    local = d @ R
    lo = np.percentile(local, 2, axis=0) if len(points) >= 50 else local.min(axis=0)
    hi = np.percentile(local, 98, axis=0) if len(points) >= 50 else local.max(axis=0)
    center = c + R @ ((lo + hi) / 2.0)
    return OrientedBox(center=center, rotation=R, size=hi - lo)
