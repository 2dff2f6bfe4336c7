"""A tracker that needs no model: masks of recent keyframes are warped into each new view with the poses and depth,
and a new mask joins the track whose warped mask overlaps it and whose appearance (embedding) agrees.

For each level ("object", "part") the tracker keeps a bank of the last ``bank_size`` frames: their masks' world
points (back-projected with that frame's depth), track ids and embeddings. A new frame's masks are matched as follows:

1. every stored mask is *warped* into the new view (:func:`warp_mask`): its pixels are back-projected with the stored
   depth, projected into the new camera and kept where they pass a z-test against the new frame's depth (so a part of
   the stored mask that is hidden in the new view is not counted), then small holes of the forward splat are closed;
2. overlaps between warped masks and new masks (:func:`mask_overlaps`) give a geometric score per (new mask, track):
   the best IoU over the bank's views of that track;
3. the appearance check compares a new mask's embedding with the track's mean embedding (cosine);
4. :func:`match_masks` assigns new masks to tracks one to one (Hungarian on the score) among the pairs above both
   thresholds; unmatched masks start new tracks.

The returned id image paints each new mask with its track id, larger masks first so that smaller ones stay on top
(the engine then takes each mask's majority id, :func:`opennerf_core.tracking.majority_vote_ids`).

Depth: ``frame.depth`` (a sensor) when present; otherwise the *depth provider* set with :meth:`set_depth_provider`,
a callable ``fn(frame) -> [H, W] depth or None`` - the engine can hand in depth rendered from the current field
(``Engine.render_view(frame.K, frame.pose_c2w, w, h)["depth"]``). A frame without any depth cannot be warped into
others; as a *new* view it is matched without the z-test (occlusion is then ignored). Views with no geometric
evidence at all are matched on appearance alone only when ``appearance_only_similarity`` is set.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from opennerf_core.backends.base import Tracker
from opennerf_core.types import LEVELS, Frame

DepthProvider = Callable[[Frame], "np.ndarray | None"]


@dataclass
class GeometricTrackerConfig:
    """Knobs of :class:`GeometricTracker`."""

    bank_size: int = 8
    """Frames kept per level (memory is bounded by this times the stored mask pixels)."""
    min_iou: float = 0.15
    """A new mask joins a track only when a warped mask of the track overlaps it by at least this IoU (low: noisy
    mask boundaries and box-cut masks leave small masks with little IoU; one-to-one matching and the appearance
    check keep neighbours apart)."""
    min_similarity: float = 0.2
    """... and the cosine between its embedding and the track's mean embedding is at least this. A veto on clearly
    different appearance only: crops of one object seen from its far side or half occluded drift far from its
    mean (tuned on the simulated backend; CLIP crop cosines sit higher, 0.5-0.95, so raise it to ~0.6 there)."""
    min_containment: float = 0.85
    """A mask with less IoU still joins when one of it and the warped mask lies within the other by at least this
    fraction (a part proposed instead of its object, a box that cut the mask) ..."""
    containment_similarity: float = 0.8
    """... and their appearance agrees by at least this cosine (a stricter check: containment alone would put
    every part into its object)."""
    appearance_only_similarity: float | None = None
    """When neither the new view nor any stored view has depth: match on appearance alone above this cosine
    (None: start new tracks; two alike objects would be merged otherwise)."""
    depth_rel_tol: float = 0.05
    """z-test: a warped point is visible when its depth is within this fraction of the new frame's depth ..."""
    depth_abs_tol: float = 0.02
    """... plus this many metres (rendered depth is noisier than a sensor's: raise both for it)."""
    close_holes_px: int = 1
    """Binary closing radius applied to a forward-warped mask (a splat leaves holes where the new view is nearer)."""
    max_points_per_mask: int = 20000
    """Stored pixels per mask are subsampled to at most this many (bounds memory and time on large images)."""
    min_mask_pixels: int = 1
    """Masks with fewer pixels are neither matched nor stored."""
    merge_tracks: bool = True
    """Merge two tracks when a mask matches both and no stored view shows them together (heals a fragment left by
    a missed match)."""
    embedding_momentum: float = 0.0
    """Track embedding update: 0 = running mean of all its masks; in (0, 1): exponential moving average weight
    of the old value."""

    def __post_init__(self) -> None:
        if int(self.bank_size) < 1:
            raise ValueError(f"GeometricTrackerConfig.bank_size must be >= 1, got {self.bank_size}")
        for name in ("min_iou", "embedding_momentum"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"GeometricTrackerConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if not -1.0 <= float(self.min_similarity) <= 1.0:
            raise ValueError(f"GeometricTrackerConfig.min_similarity must be in [-1, 1], got {self.min_similarity}")
        for name in ("depth_rel_tol", "depth_abs_tol", "close_holes_px", "max_points_per_mask", "min_mask_pixels"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"GeometricTrackerConfig.{name} must be >= 0, got {getattr(self, name)}")


# ---------------------------------------------------------------------------------------------------------------
# Pure geometry.


def valid_depth(depth: np.ndarray | None, shape: tuple[int, int], who: str = "depth") -> np.ndarray | None:
    """``[H, W]`` depth as float64 with NaN where invalid (0, negative, non-finite); None stays None."""
    if depth is None:
        return None
    depth = np.asarray(depth, np.float64)
    if depth.shape != tuple(shape):
        raise ValueError(f"GeometricTracker: {who} must be [H, W] = {tuple(shape)}, got shape {depth.shape}")
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)


