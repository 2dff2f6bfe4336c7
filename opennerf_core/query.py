"""Open-vocabulary querying: relevancy from embeddings, the automatic level choice (object, part, background),
3D decomposition by threshold and the box a planner grasps."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

DEFAULT_NEGATIVES = ("object", "things", "stuff", "texture")
"""LERF's canonical phrases for the pairwise relevancy option."""

QUERY_LEVELS = ("auto", "object", "part", "background")
"""What a query's level may be: "auto" (:func:`choose_level`) or one of the field's embedding levels."""


@dataclass
class QueryConfig:
    """How a query becomes relevancy and a segmentation."""

    part_min_pixels: int = 100
    """The paper's N of the part rule (:func:`choose_level`): the part level is chosen only when at least this many
    pixels of it beat the object level's maximum relevancy (and the background level when this many beat the
    chosen level's). In rendered views a pixel is a pixel of the evaluated
    view (at training resolution). On the surface cloud a point counts the pixels it would cover in the latest
    keyframe, (f * voxel / d)^2: the cloud voxel's face (edge ``voxel``) at the point's distance d from that
    keyframe's camera centre (at least 5 cm, the renderer's near plane), through its focal length f in pixels; the
    points' pixels are summed. Without a keyframe view a point counts as one pixel."""
    relative_threshold: float = 0.5
    """Default decomposition threshold, relative: keep what lies above median + this * (max - median) of the
    relevancy over the scene's surface points (an absolute threshold > 0 in a request overrides it)."""
    mode: str = "dot"
    """"dot": the paper's dot product with the normalised text embedding; "pairwise": LERF's min over negatives of
    softmax(10 * [e.t, e.n])."""
    pairwise_temperature: float = 10.0
    """Scale of the dot products inside the pairwise softmax."""
    found_threshold: float = 0.985
    """An instance is found when the query describes its embedding better than this fraction of the found
    vocabulary (COCO's 171 thing and stuff categories and LERF's canonical phrases, :mod:`opennerf_core.vocabulary`)
    does: 0.985 = at most 2 of the 175 names describe it better. A rank, so it holds across embedding models."""
    max_instances: int = 8
    """Instances (by relevancy) whose vocabulary rank is checked: the answer and its candidates come from these."""
    instance_cell_voxels: float = 3.0
    """Selected points are grouped into instances by connectivity over cells of this many surface-cloud voxels."""
    same_object_cell_factor: float = 3.0
    """Points that the fused table assigns to the same object are grouped over cells this many times larger (a
    hole in the selection does not split one mug into two answers; points of different objects never join)."""
    min_instance_points: int = 10
    """Instances with fewer points are noise, never an answer."""
    merge_alike: float = 0.5
    """Found instances that touch join into one answer when the smaller one's relevancy above the threshold is
    at least this fraction of the better one's (:func:`merge_touching`): two tracks of one mug score alike, while a
    neighbour that the query only partly describes (the laptop beside the alarm clock) stays a candidate."""


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, 1e-12)


def relevancy(embeddings: np.ndarray, text: np.ndarray) -> np.ndarray:
    """[..., D] rendered embeddings . [D] normalised text embedding -> [...]."""
    return embeddings @ normalize(np.asarray(text, dtype=np.float32))


def pairwise_relevancy(
    pos: np.ndarray, neg: np.ndarray, temperature: float = 10.0
) -> np.ndarray:
    """LERF-style: pos [...] = e.t and neg [..., M] = e.n_m -> min_m softmax(T [pos, neg_m])[0]. The softmax falls as
    neg_m rises, so the minimum is the one at the largest negative: one exponential per point, not M."""
    diff = temperature * (np.max(neg, axis=-1) - pos)
    return 1.0 / (1.0 + np.exp(diff))


def choose_level(relevancies: Mapping[str, np.ndarray], min_pixels: float = 100,
                 pixels: np.ndarray | None = None) -> str:
    """The paper's automatic level choice over the levels given (level -> relevancy of every pixel or point, all
    of one shape; "object" required, "part" and "background" optional), with ``pixels`` [...] the pixels each value
    stands for (None: one each, a rendered view).

    The paper: "select the part level predictions only when there are at least N pixels with a higher relevancy
    score than the max relevancy score of object level" and "during querying, the model can select the optimal level
    by comparing the maximum relevancy scores computed using the embeddings from these three levels". So:

    1. "part" when the pixels of part values strictly above max(object) add up to at least ``min_pixels``, else
       "object";
    2. then "background" when, in the same way, the pixels of background values strictly above the maximum of the
       level chosen in 1 add up to at least ``min_pixels``.

    Step 2 counts pixels as the part rule does rather than comparing one maximum with another, as the paper's words
    would: the background level distils every pixel's own dense CLIP feature, without masks, and is the noisiest
    of the three, so a single pixel of it decided. Measured on the demo without depth (seeds 0, 1, 2, the same
    trained fields re-scored, 2026-12-25): "the grey checkered ground" took the background level in most views of
    two seeds (AUPRC 55.6 / 28.6, FPR95 79 / 73; at the object level on the third 97.4 / 14.1); counting pixels
    raised the paraphrases' mean from 84.3 to 85.3 and lowered FPR95 from 6.3 to 4.9.
    """
    if "object" not in relevancies:
        raise ValueError(f"choose_level: the levels {sorted(relevancies)} lack 'object', which the rule starts from")
    rel_object = relevancies["object"]
    if rel_object.size == 0:
        return "object"
    level, top = "object", float(rel_object.max())
    rel_part = relevancies.get("part")
    if rel_part is not None and _pixels_above(rel_part, top, pixels) >= min_pixels:
        level, top = "part", float(rel_part.max())
    rel_background = relevancies.get("background")
    if rel_background is not None and rel_background.size and _pixels_above(rel_background, top, pixels) >= min_pixels:
        level = "background"
    return level


