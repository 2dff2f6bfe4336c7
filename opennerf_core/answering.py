"""Answering a query on a snapshot of the map: relevancy at the surface points (the paper's dot product, read from
the field's features through the linear heads), the automatic level choice (object, part, background), the
decomposition threshold, instances and the found decision (docs/ARCHITECTURE.md, "Not found"), and the relevancy
image splatted into a view. Never volume renders: a query costs matrix-vector products over the surface points and
one z-buffer per view (cached)."""

from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from opennerf_core.query import (
    DEFAULT_NEGATIVES,
    OrientedBox,
    QueryConfig,
    background_threshold,
    choose_level,
    merge_touching,
    oriented_box,
    pairwise_relevancy,
    point_pixels,
    rank_instances,
    vocabulary_rank_score,
)
from opennerf_core.surface import fill_splat, splat_index

AUTO_LEVELS = ("object", "part", "background")
"""The levels a query with level "auto" chooses among (those the field has)."""


def auto_levels(levels) -> tuple[str, ...]:  # noqa: ANN001 - any iterable of level names
    """The :data:`AUTO_LEVELS` a field with ``levels`` has, in their order."""
    return tuple(lv for lv in AUTO_LEVELS if lv in levels)

SPLAT_CACHE_VIEWS = 8
"""Views whose splat z-buffer is kept (per cloud version)."""
SEE_THROUGH_RADIUS = 3
"""Pixels around a relevancy image's pixel whose nearer depth hides a point seen through a gap of the cloud."""


@dataclass
class QueryResult:
    """An answer: the segmented surface points and what a planner needs from them."""

    text: str
    level_used: str
    threshold: float
    max_relevancy: float
    points: np.ndarray
    """[N, 3] segmented points in the fixed frame"""
    colors: np.ndarray
    """[N, 3] uint8"""
    relevancy: np.ndarray
    """[N] relevancy of the segmented points"""
    box: OrientedBox | None
    """oriented box of ``points``; None when nothing was found"""
    centroid: np.ndarray
    image: np.ndarray | None = None
    """[H, W] float32 relevancy of the requested view (NaN where nothing was seen)"""
    view_rgb: np.ndarray | None = None
    """[H, W, 3] uint8 colours of the same view"""
    found: bool = True
    """Whether the queried object is in the map (``score >= found_threshold``); when False, ``points`` is empty and
    ``box`` is None. ``success`` of a service answer keeps meaning "answered"."""
    score: float = float("nan")
    """The answer's score: the calibrated relevancy of the best instance, the number the found threshold is
    compared with."""
    candidate_centroids: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    """[K, 3] centroids of the other instances above the found threshold (best first; the answer excluded)"""
    candidate_scores: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.float32))
    """[K] their scores"""


