"""The "simulated" 2D backend: annotation images stand in for the detector, SAM, CLIP, LSeg and the tracker.

It is driven by a frame's ground-truth id images (``frame.gt_objects``, ``frame.gt_parts``) and the scene's names
(:class:`~opennerf_core.types.SceneLabels`, handed over with ``set_labels``), and it reproduces, each behind a knob of
:class:`SimulatedConfig`, the failures that Open-NeRF's integrate-and-distill exists for:

- proposals missing in some views, jittered boxes, granularity that changes between views (a part proposed instead of
  its object, parts merged into their object, part boxes missing);
- masks with noisy boundaries, restricted to their prompt box;
- crop embeddings that drift towards a distractor when the object is occluded or seen from its "poorly recognised"
  side (a per-object pseudo-random front direction);
- tracks that swap ids, fragment into fresh ids for a stretch of frames, get lost, and mislabel boundary pixels;
- coarse, blurred, noisy per-pixel features (LSeg-like).

The embedding space is all-MiniLM-L6-v2's (:class:`~opennerf_core.backends.minilm.MiniLMTextEncoder`): the "clean"
embedding of a region is the text embedding of its name, so language queries score against it meaningfully.

Frames without depth get no viewing-angle or occlusion effects (both need 3D); the other failures still apply.

Randomness is seeded per (``seed``, ``frame.index``, what is drawn, which region): the same frame gives the same output
whatever else was processed before, and raising a probability knob only adds failures (the uniforms do not move).
"""

from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from opennerf_core.backends.base import (
    Backend2D,
    ImageEncoder,
    MaskGenerator,
    PixelFeatureExtractor,
    RegionProposer,
    TextEncoder,
    Tracker,
)
from opennerf_core.imaging import box_iou
from opennerf_core.types import LEVELS, Frame, SceneLabels

BACKEND_NAME = "simulated"

FRESH_TRACK_BASE = 1 << 24
"""Fragmented tracks get ids from here up (annotation ids are uint16, so they never collide)."""

# Tags that separate the random streams of the components (the second word of every seed sequence).
_TAG_FRONT, _TAG_PROPOSE, _TAG_MASK, _TAG_DISTRACT, _TAG_NOISE = 1, 2, 3, 4, 5
_TAG_FRAGMENT, _TAG_PHASE, _TAG_LOSS, _TAG_SWAP, _TAG_BOUNDARY, _TAG_PIXELS = 6, 7, 8, 9, 10, 11