def _pixels_above(relevancy: np.ndarray, top: float, pixels: np.ndarray | None) -> float:
    """How many pixels the values of ``relevancy`` strictly above ``top`` stand for (one each without ``pixels``)."""
    above = relevancy > top
    return int(np.count_nonzero(above)) if pixels is None else float(np.asarray(pixels)[above].sum())


def point_pixels(points: np.ndarray, K: np.ndarray, c2w: np.ndarray, voxel: float,
                 near: float = 0.05) -> np.ndarray:
    """[P, 3] surface-cloud points -> [P] pixels each would cover in the camera (K [3, 3], c2w [4, 4]):
    (f * voxel / d)^2 with f the mean focal length in pixels and d the point's distance from the camera centre,
    at least ``near`` (the renderer's near plane; the meaning of the part rule's N on a cloud,
    :class:`QueryConfig`)."""
    f = 0.5 * (float(K[0, 0]) + float(K[1, 1]))
    d = np.linalg.norm(np.asarray(points, np.float64) - np.asarray(c2w, np.float64)[:3, 3], axis=1)
    return (f * float(voxel) / np.maximum(d, near)) ** 2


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


# --- answers: instances and "not here" ---
def group_instances(points: np.ndarray, cell: float) -> np.ndarray:
    """[N, 3] points -> [N] instance label (0..K-1): 3D connected regions of occupied ``cell``-sized voxels
    (26-neighbourhood), so a gap narrower than a cell does not split an object and two objects a few cells apart
    stay two."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64)
    keys = np.floor(np.asarray(points, np.float64) / cell).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 2
    packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    cells, inverse = np.unique(packed, return_inverse=True)
    inverse = inverse.reshape(-1)
    cell_keys = keys[np.unique(inverse, return_index=True)[1]]
    rows, cols = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if (dx, dy, dz) <= (0, 0, 0):  # each undirected edge once
                    continue
                nb = cell_keys + np.array([dx, dy, dz])
                ok = np.all(nb >= 0, axis=1)
                q = (nb[:, 0] * span[1] + nb[:, 1]) * span[2] + nb[:, 2]
                pos = np.searchsorted(cells, q)
                hit = ok & (pos < len(cells)) & (cells[np.minimum(pos, len(cells) - 1)] == q)
                rows.append(np.flatnonzero(hit))
                cols.append(pos[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(len(cells), len(cells)))
    _, label = connected_components(graph, directed=False)
    return label[inverse].astype(np.int64)


@dataclass
class Instance:
    indices: np.ndarray
    """[M] indices into the scene's points"""
    relevancy: float
    """its points' relevancy: the lower 95 % confidence bound of their median (:func:`median_lower_bound`), so that a
    cluster of a few dozen points (a floater in front of a camera) needs a clearer margin than an object of hundreds
    to rank above it. Which instances are scored goes by it; answers by :func:`by_score`."""
    centroid: np.ndarray
    """[3]"""
    score: float = float("nan")
    """vocabulary rank score (:func:`vocabulary_rank_score`), filled for the best ``max_instances``"""


def rank_instances(points: np.ndarray, selected: np.ndarray, relevancy: np.ndarray, cell: float,
                   min_points: int, groups: np.ndarray | None = None) -> list[Instance]:
    """Group the selected points ([S] indices) into instances, best first by their points' ``relevancy`` [P]
    (:attr:`Instance.relevancy`); with ``groups`` [S] (e.g. the fused object of each point) only points of one group
    join. Instances with fewer than ``min_points`` points are noise and dropped."""
    if selected.size == 0:
        return []
    pts = np.asarray(points[selected], np.float64)
    if groups is not None:  # move each group far from the others: connectivity cannot cross groups
        span = float(np.ptp(pts, axis=0).max()) + 10.0 * cell
        pts = pts + np.outer(np.asarray(groups, np.float64), [span, 0.0, 0.0])
    labels = group_instances(pts, cell)
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    out = []
    for group in np.split(order, bounds):
        if group.size < min_points:
            continue
        idx = selected[group]
        out.append(Instance(idx, median_lower_bound(relevancy[idx]), points[idx].mean(axis=0)))
    out.sort(key=lambda inst: -inst.relevancy)
    return out