@dataclass
class Snapshot:
    """What queries need, copied from the live engine: surface points with their embedding features and heads."""

    step: int
    points: np.ndarray  # [P, 3]
    colors: np.ndarray  # [P, 3] uint8
    features: np.ndarray  # [P, C]
    heads: dict[str, tuple[np.ndarray, np.ndarray]]  # level -> (A [D, C], b [D])
    latest_view: tuple[np.ndarray, np.ndarray, int, int, np.ndarray] | None  # K, c2w, w, h, rgb
    cloud_version: int = -1  # SurfaceCloud.version the points were copied at (-1: unknown, nothing is cached)
    objects: np.ndarray | None = None
    """[K, D] the fused table's object embeddings (zero rows: unused), to tell instances of different objects apart"""
    _memo: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)
    """(level, negative phrases) -> [P, M] their relevancies, ("pixels", voxel) -> [P] the points' pixels: the same
    for every query of this snapshot"""

    def negative_relevancies(self, negatives: tuple[str, ...], level: str,
                             embed: Callable[[str], np.ndarray]) -> np.ndarray:
        """[P, 1] the largest relevancy of each point with a negative phrase at ``level`` (all that
        :func:`~opennerf_core.query.pairwise_relevancy` reads of them), computed once per snapshot (a race between
        two queries computes it twice, with the same result)."""
        key = (level, negatives)
        rel = self._memo.get(key)
        if rel is None:
            rel = np.max([self.point_relevancy(embed(n), level) for n in negatives], axis=0)[:, None]
            self._memo[key] = rel
        return rel

    def prepare(self, embed: Callable[[str], np.ndarray], levels: tuple[str, ...], voxel: float,
                splats: SplatCache | None = None, negatives: tuple[str, ...] = DEFAULT_NEGATIVES) -> None:
        """Compute ahead what every default query of this snapshot reads: the negatives' relevancies at each of
        ``levels``, the points' pixels and the splat index of the latest keyframe's view. The engine's training
        thread does it when it takes a snapshot, so that the first queries on it do not (on a CPU they took
        several times as long as the next ones)."""
        for level in levels:
            self.negative_relevancies(tuple(negatives), level, embed)
        self.point_pixels(voxel)
        if splats is not None and self.latest_view is not None:
            K, c2w, w, h = self.latest_view[:4]
            splats.index(self, K, c2w, int(w), int(h))

    def point_pixels(self, voxel: float) -> np.ndarray | None:
        """[P] pixels each point covers in the latest keyframe (:func:`~opennerf_core.query.point_pixels`), computed
        once per snapshot; None without a keyframe view (then a point counts as one pixel)."""
        if self.latest_view is None:
            return None
        key = ("pixels", float(voxel))
        pixels = self._memo.get(key)
        if pixels is None:
            K, c2w = self.latest_view[:2]
            pixels = point_pixels(self.points, K, c2w, voxel)
            self._memo[key] = pixels
        return pixels

    def point_relevancy(self, text: np.ndarray, level: str) -> np.ndarray:
        """Relevancy of each surface point's embedding e(x) = A f(x) + b with the text embedding [D]."""
        return self.point_relevancies(text, (level,))[level]

    def point_relevancies(self, text: np.ndarray, levels: tuple[str, ...]) -> dict[str, np.ndarray]:
        """:meth:`point_relevancy` at several levels: one matrix-vector product over the features per level (a
        [P, C] x [C, L] product is slower here: OpenBLAS's gemm with a tiny L is not its fast path)."""
        t = np.asarray(text, self.features.dtype)
        out = {}
        for lv in levels:
            A, b = self.heads[lv]
            out[lv] = self.features @ (A.T.astype(t.dtype) @ t) + t.dtype.type(b @ t)
        return out


class SplatCache:
    """The z-buffers of the snapshot's points in recent views, kept while the cloud is unchanged (a planner asks
    many texts of one view; the index is most of a query's time). Thread-safe."""

    def __init__(self, views: int = SPLAT_CACHE_VIEWS) -> None:
        self.views = views
        self._cache: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def index(self, snap: Snapshot, K: np.ndarray, c2w: np.ndarray, w: int, h: int):
        if snap.cloud_version < 0:
            return splat_index(snap.points, K, c2w, w, h, occlusion_radius=SEE_THROUGH_RADIUS)
        key = (snap.cloud_version, len(snap.points), np.asarray(K, np.float64).tobytes(),
               np.asarray(c2w, np.float64).tobytes(), w, h)
        with self._lock:
            index = self._cache.get(key)
            if index is not None:
                self._cache.move_to_end(key)
                return index
        index = splat_index(snap.points, K, c2w, w, h, occlusion_radius=SEE_THROUGH_RADIUS)
        with self._lock:
            self._cache[key] = index
            while len(self._cache) > self.views:
                self._cache.popitem(last=False)
        return index


def fused_object_of(snap: Snapshot, selected: np.ndarray) -> np.ndarray | None:
    """[S] the fused object whose embedding is closest to each selected point's object-level embedding (None
    without a fused table)."""
    if snap.objects is None or "object" not in snap.heads or selected.size == 0:
        return None
    used = np.flatnonzero(np.linalg.norm(snap.objects, axis=1) > 0)
    if used.size == 0:
        return None
    A, b = snap.heads["object"]
    proj = snap.objects[used] @ A  # [K, C]: the dot product with each object, through the head, per feature
    scores = snap.features[selected] @ proj.T + snap.objects[used] @ b  # [S, K]
    return used[np.argmax(scores, axis=1)]


