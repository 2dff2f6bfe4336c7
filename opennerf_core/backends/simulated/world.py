"""What the simulated components share: the config, the labels, the text encoder, seeded random streams and the
per-frame analysis of the annotation (regions, parts, viewing-angle quality, occluders, colours, spurious patches)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from opennerf_core.backends.base import TextEncoder
from opennerf_core.backends.simulated.config import SimulatedConfig
from opennerf_core.types import LEVELS, Frame, SceneLabels

BACKEND_NAME = "simulated"

FRESH_TRACK_BASE = 1 << 24
"""Fragmented tracks get ids from here up (annotation ids are uint16, so they never collide)."""

# Tags that separate the random streams of the components (the second word of every seed sequence). Never renumber
# one: outputs for a given seed would change.
TAG_FRONT, TAG_PROPOSE, TAG_MASK, TAG_DISTRACT, TAG_NOISE = 1, 2, 3, 4, 5
TAG_FRAGMENT, TAG_PHASE, TAG_LOSS, TAG_SWAP, TAG_BOUNDARY, TAG_PIXELS = 6, 7, 8, 9, 10, 11
TAG_MERGE, TAG_LEAK, TAG_HOLE, TAG_SHADOW, TAG_TEXTURE, TAG_GAP = 12, 13, 14, 15, 16, 17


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


@dataclass(frozen=True, eq=False)
class Patch:
    """A region of the image that is no object: a cast shadow or a texture patch (see :mod:`.spurious`)."""

    kind: str
    """"shadow" or "texture"."""
    key: int
    """Distinct per patch of a frame (seeds its proposal's jitter)."""
    host_id: int
    """The annotated region it lies on (0: unannotated background)."""
    mask: np.ndarray
    """[H, W] bool"""
    box: tuple[int, int, int, int]


@dataclass
class FrameInfo:
    objects: np.ndarray  # [H, W] int64
    parts: np.ndarray  # [H, W] int64
    regions: dict[int, Region]
    parts_of: dict[int, list[int]]  # object id -> its visible part ids (sorted)
    q_angle: dict[int, float]  # object id -> viewing-angle quality
    occluders: dict[int, set[int]]  # object id -> objects nearer than it along a shared boundary
    colours: dict[int, np.ndarray]  # region id -> [3] mean RGB (empty when the frame's rgb does not fit)
    patches: list[Patch]

    def level_ids(self, kind: str) -> np.ndarray:
        """``[H, W]`` ids at the granularity of a region of ``kind``: object ids, or part ids over object ids."""
        return self.objects if kind == "object" else np.where(self.parts > 0, self.parts, self.objects)


def label_stats(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """``[H, W]`` bool (not empty) -> its bounding box x0, y0, x1, y1 (exclusive)."""
    ys, xs = np.nonzero(mask)
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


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


def _mean_colours(images: tuple[np.ndarray, ...], rgb: np.ndarray | None) -> dict[int, np.ndarray]:
    """region id -> ``[3]`` mean RGB of its pixels over the id images (none when ``rgb`` does not match them)."""
    if rgb is None:
        return {}
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[:2] != images[0].shape or rgb.shape[2] < 3:
        return {}
    flat = rgb[..., :3].reshape(-1, 3).astype(np.float64)
    out: dict[int, np.ndarray] = {}
    for image in images:
        ids, inv = np.unique(image.ravel(), return_inverse=True)
        n = np.bincount(inv)
        sums = np.stack([np.bincount(inv, weights=flat[:, c]) for c in range(3)], axis=1)
        out.update({int(i): sums[j] / n[j] for j, i in enumerate(ids.tolist()) if i != 0})
    return out


def _valid_depth(depth: np.ndarray | None, shape: tuple[int, int], name: str) -> np.ndarray | None:
    if depth is None:
        return None
    depth = np.asarray(depth, np.float64)
    if depth.shape != shape:
        raise ValueError(f"simulated backend: frame.{name} must be [H, W] = {shape}, got {depth.shape}")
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


def unit(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (zero rows stay zero), float64."""
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x, dtype=np.float64), where=n > 1e-12)


class SimWorld:
    """State shared by the simulated components: config, labels, the text encoder and per-frame analyses."""

    def __init__(self, config: SimulatedConfig, text_encoder: TextEncoder):
        self.config = config
        self.text_encoder = text_encoder
        self.labels = SceneLabels()
        self._lock = threading.Lock()
        self._infos: OrderedDict[tuple, tuple[tuple, FrameInfo]] = OrderedDict()
        self._gap: np.ndarray | None = None

    def set_labels(self, labels: SceneLabels) -> None:
        with self._lock:
            # Names only: aliases (the paraphrases a query may use) stay unseen, as they are by a real model.
            self.labels = SceneLabels(objects=dict(labels.objects), parts=dict(labels.parts))
            self._infos.clear()  # part owners come from the labels
            self._gap = None  # so does the modality direction

    def modality_direction(self) -> np.ndarray:
        """``[D]`` the fixed unit "image modality" direction g, the same for every image embedding.

        A seeded random direction made orthogonal to the text embeddings of the scene's names, the generic and
        background phrases and, as far as the space allows (at most 3/4 of its dimensions are used up), the found
        vocabulary (:mod:`opennerf_core.vocabulary`): for those texts the offset adds the same (zero) score, as
        CLIP's gap is a shift nearly orthogonal to its semantic variation ("Mind the Gap"). A random direction alone
        would add ``g . t`` ~ N(0, 1/D) per text: a bias that fusion cannot average away. Other texts (paraphrases,
        the labels' aliases, which the backend never sees) keep the part of that bias outside those names' span.
        """
        with self._lock:
            if self._gap is not None:
                return self._gap
            labels = self.labels
        from opennerf_core.vocabulary import FOUND_VOCABULARY

        cfg = self.config
        d = int(self.text_encoder.embedding_dim)
        names = [*labels.objects.values(), *(name for name, _ in labels.parts.values())]
        names += [*cfg.generic_phrases, cfg.background_phrase, cfg.unknown_name]
        names += list(FOUND_VOCABULARY)
        texts = list(dict.fromkeys(n for n in names if n))[: (3 * d) // 4]
        g = self.rng(TAG_GAP).standard_normal(d)
        if texts:
            basis = np.linalg.svd(self.embed(texts), full_matrices=False)[2]  # [N, D] orthonormal rows
            g = g - basis.T @ (basis @ g)
        gap = unit(g)
        with self._lock:
            self._gap = gap
        return gap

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
        return unit(self.embed(list(self.config.generic_phrases)).sum(axis=0))

    def front(self, object_id: int) -> np.ndarray:
        """``[3]`` world unit vector: the side object ``object_id`` is best recognised from."""
        rng = self.rng(TAG_FRONT, object_id)
        az = rng.uniform(0.0, 2.0 * np.pi)
        el = np.deg2rad(rng.uniform(-1.0, 1.0) * self.config.front_max_elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    def distractor_pool(self, info: FrameInfo, kind: str, rid: int, oid: int) -> list[str]:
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

    def similarity_weights(self, name: str, pool: list[str]) -> np.ndarray:
        """``[len(pool)]`` probabilities ``softmax(cos(name, phrase) / distractor_temperature)`` (uniform at 0)."""
        t = float(self.config.distractor_temperature)
        if t <= 0 or len(pool) < 2:
            return np.full(len(pool), 1.0 / max(len(pool), 1))
        emb = self.embed([name, *pool])
        logits = (emb[1:] @ emb[0]) / t
        w = np.exp(logits - logits.max())
        return w / w.sum()

    def pick_similar(self, name: str, pool: list[str], u: float) -> str:
        """The phrase of ``pool`` that the uniform ``u`` in [0, 1) picks under :meth:`similarity_weights` (one
        uniform per draw, so the draw is reproducible and a knob elsewhere cannot shift it)."""
        cum = np.cumsum(self.similarity_weights(name, pool))
        return pool[min(int(np.searchsorted(cum, u * cum[-1], side="right")), len(pool) - 1)]

    def info(self, frame: Frame) -> FrameInfo:
        if frame.gt_objects is None:
            raise ValueError(
                f"simulated backend: frame {frame.index} has no gt_objects; it is driven by annotation images "
                "(record /opennerf/gt/objects or pick a real backend)"
            )
        # The entry keeps the frame's arrays alive, so their ids cannot be reused by another frame while cached.
        arrays = (frame.gt_objects, frame.gt_parts, frame.gt_depth, frame.depth, frame.K, frame.pose_c2w, frame.rgb)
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

    def _analyse(self, frame: Frame) -> FrameInfo:
        from opennerf_core.backends.simulated.spurious import find_patches  # spurious.py builds on this module

        objects = np.asarray(frame.gt_objects).astype(np.int64)
        if objects.ndim != 2:
            raise ValueError(f"simulated backend: frame.gt_objects must be [H, W], got shape {objects.shape}")
        if frame.gt_parts is None:
            parts = np.zeros_like(objects)
        else:
            parts = np.asarray(frame.gt_parts).astype(np.int64)
            if parts.shape != objects.shape:
                raise ValueError(f"simulated backend: frame.gt_parts must be {objects.shape}, got {parts.shape}")
        labels, cfg = self.labels, self.config
        regions: dict[int, Region] = {}
        for kind, image in (("object", objects), ("part", parts)):
            ids, areas, boxes, cents = label_stats(image)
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
        # The scene's 3D: the annotation's ground-truth depth, else the depth camera's. Real models fail on occluded
        # and obliquely seen objects whether or not the robot has a depth camera.
        name = "gt_depth" if frame.gt_depth is not None else "depth"
        depth = _valid_depth(getattr(frame, name), objects.shape, name)
        if depth is not None:
            K = np.asarray(frame.K, np.float64)
            pose = np.asarray(frame.pose_c2w, np.float64)
            cam_pos = pose[:3, 3]
            for oid, centre in _object_centres(objects, depth, K, pose).items():
                cos = float(np.dot(unit(cam_pos - centre), self.front(oid)))
                side = (1.0 - cos) / 2.0  # 0 = seen from its front, 1 = from its back
                q_angle[oid] = 1.0 - cfg.angle_penalty * side**cfg.angle_exponent
            occluders = _occluders(objects, depth, cfg.occlusion_depth_margin)
        colours = _mean_colours((objects, parts), frame.rgb) if cfg.mask_leak_prob > 0 else {}
        info = FrameInfo(objects, parts, regions, parts_of, q_angle, occluders, colours, [])
        info.patches = find_patches(self, frame.index, info)
        return info


class Component:
    """Base of the simulated components: they share one :class:`SimWorld`."""

    def __init__(self, world: SimWorld):
        self._world = world

    def set_labels(self, labels: SceneLabels) -> None:
        self._world.set_labels(labels)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({BACKEND_NAME}, seed={self._world.config.seed})"


def check_level(level: str) -> int:
    if level not in LEVELS:
        raise ValueError(f"simulated backend: level must be one of {LEVELS}, got {level!r}")
    return LEVELS.index(level)


def check_masks(frame_shape: tuple[int, int], masks: np.ndarray, who: str) -> np.ndarray:
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.shape[1:] != frame_shape:
        raise ValueError(f"{who}: masks must be [K, H, W] with H, W = {frame_shape}, got shape {masks.shape}")
    return masks.astype(bool, copy=False)