@dataclass
class SimulatedConfig:
    """Knobs of the simulated backend. Every failure knob at 0 (and ``pixel_quality`` at 1) gives clean output."""

    seed: int = 0
    """Seed of every random draw (combined with the frame index, so each frame is reproducible on its own)."""

    # --- region proposer --------------------------------------------------------------------------------------
    min_region_pixels: int = 16
    """Annotated regions with fewer visible pixels are not proposed (a detector misses specks)."""
    drop_prob: float = 0.15
    """Probability that a region gets no proposal in a view (at both levels)."""
    box_jitter: float = 0.05
    """Std of each box edge's offset, as a fraction of the box's width (x edges) or height (y edges)."""
    split_part_prob: float = 0.15
    """Object level: probability that an object's box is replaced by the box of one of its visible parts."""
    merge_parts_prob: float = 0.15
    """Part level: probability that an object's parts are proposed as one box around the whole object."""
    part_drop_prob: float = 0.1
    """Part level: extra probability (on top of ``drop_prob``) that a single part box is missing."""
    partless_objects_at_part_level: bool = True
    """Part level: propose objects that have no visible part as a whole (SAM's finest mask of a simple object)."""

    # --- mask generator (SAM-like) ----------------------------------------------------------------------------
    min_fit_iou: float = 0.3
    """A box whose best-fitting annotated region (by bounding-box IoU) is below this gets an empty mask."""
    boundary_noise_prob: float = 0.5
    """Probability that a mask is eroded or dilated (50/50) at its boundary."""
    boundary_noise_px: int = 2
    """Largest erosion/dilation radius in pixels (drawn uniformly from 1..this)."""

    # --- image encoder (CLIP-like crops) ----------------------------------------------------------------------
    angle_penalty: float = 0.85
    """Recognition quality seen from an object's worst side is ``1 - angle_penalty`` (q_min)."""
    angle_exponent: float = 1.0
    """Shape of the fall-off: ``q_angle = 1 - angle_penalty * ((1 - cos(angle to front)) / 2) ** angle_exponent``."""
    front_max_elevation_deg: float = 30.0
    """Each object's front direction has a random azimuth and an elevation within +- this (world z up, REP 103)."""
    occlusion_penalty: float = 0.8
    """Quality is multiplied by ``1 - occlusion_penalty * occluded_fraction``."""
    large_region_fraction: float = 0.15
    """Masks covering at least this fraction of the image are recognised cleanly (no angle or occlusion effect):
    what fills the view fills its crop (1: never)."""
    occlusion_box_margin: float = 0.25
    """The mask's box is grown by this fraction of its size (+2 px) to look for occluder pixels."""
    occlusion_depth_margin: float = 0.03
    """An object occludes another when, along their shared image boundary, it is nearer by more than this (m)."""
    noise_std: float = 0.15
    """Std of the isotropic noise added to each crop embedding (noise vector ~ N(0, I/D), so about this long)."""
    occluder_distractor_prob: float = 0.7
    """When a mask is occluded, probability that its distractor is the occluder (else one from the pool below)."""
    neighbour_candidates: int = 2
    """How many of the nearest other visible objects (image distance) join the distractor pool."""
    generic_phrases: tuple[str, ...] = ("object", "thing", "stuff")
    """Generic phrases in the distractor pool (and the pixel features' generic embedding)."""
    object_min_fraction: float = 0.5
    """A mask covers an object when at least this fraction of its pixels belongs to it; else it is background."""
    part_min_fraction: float = 0.6
    """A mask is named after a part when at least this fraction of its pixels belongs to the part ..."""
    part_max_relative_area: float = 0.6
    """... and it is smaller than this fraction of the object's visible area (1: any mask short of the whole)."""
    background_phrase: str = "background"
    """Name of unannotated pixels (masks mostly on background, pixel-feature cells with no object)."""
    unknown_name: str = "object"
    """Name used for annotated ids that the labels do not name."""

    # --- tracker ----------------------------------------------------------------------------------------------
    swap_prob: float = 0.1
    """Probability per frame and level that two visible tracks swap ids for that frame."""
    fragment_prob: float = 0.1
    """Probability per track and stretch of ``fragment_length`` frames that the track gets a fresh id there."""
    fragment_length: int = 6
    """Length of a stretch (frames); stretches start at a per-track offset so tracks do not fragment in step."""
    track_loss_prob: float = 0.02
    """Probability per frame that a track is lost (its pixels untracked, id 0)."""
    boundary_error_prob: float = 0.3
    """Probability that a pixel near a region boundary takes a neighbouring pixel's id."""
    boundary_error_px: int = 1
    """Width of that boundary band and the largest offset of the copied neighbour (pixels)."""

    # --- pixel features (LSeg-like, background level) ---------------------------------------------------------
    pixel_stride: int = 4
    """The feature grid samples every ``pixel_stride``-th pixel (cell centres)."""
    pixel_quality: float = 0.6
    """Weight of the region's name embedding in a cell (the rest is the generic embedding); 1 = clean."""
    pixel_view_effects: bool = True
    """Multiply a cell's quality by its object's viewing-angle quality (per-pixel features suffer as crops do)."""
    pixel_distractor_weight: float = 0.5
    """Share of a cell's ``1 - quality`` that goes to a distractor of its object in this view (drawn from the crop
    encoder's pool: nearby objects, generic phrases) instead of the generic embedding."""
    pixel_noise_std: float = 0.2
    """Std of the per-cell noise (as ``noise_std``)."""
    pixel_blur_sigma: float = 1.0
    """Gaussian blur of the feature grid, in cells (0 = none)."""

    def __post_init__(self) -> None:
        probs = (
            "drop_prob split_part_prob merge_parts_prob part_drop_prob boundary_noise_prob angle_penalty "
            "occlusion_penalty occluder_distractor_prob object_min_fraction part_min_fraction part_max_relative_area "
            "swap_prob fragment_prob track_loss_prob boundary_error_prob pixel_quality min_fit_iou "
            "large_region_fraction "
            "pixel_distractor_weight"
        )
        for name in probs.split():
            value = getattr(self, name)
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"SimulatedConfig.{name} must be in [0, 1], got {value}")
        nonneg = "box_jitter angle_exponent occlusion_box_margin occlusion_depth_margin noise_std pixel_noise_std"
        for name in (nonneg + " pixel_blur_sigma front_max_elevation_deg").split():
            if float(getattr(self, name)) < 0:
                raise ValueError(f"SimulatedConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("pixel_stride", "fragment_length"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SimulatedConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("boundary_noise_px", "boundary_error_px", "min_region_pixels", "neighbour_candidates", "seed"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"SimulatedConfig.{name} must be >= 0, got {getattr(self, name)}")
        self.generic_phrases = tuple(self.generic_phrases)
        if not self.generic_phrases:
            raise ValueError("SimulatedConfig.generic_phrases must name at least one phrase")

    @classmethod
    def clean(cls, **overrides) -> SimulatedConfig:
        """A configuration with every failure switched off (outputs equal the annotations)."""
        clean = dict(
            drop_prob=0.0, box_jitter=0.0, split_part_prob=0.0, merge_parts_prob=0.0, part_drop_prob=0.0,
            boundary_noise_prob=0.0, angle_penalty=0.0, occlusion_penalty=0.0, noise_std=0.0, swap_prob=0.0,
            fragment_prob=0.0, track_loss_prob=0.0, boundary_error_prob=0.0, pixel_quality=1.0,
            pixel_noise_std=0.0, pixel_blur_sigma=0.0,
        )  # fmt: skip
        clean.update(overrides)
        return cls(**clean)


# ---------------------------------------------------------------------------------------------------------------
# Per-frame analysis of the annotation, shared by all components.


@dataclass(frozen=True)
class Region:
    """One annotated region visible in a frame."""

    id: int
    kind: str
    """"object" or "part"."""
    object_id: int
    """The object it belongs to (itself for objects; 0 when a part lies on no object pixel)."""
    area: int
    box: tuple[int, int, int, int]
    """x0, y0, x1, y1 in pixels, x1/y1 exclusive."""
    centroid: tuple[float, float]
    """Mean pixel (x, y)."""


@dataclass
class _FrameInfo:
    objects: np.ndarray  # [H, W] int64
    parts: np.ndarray  # [H, W] int64
    regions: dict[int, Region]
    parts_of: dict[int, list[int]]  # object id -> its visible part ids (sorted)
    q_angle: dict[int, float]  # object id -> viewing-angle quality
    occluders: dict[int, set[int]]  # object id -> objects nearer than it along a shared boundary


def _label_stats(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``[H, W]`` int ids -> (ids [U], areas [U], boxes [U, 4] x0 y0 x1 y1 exclusive, centroids [U, 2]) of ids != 0."""
    ys, xs = np.nonzero(labels)
    if ys.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4), np.int64), np.zeros((0, 2))
    vals = labels[ys, xs]
    order = np.argsort(vals, kind="stable")
    vals, ys, xs = vals[order], ys[order], xs[order]
    ids, starts, areas = np.unique(vals, return_index=True, return_counts=True)
    boxes = np.stack(
        [
            np.minimum.reduceat(xs, starts),
            np.minimum.reduceat(ys, starts),
            np.maximum.reduceat(xs, starts) + 1,
            np.maximum.reduceat(ys, starts) + 1,
        ],
        axis=1,
    )
    centroids = np.stack([np.add.reduceat(xs, starts) / areas, np.add.reduceat(ys, starts) / areas], axis=1)
    return ids.astype(np.int64), areas.astype(np.int64), boxes.astype(np.int64), centroids


def _part_owners(objects: np.ndarray, parts: np.ndarray) -> dict[int, int]:
    """part id -> the object id most frequent under it (0 when it covers no object pixel)."""
    sel = parts > 0
    if not sel.any():
        return {}
    keys, counts = np.unique(parts[sel] * (1 << 32) + objects[sel], return_counts=True)
    pid, oid = keys >> 32, keys & 0xFFFFFFFF
    owners: dict[int, tuple[int, int]] = {}
    for p, o, c in zip(pid.tolist(), oid.tolist(), counts.tolist()):
        if o != 0 and c > owners.get(p, (0, -1))[1]:
            owners[p] = (o, c)
    return {p: owners.get(p, (0, 0))[0] for p in np.unique(pid).tolist()}


def _valid_depth(depth: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    if depth is None:
        return None
    depth = np.asarray(depth, np.float64)
    if depth.shape != shape:
        raise ValueError(f"simulated backend: frame.depth must be [H, W] = {shape}, got {depth.shape}")
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)


def _object_centres(
    objects: np.ndarray, depth: np.ndarray, K: np.ndarray, pose_c2w: np.ndarray
) -> dict[int, np.ndarray]:
    """object id -> ``[3]`` world mean of its back-projected pixels (objects without valid depth are left out)."""
    sel = (objects > 0) & np.isfinite(depth)
    if not sel.any():
        return {}
    vs, us = np.nonzero(sel)
    d = depth[vs, us]
    pix = np.stack([us, vs, np.ones_like(us)], axis=0).astype(np.float64)  # [3, N]
    cam = (np.linalg.inv(K) @ pix) * d  # [3, N] optical frame, z = depth
    world = pose_c2w[:3, :3] @ cam + pose_c2w[:3, 3:4]  # [3, N]
    ids, inv = np.unique(objects[vs, us], return_inverse=True)
    n = np.bincount(inv)
    means = np.stack([np.bincount(inv, weights=world[i]) / n for i in range(3)], axis=1)  # [U, 3]
    return {int(i): means[j] for j, i in enumerate(ids.tolist())}


def _occluders(objects: np.ndarray, depth: np.ndarray, margin: float) -> dict[int, set[int]]:
    """object id -> ids of objects that are nearer than it by > margin along most of their shared 4-boundary.

    Comparing depths across the shared boundary tells an occlusion (a depth jump) from contact (an object standing on
    a table: continuous depth at the contact line), which a comparison of whole-object depths cannot.
    """
    pairs_a, pairs_b, nearer_b = [], [], []
    for a, b, da, db in (
        (objects[:, :-1], objects[:, 1:], depth[:, :-1], depth[:, 1:]),
        (objects[:-1, :], objects[1:, :], depth[:-1, :], depth[1:, :]),
    ):
        sel = (a != b) & (a > 0) & (b > 0) & np.isfinite(da) & np.isfinite(db)
        a, b, da, db = a[sel], b[sel], da[sel], db[sel]
        pairs_a += [a, b]
        pairs_b += [b, a]
        nearer_b += [db < da - margin, da < db - margin]
    a, b, nearer = np.concatenate(pairs_a), np.concatenate(pairs_b), np.concatenate(nearer_b)
    if a.size == 0:
        return {}
    keys, inv = np.unique(a * (1 << 32) + b, return_inverse=True)
    frac = np.bincount(inv, weights=nearer.astype(np.float64)) / np.bincount(inv)
    out: dict[int, set[int]] = {}
    for key, f in zip(keys.tolist(), frac.tolist()):
        if f > 0.5:
            out.setdefault(key >> 32, set()).add(key & 0xFFFFFFFF)
    return out


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x, dtype=np.float64), where=n > 1e-12)


class _SimWorld:
    """State shared by the simulated components: config, labels, the text encoder and per-frame analyses."""

    def __init__(self, config: SimulatedConfig, text_encoder: TextEncoder):
        self.config = config
        self.text_encoder = text_encoder
        self.labels = SceneLabels()
        self._lock = threading.Lock()
        self._infos: OrderedDict[tuple, tuple[tuple, _FrameInfo]] = OrderedDict()

    def set_labels(self, labels: SceneLabels) -> None:
        with self._lock:
            self.labels = SceneLabels(objects=dict(labels.objects), parts=dict(labels.parts))
            self._infos.clear()  # part owners come from the labels

    def rng(self, *keys: int) -> np.random.Generator:
        return np.random.default_rng([int(self.config.seed), *(int(k) & 0xFFFFFFFF for k in keys)])

    def name(self, region_id: int) -> str:
        if region_id == 0:
            return self.config.background_phrase
        name = self.labels.name_of(int(region_id))
        return name if name else self.config.unknown_name

    def embed(self, texts: list[str]) -> np.ndarray:
        """``[N, D] float64`` unit text embeddings."""
        return np.asarray(self.text_encoder.encode_text(list(texts)), np.float64).reshape(len(texts), -1)

    def generic_embedding(self) -> np.ndarray:
        return _unit(self.embed(list(self.config.generic_phrases)).sum(axis=0))

    def front(self, object_id: int) -> np.ndarray:
        """``[3]`` world unit vector: the side object ``object_id`` is best recognised from."""
        rng = self.rng(_TAG_FRONT, object_id)
        az = rng.uniform(0.0, 2.0 * np.pi)
        el = np.deg2rad(rng.uniform(-1.0, 1.0) * self.config.front_max_elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    def distractor_pool(self, info: _FrameInfo, kind: str, rid: int, oid: int) -> list[str]:
        """Phrases a crop of region ``rid`` (of object ``oid``) may be mistaken for in this view."""
        cfg = self.config
        me = info.regions[oid].centroid
        others = sorted(
            (r for r in info.regions.values() if r.kind == "object" and r.id != oid),
            key=lambda r: ((r.centroid[0] - me[0]) ** 2 + (r.centroid[1] - me[1]) ** 2, r.id),
        )
        pool = [self.name(r.id) for r in others[: cfg.neighbour_candidates]]
        if kind == "part":  # a part crop is easily taken for its whole object or a sibling part
            pool += [self.name(oid)] + [self.name(p) for p in info.parts_of.get(oid, []) if p != rid]
        own = self.name(rid)
        return [p for p in dict.fromkeys(pool) if p != own] + list(cfg.generic_phrases)

    def info(self, frame: Frame) -> _FrameInfo:
        if frame.gt_objects is None:
            raise ValueError(
                f"simulated backend: frame {frame.index} has no gt_objects; it is driven by annotation images "
                "(record /opennerf/gt/objects or pick a real backend)"
            )
        # The entry keeps the frame's arrays alive, so their ids cannot be reused by another frame while cached.
        arrays = (frame.gt_objects, frame.gt_parts, frame.depth, frame.K, frame.pose_c2w)
        key = (frame.index, frame.stamp_ns, *map(id, arrays))
        with self._lock:
            if key in self._infos:
                self._infos.move_to_end(key)
                return self._infos[key][1]
        info = self._analyse(frame)
        with self._lock:
            self._infos[key] = (arrays, info)
            while len(self._infos) > 8:
                self._infos.popitem(last=False)
        return info

    def _analyse(self, frame: Frame) -> _FrameInfo:
        objects = np.asarray(frame.gt_objects).astype(np.int64)
        if objects.ndim != 2:
            raise ValueError(f"simulated backend: frame.gt_objects must be [H, W], got shape {objects.shape}")
        if frame.gt_parts is None:
            parts = np.zeros_like(objects)
        else:
            parts = np.asarray(frame.gt_parts).astype(np.int64)
            if parts.shape != objects.shape:
                raise ValueError(f"simulated backend: frame.gt_parts must be {objects.shape}, got {parts.shape}")
        labels = self.labels
        regions: dict[int, Region] = {}
        for kind, image in (("object", objects), ("part", parts)):
            ids, areas, boxes, cents = _label_stats(image)
            owners = _part_owners(objects, parts) if kind == "part" else {}
            for i, rid in enumerate(ids.tolist()):
                if kind == "object":
                    owner = rid
                elif rid in labels.parts and labels.parts[rid][1] in regions:
                    owner = labels.parts[rid][1]
                else:
                    owner = owners.get(rid, 0)
                regions[rid] = Region(rid, kind, owner, int(areas[i]), tuple(boxes[i].tolist()), tuple(cents[i]))
        parts_of: dict[int, list[int]] = {}
        for r in regions.values():
            if r.kind == "part" and r.object_id:
                parts_of.setdefault(r.object_id, []).append(r.id)
        for v in parts_of.values():
            v.sort()
        q_angle: dict[int, float] = {}
        occluders: dict[int, set[int]] = {}
        depth = _valid_depth(frame.depth, objects.shape)
        if depth is not None:
            K = np.asarray(frame.K, np.float64)
            pose = np.asarray(frame.pose_c2w, np.float64)
            cam_pos = pose[:3, 3]
            cfg = self.config
            for oid, centre in _object_centres(objects, depth, K, pose).items():
                cos = float(np.dot(_unit(cam_pos - centre), self.front(oid)))
                side = (1.0 - cos) / 2.0  # 0 = seen from its front, 1 = from its back
                q_angle[oid] = 1.0 - cfg.angle_penalty * side**cfg.angle_exponent
            occluders = _occluders(objects, depth, self.config.occlusion_depth_margin)
        return _FrameInfo(objects, parts, regions, parts_of, q_angle, occluders)


class _Component:
    def __init__(self, world: _SimWorld):
        self._world = world

    def set_labels(self, labels: SceneLabels) -> None:
        self._world.set_labels(labels)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({BACKEND_NAME}, seed={self._world.config.seed})"


def _check_level(level: str) -> int:
    if level not in LEVELS:
        raise ValueError(f"simulated backend: level must be one of {LEVELS}, got {level!r}")
    return LEVELS.index(level)


# ---------------------------------------------------------------------------------------------------------------
# Components.


class SimulatedRegionProposer(_Component, RegionProposer):
    """Boxes of the annotated objects ("object") or parts ("part"), with drops, jitter and granularity changes."""

    name = f"{BACKEND_NAME}-proposer"

    def propose(self, frame: Frame, level: str) -> np.ndarray:
        lv = _check_level(level)
        info = self._world.info(frame)
        cfg = self._world.config
        big = {rid: r for rid, r in info.regions.items() if r.area >= max(cfg.min_region_pixels, 1)}
        boxes: list[tuple[int, int, int, int]] = []
        keys: list[int] = []  # the region each box came from, to seed its jitter
        for oid in sorted(r.id for r in big.values() if r.kind == "object"):
            rng = self._world.rng(frame.index, _TAG_PROPOSE, lv, oid)
            u_drop, u_gran, u_pick = rng.random(3)
            part_ids = [p for p in info.parts_of.get(oid, []) if p in big]
            if level == "object" or not part_ids:
                if level == "part" and not cfg.partless_objects_at_part_level:
                    continue
                if u_drop < cfg.drop_prob:
                    continue
                chosen = big[oid]
                if level == "object" and part_ids and u_gran < cfg.split_part_prob:
                    chosen = big[part_ids[int(u_pick * len(part_ids))]]
                boxes.append(chosen.box)
                keys.append(chosen.id)
            elif u_gran < cfg.merge_parts_prob:
                if u_drop >= cfg.drop_prob:
                    boxes.append(big[oid].box)
                    keys.append(oid)
            else:
                for pid in part_ids:
                    p_drop, p_missing = self._world.rng(frame.index, _TAG_PROPOSE, lv, oid, pid).random(2)
                    if p_drop >= cfg.drop_prob and p_missing >= cfg.part_drop_prob:
                        boxes.append(big[pid].box)
                        keys.append(pid)
        if not boxes:
            return np.zeros((0, 4), np.float32)
        out = np.asarray(boxes, np.float64)  # [K, 4]
        if cfg.box_jitter > 0:
            size = np.stack([out[:, 2] - out[:, 0], out[:, 3] - out[:, 1]] * 2, axis=1)
            noise = np.stack(
                [self._world.rng(frame.index, _TAG_PROPOSE, lv, 0, key).standard_normal(4) for key in keys]
            )
            out = out + noise * cfg.box_jitter * size
        h, w = info.objects.shape
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, w)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, h)
        out[:, 2] = np.maximum(out[:, 2], np.minimum(out[:, 0] + 1, w))
        out[:, 0] = np.minimum(out[:, 0], out[:, 2] - 1)
        out[:, 3] = np.maximum(out[:, 3], np.minimum(out[:, 1] + 1, h))
        out[:, 1] = np.minimum(out[:, 1], out[:, 3] - 1)
        return out.astype(np.float32)


def _check_masks(frame_shape: tuple[int, int], masks: np.ndarray, who: str) -> np.ndarray:
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.shape[1:] != frame_shape:
        raise ValueError(f"{who}: masks must be [K, H, W] with H, W = {frame_shape}, got shape {masks.shape}")
    return masks.astype(bool, copy=False)


class SimulatedMaskGenerator(_Component, MaskGenerator):
    """Box -> the annotated region (object or part) whose bounding box fits it best, cut to the box, noisy edges."""

    name = f"{BACKEND_NAME}-masks"

    def segment(self, frame: Frame, boxes: np.ndarray) -> np.ndarray:
        info = self._world.info(frame)
        cfg = self._world.config
        h, w = info.objects.shape
        boxes = np.asarray(boxes, np.float64)
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"SimulatedMaskGenerator.segment: boxes must be [K, 4] x0 y0 x1 y1, got {boxes.shape}")
        out = np.zeros((boxes.shape[0], h, w), bool)
        # Larger regions first, so an exact tie in IoU (a part spanning its object's box) goes to the whole.
        regions = sorted(info.regions.values(), key=lambda r: (-r.area, r.id))
        if not regions or boxes.shape[0] == 0:
            return out
        iou = box_iou(boxes, np.asarray([r.box for r in regions], np.float64))  # [K, R]
        best = np.argmax(iou, axis=1)
        for k, (box, j) in enumerate(zip(boxes, best)):
            if iou[k, j] < cfg.min_fit_iou or iou[k, j] <= 0:
                continue
            region = regions[j]
            image = info.objects if region.kind == "object" else info.parts
            x0, y0 = int(np.floor(max(box[0], 0))), int(np.floor(max(box[1], 0)))
            x1, y1 = int(np.ceil(min(box[2], w))), int(np.ceil(min(box[3], h)))
            crop = image[y0:y1, x0:x1] == region.id
            crop = self._boundary_noise(crop, frame.index, k)
            out[k, y0:y1, x0:x1] = crop
        return out

    def _boundary_noise(self, crop: np.ndarray, frame_index: int, k: int) -> np.ndarray:
        cfg = self._world.config
        if cfg.boundary_noise_px < 1 or not crop.any():
            return crop
        from scipy import ndimage  # imported here: importing this module stays cheap

        rng = self._world.rng(frame_index, _TAG_MASK, k)
        u, grow, radius = rng.random(), rng.random() < 0.5, int(rng.integers(1, cfg.boundary_noise_px + 1))
        if u >= cfg.boundary_noise_prob:
            return crop
        if grow:
            return ndimage.binary_dilation(crop, iterations=radius)
        eroded = ndimage.binary_erosion(crop, iterations=radius, border_value=1)
        return eroded if eroded.any() else crop  # SAM does not return nothing for a thin object


@dataclass(frozen=True)
class MaskReport:
    """Why the simulated image encoder gave a mask the embedding it did (for tests and tuning)."""

    kind: str
    """"object", "part", "background" (mostly unannotated pixels) or "empty" (no pixels)."""
    region_id: int
    """The object or part it is named after (0 for background/empty)."""
    object_id: int
    name: str
    q_angle: float
    occluded_fraction: float
    quality: float
    """``q_angle * (1 - occlusion_penalty * occluded_fraction)``: weight of the true name embedding."""
    distractor: str
    """Phrase the embedding drifts towards with weight ``1 - quality``."""
    occluder_id: int


class SimulatedImageEncoder(_Component, ImageEncoder):
    """Name embedding of the region a mask covers, degraded by viewing angle and occlusion towards a distractor."""

    name = f"{BACKEND_NAME}-image-encoder"

    def __init__(self, world: _SimWorld):
        super().__init__(world)
        self.embedding_dim = int(world.text_encoder.embedding_dim)

    def encode_masks(self, frame: Frame, masks: np.ndarray) -> np.ndarray:
        return self.encode_masks_with_reports(frame, masks)[0]

    def explain(self, frame: Frame, masks: np.ndarray) -> list[MaskReport]:
        """What each mask was recognised as, and how badly (no embeddings computed)."""
        info = self._world.info(frame)
        masks = _check_masks(info.objects.shape, masks, "SimulatedImageEncoder.explain")
        return [self._report(frame, info, m, k) for k, m in enumerate(masks)]

    def encode_masks_with_reports(self, frame: Frame, masks: np.ndarray) -> tuple[np.ndarray, list[MaskReport]]:
        """``[K, H, W]`` masks -> (``[K, D] float32`` unit embeddings, one :class:`MaskReport` per mask)."""
        reports = self.explain(frame, masks)
        d = self.embedding_dim
        if not reports:
            return np.zeros((0, d), np.float32), reports
        world, cfg = self._world, self._world.config
        phrases = list(dict.fromkeys([r.name for r in reports] + [r.distractor for r in reports]))
        table = dict(zip(phrases, world.embed(phrases)))
        generic = world.generic_embedding()
        out = np.zeros((len(reports), d))
        for k, r in enumerate(reports):
            if r.kind == "empty":
                out[k] = generic  # a blank crop: nothing recognisable
                continue
            noise = world.rng(frame.index, _TAG_NOISE, r.region_id, k).standard_normal(d) / np.sqrt(d)
            out[k] = r.quality * table[r.name] + (1.0 - r.quality) * table[r.distractor] + cfg.noise_std * noise
        return _unit(out).astype(np.float32), reports

    def _report(self, frame: Frame, info: _FrameInfo, mask: np.ndarray, k: int) -> MaskReport:
        world, cfg = self._world, self._world.config
        area = int(mask.sum())
        if area == 0:
            return MaskReport("empty", 0, 0, "", 1.0, 0.0, 1.0, cfg.generic_phrases[0], 0)
        oid, ofrac = _dominant(info.objects[mask])
        if oid == 0 or ofrac < cfg.object_min_fraction:
            rng = world.rng(frame.index, _TAG_DISTRACT, 0, k)
            distractor = cfg.generic_phrases[int(rng.integers(len(cfg.generic_phrases)))]
            return MaskReport("background", 0, 0, cfg.background_phrase, 1.0, 0.0, 1.0, distractor, 0)
        kind, rid = "object", oid
        pid, pfrac = _dominant(info.parts[mask])
        obj_area = info.regions[oid].area
        if pid and pfrac >= cfg.part_min_fraction and area < cfg.part_max_relative_area * obj_area:
            kind, rid = "part", pid
        q_angle = info.q_angle.get(oid, 1.0)
        occ_frac, occluder = self._occlusion(info, mask, oid)
        quality = float(np.clip(q_angle * (1.0 - cfg.occlusion_penalty * occ_frac), 0.0, 1.0))
        if mask.mean() >= cfg.large_region_fraction:
            # A region that fills much of the view fills its crop too: recognised from any side (a floor, a table).
            q_angle, quality = 1.0, 1.0
        distractor = self._distractor(frame, info, kind, rid, oid, occluder, k)
        return MaskReport(kind, rid, oid, world.name(rid), q_angle, occ_frac, quality, distractor, occluder)

    def _occlusion(self, info: _FrameInfo, mask: np.ndarray, oid: int) -> tuple[float, int]:
        """(fraction of the mask's grown box taken by nearer objects relative to them + the mask, main occluder)."""
        nearer = info.occluders.get(oid)
        if not nearer:
            return 0.0, 0
        ys, xs = np.nonzero(mask)
        x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
        mx = self._world.config.occlusion_box_margin * (x1 - x0) + 2
        my = self._world.config.occlusion_box_margin * (y1 - y0) + 2
        h, w = mask.shape
        crop = info.objects[max(0, int(y0 - my)) : min(h, int(np.ceil(y1 + my))),
                            max(0, int(x0 - mx)) : min(w, int(np.ceil(x1 + mx)))]  # fmt: skip
        ids, counts = np.unique(crop[np.isin(crop, list(nearer))], return_counts=True)
        if ids.size == 0:
            return 0.0, 0
        n_occ = int(counts.sum())
        return n_occ / (n_occ + int(mask.sum())), int(ids[np.argmax(counts)])

    def _distractor(self, frame: Frame, info: _FrameInfo, kind: str, rid: int, oid: int, occluder: int, k: int) -> str:
        world, cfg = self._world, self._world.config
        rng = world.rng(frame.index, _TAG_DISTRACT, rid, k)
        u, pick = rng.random(), rng.random()
        if occluder and u < cfg.occluder_distractor_prob:
            return world.name(occluder)
        pool = world.distractor_pool(info, kind, rid, oid)
        return pool[int(pick * len(pool))]


def _dominant(values: np.ndarray) -> tuple[int, float]:
    """(most frequent non-zero value, its share of all values); (0, 0) when all are zero."""
    nz = values[values != 0]
    if nz.size == 0:
        return 0, 0.0
    ids, counts = np.unique(nz, return_counts=True)
    j = int(np.argmax(counts))
    return int(ids[j]), float(counts[j]) / values.size


class SimulatedTracker(_Component, Tracker):
    """Per-pixel track ids from the annotation, with swaps, fragments, losses and boundary errors.

    Scheme: at "object" the id of a pixel is its object id; at "part" it is its part id, falling back to its object
    id on object pixels that no part covers (so every annotated pixel is tracked at both levels; object and part ids
    never collide). Background is 0. Without errors the track ids are the annotation ids themselves. Errors are
    drawn per (seed, frame index), so the tracker keeps no state: frames may be re-run in any order.
    """

    name = f"{BACKEND_NAME}-tracker"

    def track(self, frame: Frame, level: str, masks: np.ndarray, embeddings: np.ndarray) -> np.ndarray:
        lv = _check_level(level)
        info = self._world.info(frame)
        base = info.objects if level == "object" else np.where(info.parts > 0, info.parts, info.objects)
        uniq, inv = np.unique(base, return_inverse=True)
        mapped = np.array([self._track_id(frame.index, lv, int(t)) for t in uniq.tolist()], np.int64)
        mapped = self._swap(frame.index, lv, mapped)
        ids = mapped[inv.reshape(base.shape)]
        return self._boundary_errors(frame.index, lv, ids).astype(np.int32)

    def _track_id(self, frame_index: int, lv: int, tid: int) -> int:
        if tid == 0:
            return 0
        cfg, world = self._world.config, self._world
        if world.rng(frame_index, _TAG_LOSS, lv, tid).random() < cfg.track_loss_prob:
            return 0
        phase = int(world.rng(_TAG_PHASE, lv, tid).integers(cfg.fragment_length))
        stretch = (frame_index + phase) // cfg.fragment_length
        if world.rng(_TAG_FRAGMENT, lv, tid, stretch).random() < cfg.fragment_prob:
            return FRESH_TRACK_BASE + (stretch % 32000) * 65536 + (tid % 65536)
        return tid

    def _swap(self, frame_index: int, lv: int, mapped: np.ndarray) -> np.ndarray:
        cfg = self._world.config
        live = np.flatnonzero(mapped != 0)
        rng = self._world.rng(frame_index, _TAG_SWAP, lv)
        if rng.random() >= cfg.swap_prob or live.size < 2:
            return mapped
        a, b = rng.choice(live, size=2, replace=False)
        mapped = mapped.copy()
        mapped[[a, b]] = mapped[[b, a]]
        return mapped

    def _boundary_errors(self, frame_index: int, lv: int, ids: np.ndarray) -> np.ndarray:
        cfg = self._world.config
        if cfg.boundary_error_prob <= 0 or cfg.boundary_error_px < 1:
            return ids
        from scipy import ndimage

        edge = np.zeros(ids.shape, bool)
        dx, dy = ids[:, 1:] != ids[:, :-1], ids[1:, :] != ids[:-1, :]
        edge[:, 1:] |= dx
        edge[:, :-1] |= dx
        edge[1:, :] |= dy
        edge[:-1, :] |= dy
        if cfg.boundary_error_px > 1:
            edge = ndimage.binary_dilation(edge, iterations=cfg.boundary_error_px - 1)
        rng = self._world.rng(frame_index, _TAG_BOUNDARY, lv)
        ys, xs = np.nonzero(edge)
        hit = rng.random(ys.size) < cfg.boundary_error_prob
        ys, xs = ys[hit], xs[hit]
        step = rng.integers(1, cfg.boundary_error_px + 1, ys.size)
        direction = rng.integers(0, 4, ys.size)
        sy = np.clip(ys + np.array([0, 0, 1, -1])[direction] * step, 0, ids.shape[0] - 1)
        sx = np.clip(xs + np.array([1, -1, 0, 0])[direction] * step, 0, ids.shape[1] - 1)
        out = ids.copy()
        out[ys, xs] = ids[sy, sx]
        return out


class SimulatedPixelFeatures(_Component, PixelFeatureExtractor):
    """A coarse grid of noisy, blurred name embeddings of the object under each cell (LSeg-like)."""

    name = f"{BACKEND_NAME}-pixel-features"

    def __init__(self, world: _SimWorld):
        super().__init__(world)
        self.embedding_dim = int(world.text_encoder.embedding_dim)

    def grid_shape(self, height: int, width: int) -> tuple[int, int]:
        s = self._world.config.pixel_stride
        return -(-height // s), -(-width // s)

    def extract(self, frame: Frame) -> np.ndarray:
        info = self._world.info(frame)
        world, cfg = self._world, self._world.config
        h, w = info.objects.shape
        s = cfg.pixel_stride
        rows = np.minimum(np.arange(0, h, s) + s // 2, h - 1)
        cols = np.minimum(np.arange(0, w, s) + s // 2, w - 1)
        cells = info.objects[np.ix_(rows, cols)]  # [h', w'] object id under each cell centre
        uniq, inv = np.unique(cells, return_inverse=True)
        region = world.embed([world.name(int(i)) for i in uniq])  # [U, D]
        quality = np.full(uniq.size, cfg.pixel_quality)
        if cfg.pixel_view_effects:
            quality *= np.array([info.q_angle.get(int(i), 1.0) for i in uniq])
        # What a cell drifts to: the generic embedding, plus (for objects) this view's distractor of the object.
        drift = np.repeat(world.generic_embedding()[None], uniq.size, axis=0)  # [U, D]
        for j, oid in enumerate(uniq.tolist()):
            if oid and cfg.pixel_distractor_weight > 0:
                pool = world.distractor_pool(info, "object", oid, oid)
                pick = world.rng(frame.index, _TAG_PIXELS, oid).random()
                wd = cfg.pixel_distractor_weight
                drift[j] = (1.0 - wd) * drift[j] + wd * world.embed([pool[int(pick * len(pool))]])[0]
        mixed = quality[:, None] * region + (1.0 - quality[:, None]) * drift  # [U, D]
        feats = mixed[inv.reshape(cells.shape)]  # [h', w', D]
        if cfg.pixel_noise_std > 0:
            noise = world.rng(frame.index, _TAG_PIXELS).standard_normal(feats.shape) / np.sqrt(feats.shape[-1])
            feats = feats + cfg.pixel_noise_std * noise
        if cfg.pixel_blur_sigma > 0:
            from scipy import ndimage

            feats = ndimage.gaussian_filter(
                feats, sigma=(cfg.pixel_blur_sigma, cfg.pixel_blur_sigma, 0), mode="nearest"
            )
        return _unit(feats).astype(np.float32)


def make_simulated_backend(
    config: SimulatedConfig | None = None,
    text_encoder: TextEncoder | None = None,
    labels: SceneLabels | None = None,
    **overrides,
) -> Backend2D:
    """Build the simulated backend; ``overrides`` replace fields of ``config`` (e.g. ``seed=3, drop_prob=0``).

    ``text_encoder`` defaults to the process-wide :func:`~opennerf_core.backends.minilm.shared_minilm_encoder`.
    """
    config = config or SimulatedConfig()
    if overrides:
        fields = {f.name for f in dataclasses.fields(SimulatedConfig)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise ValueError(f"simulated backend: unknown option(s) {unknown}; SimulatedConfig has {sorted(fields)}")
        config = dataclasses.replace(config, **overrides)
    if text_encoder is None:
        from opennerf_core.backends.minilm import shared_minilm_encoder

        text_encoder = shared_minilm_encoder()
    world = _SimWorld(config, text_encoder)
    if labels is not None:
        world.set_labels(labels)
    return Backend2D(
        name=BACKEND_NAME,
        proposer=SimulatedRegionProposer(world),
        masks=SimulatedMaskGenerator(world),
        image_encoder=SimulatedImageEncoder(world),
        text_encoder=text_encoder,
        tracker=SimulatedTracker(world),
        pixel_features=SimulatedPixelFeatures(world),
    )