def answer_query(
    snap: Snapshot,
    text: str,
    embed: Callable[[str], np.ndarray],
    vocabulary: Callable[[str], tuple[np.ndarray, np.ndarray]],
    config: QueryConfig,
    levels: tuple[str, ...],
    cloud_voxel: float,
    splats: SplatCache,
    level: str = "auto",
    threshold: float = 0.0,
    negatives: list[str] | None = None,
    max_points: int = 0,
    view: tuple[np.ndarray, np.ndarray, int, int] | None = None,
    render_image: bool = True,
) -> QueryResult:
    """Segment the snapshot's surface points relevant to ``text`` into one answer (see ``Engine.query``):
    ``embed`` gives a text's embedding, ``vocabulary(text)`` the found vocabulary's embeddings and which of its
    names equal the text. ``text`` and ``level`` are checked by the caller."""
    t = embed(text)
    qc = config
    if level == "auto":
        # choose_level's rule over the field's levels; a point counts the pixels it covers in the latest keyframe
        rels = snap.point_relevancies(t, auto_levels(levels))
        level = choose_level(rels, qc.part_min_pixels, snap.point_pixels(cloud_voxel))
        rel = rels[level]
    else:
        rel = snap.point_relevancy(t, level)
    neg = snap.negative_relevancies(tuple(negatives or DEFAULT_NEGATIVES), level, embed)
    # LERF pairwise relevancy against the canonical negatives: < 0.5 where a negative describes a point better
    calibrated = pairwise_relevancy(rel, neg, qc.pairwise_temperature)
    if qc.mode == "pairwise" or negatives:
        rel = calibrated
    thr = background_threshold(rel, calibrated, qc.relative_threshold, threshold)
    # One answer is one object: group what the threshold selects into instances; the most relevant instance
    # that the query names better than the found vocabulary does is the answer, the other such are candidates.
    cell = qc.instance_cell_voxels * cloud_voxel
    selected = np.flatnonzero(rel >= thr)
    groups = fused_object_of(snap, selected)
    if groups is not None:  # pieces of one fused object join across small gaps; different objects never join
        cell *= qc.same_object_cell_factor
    instances = rank_instances(snap.points, selected, rel, cell, qc.min_instance_points, groups)
    instances = instances[: qc.max_instances]
    vocab, same = vocabulary(text)
    A, b = snap.heads[level]
    for inst in instances:
        emb = A @ snap.features[inst.indices].mean(axis=0) + b
        inst.score = vocabulary_rank_score(emb, t, vocab, same)
    # Found pieces that touch and score alike are one object (a fused object split by the tracker); other instances
    # stay apart. The answer is the found instance the query names best against the vocabulary (then by relevancy).
    found_list = merge_touching(snap.points, [inst for inst in instances if inst.score >= qc.found_threshold], rel,
                                qc.instance_cell_voxels * cloud_voxel, thr, qc.merge_alike)
    found = bool(found_list)
    best = found_list[0] if found else (max(instances, key=lambda i: i.score) if instances else None)
    score = best.score if best is not None else 0.0
    keep = best.indices if found else np.zeros(0, np.int64)
    keep = keep[np.argsort(-rel[keep], kind="stable")]
    if max_points and keep.size > max_points:
        keep = keep[:max_points]
    others = found_list[1:]
    pts, cols, rels = snap.points[keep], snap.colors[keep], rel[keep].astype(np.float32)
    box = oriented_box(pts) if found else None
    centroid = pts.mean(axis=0) if len(pts) else np.zeros(3)
    image = view_rgb = None
    if render_image:
        if view is None and snap.latest_view is not None:
            K, c2w, w, h, view_rgb = snap.latest_view
            view = (K, c2w, w, h)
        if view is not None:
            K, c2w, w, h = view
            index = splats.index(snap, K, c2w, int(w), int(h))
            image, splat_rgb = fill_splat(index, rel, snap.colors, int(w), int(h))
            if view_rgb is None or view_rgb.shape[:2] != (h, w):
                view_rgb = splat_rgb
    return QueryResult(
        text=text, level_used=level, threshold=float(thr),
        max_relevancy=float(rel.max()) if rel.size else float("nan"),
        points=pts, colors=cols, relevancy=rels, box=box, centroid=centroid, image=image, view_rgb=view_rgb,
        found=found, score=float(score),
        candidate_centroids=np.array([inst.centroid for inst in others]).reshape(-1, 3),
        candidate_scores=np.array([inst.score for inst in others], np.float32),
    )



__all__ = ["QueryResult", "Snapshot", "SplatCache", "answer_query", "auto_levels"]