def median_lower_bound(values: np.ndarray, confidence: float = 0.95) -> float:
    """A distribution-free lower confidence bound of the median of ``values``: the largest order statistic that lies
    at or below the median with probability ``confidence`` (k + 1 of n values at or below the median is Binomial(n,
    1/2)). A few points need a larger margin than many to rank alike."""
    from scipy.stats import binom

    v = np.sort(np.asarray(values, np.float64))
    n = len(v)
    if n == 0:
        return float("nan")
    k = int(binom.ppf(1.0 - confidence, n, 0.5))
    if binom.cdf(k, n, 0.5) > 1.0 - confidence:
        k -= 1
    return float(v[min(max(k, 0), n - 1)])


def by_score(instances: list[Instance]) -> list[Instance]:
    """Instances best first: by vocabulary rank score (how much better the query names it than the found vocabulary
    does), then by relevancy (:attr:`Instance.relevancy`). The score, not the raw relevancy, decides between objects:
    an object whose embedding lies near many names (a teddy bear for "toy car") can have the higher cosine with a
    query that names another object (the toy car) better than anything else does."""
    return sorted(instances, key=lambda inst: (-inst.score, -inst.relevancy))


def _touch(points: np.ndarray, a: np.ndarray, b: np.ndarray, cell: float) -> bool:
    """Whether the point sets ``a`` and ``b`` (indices into ``points``) are 3D connected at ``cell``."""
    labels = group_instances(points[np.concatenate([a, b])], cell)
    return bool(np.intersect1d(labels[: len(a)], labels[len(a):]).size)


def merge_touching(points: np.ndarray, instances: list[Instance], relevancy: np.ndarray, cell: float,
                   threshold: float = 0.0, alike: float = 0.5) -> list[Instance]:
    """Join instances whose points touch (3D connected at ``cell``) and score alike: the pieces of one object that
    the tracker split into two fused objects (two tracks of one mug) are one answer. Best first (:func:`by_score`),
    each instance joins the first answer it touches whose first piece's relevancy above ``threshold`` it
    reaches to the fraction ``alike``; else it is an answer of its own. So a neighbour that the query describes much
    less (the laptop beside the alarm clock) stays apart, as do instances apart (two mugs on a table are two). A
    joined instance keeps the best member's score; the list comes back best first."""
    if len(instances) < 2:
        return list(instances)
    groups: list[list[Instance]] = []
    for inst in by_score(instances):
        for group in groups:
            if (inst.relevancy - threshold >= alike * (group[0].relevancy - threshold)
                    and any(_touch(points, member.indices, inst.indices, cell) for member in group)):
                group.append(inst)
                break
        else:
            groups.append([inst])
    out = []
    for parts in groups:
        if len(parts) == 1:
            out.append(parts[0])
            continue
        idx = np.concatenate([inst.indices for inst in parts])
        out.append(Instance(idx, median_lower_bound(relevancy[idx]), points[idx].mean(axis=0),
                            score=max(inst.score for inst in parts)))
    return by_score(out)


def vocabulary_rank_score(embedding: np.ndarray, text: np.ndarray, vocabulary: np.ndarray,
                          same_as_text: np.ndarray | None = None) -> float:
    """Fraction of the vocabulary's names [V, D] that describe ``embedding`` [D] less well than ``text`` [D] does
    (names equal to the query, ``same_as_text`` [V] bool, are left out): 1.0 = the query is the best name for it."""
    e = np.asarray(embedding, np.float64)
    q = float(e @ np.asarray(text, np.float64))
    v = np.asarray(vocabulary, np.float64) @ e
    if same_as_text is not None:
        v = v[~same_as_text]
    return float(np.mean(v < q)) if v.size else 1.0


def background_threshold(rel: np.ndarray, calibrated: np.ndarray, relative: float, absolute: float = 0.0) -> float:
    """The decomposition threshold with the median taken over the points that a canonical negative describes better
    than the query (``calibrated`` < 0.5), i.e. over what is not the query: when the queried thing fills most of
    the map (a table, a floor), the median over all points is the thing itself and would keep only its noise.
    Falls back to all points when fewer than 1 % are such background."""
    if absolute > 0 or rel.size == 0:
        return decomposition_threshold(rel, relative, absolute)
    background = rel[calibrated < 0.5]
    if background.size < 0.01 * rel.size:
        return decomposition_threshold(rel, relative)
    med, top = float(np.median(background)), float(rel.max())
    return med + relative * (top - med)
