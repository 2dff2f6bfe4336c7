"""What the viewer shows, independent of where it comes from (a checkpoint or the live node)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from opennerf_core.query import OrientedBox


@dataclass
class MapState:
    """The map's coloured surface cloud."""

    points: np.ndarray
    """[N, 3] float32, fixed frame"""
    colors: np.ndarray
    """[N, 3] uint8"""
    version: int = 0
    """Changes whenever the points change (the viewer redraws only then)."""


@dataclass
class CameraView:
    """A keyframe's camera: intrinsics, pose and (when known) its image."""

    K: np.ndarray
    """[3, 3]"""
    c2w: np.ndarray
    """[4, 4] camera-to-world of the optical frame (x right, y down, z forward: viser's and OpenCV's convention)"""
    width: int
    height: int
    rgb: np.ndarray | None = None
    """[H, W, 3] uint8 or None"""


@dataclass
class ViewerAnswer:
    """One answered query, as the viewer draws it."""

    text: str
    level_used: str
    threshold: float
    found: bool
    score: float
    """the answer's score (NaN while the engine gives none)"""
    max_relevancy: float
    points: np.ndarray
    """[N, 3] segmented points"""
    relevancy: np.ndarray
    """[N] their relevancy"""
    box: OrientedBox | None
    centroid: np.ndarray = field(default_factory=lambda: np.zeros(3))
    seconds: float = float("nan")
    """wall time of the answer (the source's query)"""

    @classmethod
    def from_result(cls, result: Any) -> ViewerAnswer:
        """From an :class:`opennerf_core.engine.QueryResult`."""
        found = bool(getattr(result, "found", True))
        return cls(text=result.text, level_used=result.level_used, threshold=float(result.threshold), found=found,
                   score=float(getattr(result, "score", float("nan"))), max_relevancy=float(result.max_relevancy),
                   points=np.asarray(result.points, np.float32), relevancy=np.asarray(result.relevancy, np.float32),
                   box=result.box if found else None, centroid=np.asarray(result.centroid, np.float64))

    def summary(self) -> str:
        """One line: found / not found, the score, the points and the level."""
        score = f"score {self.score:.2f}" if math.isfinite(self.score) else (
            f"max relevancy {self.max_relevancy:.2f}" if math.isfinite(self.max_relevancy) else "no score")
        state = "found" if self.found else "not found"
        timing = f", {self.seconds * 1000:.0f} ms" if math.isfinite(self.seconds) else ""
        return f"{state} ({score}), {len(self.points)} points, level {self.level_used}{timing}"


def highlight_colors(relevancy: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    """[N] relevancy -> [N, 3] uint8: the query's colour, dark at the least relevant of the segmented points and
    full at the most relevant (relevancy normalised over the segment)."""
    r = np.asarray(relevancy, np.float32).reshape(-1)
    if r.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = float(r.min()), float(r.max())
    t = (r - lo) / (hi - lo) if hi > lo else np.ones_like(r)
    shade = 0.35 + 0.65 * t
    return (np.asarray(color, np.float32)[None, :] * shade[:, None]).clip(0, 255).astype(np.uint8)


def point_spacing(points: np.ndarray, sample: int = 4000, seed: int = 0) -> float:
    """Median distance to the nearest neighbour over a random sample of the points (the size to draw them at)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64)
    if len(pts) < 2:
        return 0.01
    rng = np.random.default_rng(seed)
    sub = pts[rng.choice(len(pts), size=min(sample, len(pts)), replace=False)]
    dist, _ = cKDTree(pts).query(sub, k=2)
    d = float(np.median(dist[:, 1]))
    return d if d > 0 and math.isfinite(d) else 0.01