def backproject_pixels(
    rows: np.ndarray, cols: np.ndarray, depth: np.ndarray, K: np.ndarray, c2w: np.ndarray
) -> np.ndarray:
    """Pixels ``rows, cols [N]`` with z-depth ``depth [N]`` -> world points ``[N, 3]`` (pixel centres at integer
    coordinates, as in K: the project's ROS/OpenCV convention)."""
    K = np.asarray(K, np.float64)
    x = (cols - K[0, 2]) / K[0, 0] * depth
    y = (rows - K[1, 2]) / K[1, 1] * depth
    cam = np.stack([x, y, depth], axis=-1)  # [N, 3]
    return cam @ np.asarray(c2w, np.float64)[:3, :3].T + np.asarray(c2w, np.float64)[:3, 3]


def project_visible(
    points: np.ndarray,
    K: np.ndarray,
    c2w: np.ndarray,
    shape: tuple[int, int],
    depth: np.ndarray | None,
    rel_tol: float,
    abs_tol: float,
) -> np.ndarray:
    """World ``points [N, 3]`` -> ``[N] int64`` flat pixel index in the ``shape`` (H, W) view, -1 where a point is
    behind the camera, outside the image, or fails the z-test against ``depth [H, W]`` (NaN = invalid: fails;
    ``depth`` None: no z-test)."""
    h, w = shape
    out = np.full(len(points), -1, np.int64)
    if len(points) == 0:
        return out
    w2c = np.linalg.inv(np.asarray(c2w, np.float64))
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]  # [N, 3]
    z = cam[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    K = np.asarray(K, np.float64)
    # Pixel centres sit at integer coordinates (as in backproject_pixels): the nearest centre is the pixel.
    u = np.floor(cam[:, 0] / zs * K[0, 0] + K[0, 2] + 0.5)
    v = np.floor(cam[:, 1] / zs * K[1, 1] + K[1, 2] + 0.5)
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = np.where(inside, v * w + u, 0).astype(np.int64)
    if depth is not None:
        d = depth.reshape(-1)[idx]
        with np.errstate(invalid="ignore"):
            inside &= np.abs(z - d) <= rel_tol * d + abs_tol  # NaN compares False: invalid depth fails
    out[inside] = idx[inside]
    return out


def close_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """``[H, W]`` bool -> the same with holes up to ``2 * radius`` pixels wide closed (dilate, then erode)."""
    if radius < 1 or not mask.any():
        return mask
    from scipy import ndimage  # imported here: importing the backend stays cheap

    structure = np.ones((3, 3), bool)
    grown = ndimage.binary_dilation(mask, structure, iterations=radius)
    # border_value=1: the erosion must not eat masks touching the image border
    return ndimage.binary_erosion(grown, structure, iterations=radius, border_value=1)


def warp_mask(
    mask: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    c2w: np.ndarray,
    K_new: np.ndarray,
    c2w_new: np.ndarray,
    shape_new: tuple[int, int],
    depth_new: np.ndarray | None = None,
    rel_tol: float = 0.05,
    abs_tol: float = 0.02,
    close_px: int = 1,
) -> np.ndarray:
    """Forward-warp one mask into another view.

    Args:
        mask: ``[H, W]`` bool mask in the stored view.
        depth: ``[H, W]`` z-depth of the stored view (0/NaN invalid: those pixels are dropped).
        K, c2w: ``[3, 3]`` intrinsics and ``[4, 4]`` camera-to-world pose of the stored view.
        K_new, c2w_new: the same of the new view; ``shape_new`` its (H', W').
        depth_new: ``[H', W']`` z-depth of the new view for the z-test, or None (no occlusion test).
        rel_tol, abs_tol: z-test tolerance ``|z - depth_new| <= rel_tol * depth_new + abs_tol``.
        close_px: closing radius that fills the holes of the splat.

    Returns:
        ``[H', W']`` bool: the part of the mask that is visible in the new view.
    """
    mask = np.asarray(mask, bool)
    d = valid_depth(depth, mask.shape, "depth")
    rows, cols = np.nonzero(mask & np.isfinite(d))
    points = backproject_pixels(rows, cols, d[rows, cols], K, c2w)
    dn = valid_depth(depth_new, shape_new, "depth_new")
    idx = project_visible(points, K_new, c2w_new, shape_new, dn, rel_tol, abs_tol)
    out = np.zeros(shape_new[0] * shape_new[1], bool)
    out[idx[idx >= 0]] = True
    return close_mask(out.reshape(shape_new), close_px)


def mask_overlaps(warped: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``warped [J, H, W]`` x ``masks [K, H, W]`` bool -> ``[K, J]`` IoU and ``[K, J]`` containment
    ``|W & M| / min(|W|, |M|)`` (both 0 where a mask is empty)."""
    masks, warped = np.asarray(masks, bool), np.asarray(warped, bool)
    a = _flat(masks).astype(np.float32)  # [K, H*W]
    b = _flat(warped).astype(np.float32)  # [J, H*W]
    inter = a @ b.T  # [K, J]
    na, nb = a.sum(1)[:, None], b.sum(1)[None, :]
    union = na + nb - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    small = np.minimum(na, nb)
    return iou, np.divide(inter, small, out=np.zeros_like(inter), where=small > 0)


def match_masks(
    score: np.ndarray, similarity: np.ndarray, min_score: float, min_similarity: float
) -> np.ndarray:
    """One-to-one assignment of new masks to tracks.

    Args:
        score: ``[K, T]`` geometric score (IoU) of new mask k with track t.
        similarity: ``[K, T]`` cosine of their embeddings.
        min_score, min_similarity: a pair is admissible when both are reached.

    Returns:
        ``[K] int64`` the track column each mask joins, -1 for none. Among admissible pairs the total score is
        maximal (Hungarian), ties broken towards higher similarity.
    """
    k, t = score.shape
    out = np.full(k, -1, np.int64)
    if k == 0 or t == 0:
        return out
    ok = (score >= min_score) & (similarity >= min_similarity)
    if not ok.any():
        return out
    from scipy.optimize import linear_sum_assignment

    gain = np.where(ok, score + 1e-3 * similarity, 0.0)
    rows, cols = linear_sum_assignment(gain, maximize=True)
    keep = ok[rows, cols]
    out[rows[keep]] = cols[keep]
    return out


def check_track_inputs(who: str, frame: Frame, level: str, masks: np.ndarray, embeddings: np.ndarray
                       ) -> tuple[tuple[int, int], np.ndarray, np.ndarray]:
    """A tracker's ``track`` arguments checked: ``((H, W), masks [K, H, W] bool, embeddings [K, D] float64)``;
    ValueError naming ``who`` and the bad argument."""
    if level not in LEVELS:
        raise ValueError(f"{who}: level must be one of {LEVELS}, got {level!r}")
    shape = (frame.height, frame.width)
    masks = np.asarray(masks, bool)
    if masks.ndim != 3 or masks.shape[1:] != shape:
        raise ValueError(f"{who}: masks must be [K, H, W] with H, W = {shape}, got {masks.shape}")
    embeddings = np.asarray(embeddings, np.float64)
    if embeddings.ndim != 2 or len(embeddings) != len(masks):
        if len(masks):
            raise ValueError(f"{who}: embeddings must be [K, D] with K = {len(masks)} masks, "
                             f"got shape {embeddings.shape}")
        embeddings = np.zeros((0, 1))
    return shape, masks, embeddings


def paint_ids(masks: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """``masks [K, H, W]`` bool, ``ids [K]`` -> ``[H, W] int32`` id image, larger masks painted first."""
    masks = np.asarray(masks, bool)
    out = np.zeros(masks.shape[1:], np.int32)
    areas = _flat(masks).sum(axis=1)
    for k in np.argsort(-areas, kind="stable"):
        if ids[k] > 0:
            out[masks[k]] = ids[k]
    return out


# ---------------------------------------------------------------------------------------------------------------
# The tracker.


@dataclass
class _StoredView:
    """One frame of a level's bank."""

    K: np.ndarray  # [3, 3]
    c2w: np.ndarray  # [4, 4]
    points: list[np.ndarray]  # per mask: [N_j, 3] float32 world points (empty without depth)
    track_ids: np.ndarray  # [J] int64


@dataclass
class _LevelState:
    bank: deque = field(default_factory=deque)
    emb_sum: dict[int, np.ndarray] = field(default_factory=dict)  # track id -> [D] float64 (sum or EMA)


class GeometricTracker(Tracker):
    """Pose + depth warping with an appearance check (see the module docstring). Thread-safe."""

    name = "geometric-tracker"

    def __init__(self, config: GeometricTrackerConfig | None = None, depth_provider: DepthProvider | None = None,
                 **overrides) -> None:
        if overrides:
            import dataclasses

            known = {f.name for f in dataclasses.fields(GeometricTrackerConfig)}
            unknown = sorted(set(overrides) - known)
            if unknown:
                raise ValueError(f"GeometricTracker: unknown option(s) {unknown}; expected some of {sorted(known)}")
            config = dataclasses.replace(config or GeometricTrackerConfig(), **overrides)
        self.config = config or GeometricTrackerConfig()
        self._depth_provider = depth_provider
        self._lock = threading.Lock()
        self._levels: dict[str, _LevelState] = {}
        self._next_id = 1

    def set_depth_provider(self, provider: DepthProvider | None) -> None:
        """Depth for frames that have none: ``provider(frame) -> [H, W] z-depth (metres, 0/NaN invalid) or None``,
        e.g. depth rendered from the current field. None removes it."""
        with self._lock:
            self._depth_provider = provider

    def reset(self) -> None:
        with self._lock:
            self._levels.clear()
            self._next_id = 1

    def num_tracks(self, level: str) -> int:
        """Tracks that the bank of ``level`` still holds."""
        with self._lock:
            state = self._levels.get(level)
            return 0 if state is None else len(state.emb_sum)

    def track(self, frame: Frame, level: str, masks: np.ndarray, embeddings: np.ndarray) -> np.ndarray:
        shape, masks, embeddings = check_track_inputs("GeometricTracker", frame, level, masks, embeddings)
        with self._lock:
            depth = frame.depth
            if depth is None and self._depth_provider is not None:
                depth = self._depth_provider(frame)
            depth = valid_depth(depth, shape, "frame depth")
            state = self._levels.setdefault(level, _LevelState())
            ids = self._assign(state, frame, shape, depth, masks, embeddings)
            self._store(state, frame, depth, masks, embeddings, ids)
        return paint_ids(masks, ids)

    # --- internals (called under the lock) ---
    def _assign(self, state: _LevelState, frame: Frame, shape: tuple[int, int], depth: np.ndarray | None,
                masks: np.ndarray, embeddings: np.ndarray) -> np.ndarray:
        cfg = self.config
        k = len(masks)
        areas = _flat(masks).sum(axis=1)
        usable = areas >= max(cfg.min_mask_pixels, 1)
        tracks = sorted(state.emb_sum)
        score = np.zeros((k, len(tracks)))  # best IoU over the bank's views
        contain = np.zeros((k, len(tracks)))  # best containment
        geometric = False
        if tracks and k:
            column = {t: i for i, t in enumerate(tracks)}
            for view in state.bank:
                warped, cols = self._warp_view(view, frame, shape, depth, column)
                if not cols:
                    continue
                geometric = True
                iou, cont = mask_overlaps(warped, masks)  # [K, J'] each
                for j, c in enumerate(cols):
                    score[:, c] = np.maximum(score[:, c], iou[:, j])
                    contain[:, c] = np.maximum(contain[:, c], cont[:, j])
        ids = np.zeros(k, np.int64)
        if tracks and k:
            track_emb = np.stack([_unit(state.emb_sum[t]) for t in tracks])  # [T, D]
            similarity = _unit_rows(embeddings) @ track_emb.T  # [K, T]
            if geometric:
                # Contained pairs with a strict appearance match count as just admissible (score = min_iou).
                nested = (contain >= cfg.min_containment) & (similarity >= cfg.containment_similarity)
                score = np.where((score < cfg.min_iou) & nested, cfg.min_iou, score)
                pick = match_masks(score[usable], similarity[usable], cfg.min_iou, cfg.min_similarity)
                if cfg.merge_tracks:
                    ok = (score[usable] >= cfg.min_iou) & (similarity[usable] >= cfg.min_similarity)
                    pick_ids = self._merge_duplicates(state, tracks, pick, ok)
                    ids[usable] = pick_ids
                    pick = None
            elif cfg.appearance_only_similarity is not None:
                pick = match_masks(similarity[usable], similarity[usable], cfg.appearance_only_similarity, -1.0)
            else:
                pick = np.full(int(usable.sum()), -1, np.int64)
            if pick is not None:
                ids[usable] = np.where(pick >= 0, np.asarray(tracks, np.int64)[np.maximum(pick, 0)], 0)
        for i in np.nonzero(usable & (ids == 0))[0]:
            ids[i] = self._next_id
            self._next_id += 1
        return ids

    def _merge_duplicates(self, state: _LevelState, tracks: list[int], pick: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Track ids of the matched masks ``[K']`` after merging duplicate tracks.

        A mask admissible for its own track and for another one that no mask of this frame took, where no stored
        view shows the two together, reveals one object that was split into two tracks (a missed match earlier):
        the younger track is renamed to the older one, so the object goes on with one id instead of two fragments.
        """
        out = np.zeros(len(pick), np.int64)
        claimed = {int(c) for c in pick if c >= 0}
        for row, c in enumerate(pick):
            if c < 0:
                continue
            keep = tracks[c]
            for c2 in np.nonzero(ok[row])[0]:
                if c2 == c or int(c2) in claimed or tracks[c2] not in state.emb_sum:
                    continue
                other = tracks[c2]
                if keep not in state.emb_sum or _co_visible(state.bank, keep, other):
                    continue
                keep, drop = min(keep, other), max(keep, other)
                _rename_track(state, drop, keep)
                claimed.add(int(c2))
            out[row] = keep
        return out

    def _warp_view(self, view: _StoredView, frame: Frame, shape: tuple[int, int], depth: np.ndarray | None,
                   column: dict[int, int]) -> tuple[np.ndarray, list[int]]:
        """Warped masks ``[J', H, W]`` of one stored view and the score column of each."""
        cfg = self.config
        warped, cols = [], []
        sizes = [len(p) for p in view.points]
        if sum(sizes) == 0:
            return np.zeros((0, *shape), bool), cols
        # One projection for all masks of the view (their points are concatenated).
        idx = project_visible(np.concatenate(view.points).astype(np.float64), frame.K, frame.pose_c2w, shape, depth,
                              cfg.depth_rel_tol, cfg.depth_abs_tol)
        start = 0
        for j, n in enumerate(sizes):
            part = idx[start:start + n]
            start += n
            tid = int(view.track_ids[j])
            if n == 0 or tid not in column:
                continue
            hit = part[part >= 0]
            if hit.size == 0:
                continue
            out = np.zeros(shape[0] * shape[1], bool)
            out[hit] = True
            warped.append(close_mask(out.reshape(shape), cfg.close_holes_px))
            cols.append(column[tid])
        return (np.stack(warped) if warped else np.zeros((0, *shape), bool)), cols

    def _store(self, state: _LevelState, frame: Frame, depth: np.ndarray | None, masks: np.ndarray,
               embeddings: np.ndarray, ids: np.ndarray) -> None:
        cfg = self.config
        keep = np.nonzero(ids > 0)[0]
        points = []
        for i in keep:
            if depth is None:
                points.append(np.zeros((0, 3), np.float32))
                continue
            rows, cols = np.nonzero(masks[i] & np.isfinite(depth))
            if len(rows) > cfg.max_points_per_mask > 0:
                # An even stride (not random): the same frame stores the same points every run.
                sel = np.linspace(0, len(rows) - 1, cfg.max_points_per_mask).astype(np.int64)
                rows, cols = rows[sel], cols[sel]
            points.append(backproject_pixels(rows, cols, depth[rows, cols], frame.K, frame.pose_c2w).astype(np.float32))
        for i in keep:
            e = _unit(embeddings[i])
            old = state.emb_sum.get(int(ids[i]))
            if old is None:
                state.emb_sum[int(ids[i])] = e
            elif cfg.embedding_momentum > 0:
                m = cfg.embedding_momentum
                state.emb_sum[int(ids[i])] = m * _unit(old) + (1 - m) * e
            else:
                state.emb_sum[int(ids[i])] = old + e
        state.bank.append(_StoredView(np.asarray(frame.K, np.float64).copy(),
                                      np.asarray(frame.pose_c2w, np.float64).copy(), points, ids[keep].copy()))
        while len(state.bank) > cfg.bank_size:
            state.bank.popleft()
        alive = {int(t) for view in state.bank for t in view.track_ids}
        for t in [t for t in state.emb_sum if t not in alive]:
            del state.emb_sum[t]  # bounded memory: a track no stored view shows can no longer be matched

    def __repr__(self) -> str:
        return f"GeometricTracker(bank_size={self.config.bank_size})"


def _co_visible(bank: deque, a: int, b: int) -> bool:
    """Whether some stored view shows tracks ``a`` and ``b`` together (then they are two things)."""
    return any(np.isin([a, b], view.track_ids).all() for view in bank)


def _rename_track(state: _LevelState, old: int, new: int) -> None:
    """Track ``old`` becomes ``new``: bank entries and appearance merge."""
    for view in state.bank:
        view.track_ids[view.track_ids == old] = new
    e_old, e_new = state.emb_sum.pop(old), state.emb_sum.get(new)
    state.emb_sum[new] = e_old if e_new is None else e_new + e_old


def _flat(masks: np.ndarray) -> np.ndarray:
    """``[K, H, W]`` -> ``[K, H * W]`` (also for K = 0, where reshape(-1) cannot infer the size)."""
    return masks.reshape(masks.shape[0], int(np.prod(masks.shape[1:])))


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def _unit_rows(a: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(a, axis=1, keepdims=True)
    return np.divide(a, n, out=np.zeros_like(a), where=n > 0)
