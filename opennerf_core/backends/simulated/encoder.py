"""The image encoder (CLIP-like crop embeddings): the name embedding of the region a mask covers, degraded by viewing
angle, occlusion and mixed crops towards a distractor drawn by text similarity, plus noise, and moved into the image
modality (the modality gap)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opennerf_core.backends.base import ImageEncoder
from opennerf_core.backends.simulated.world import (
    BACKEND_NAME,
    TAG_DISTRACT,
    TAG_NOISE,
    Component,
    FrameInfo,
    SimWorld,
    check_masks,
    unit,
)
from opennerf_core.types import Frame

SPURIOUS_MIN_IOU = 0.5
"""A mask whose IoU with one of the frame's spurious patches reaches this is that patch's crop."""


def apply_modality_gap(semantic: np.ndarray, gap: np.ndarray, cosine: float) -> np.ndarray:
    """``[..., D]`` semantic vectors -> unit image embeddings ``c * s + sqrt(1 - c^2) * g_s``: ``s`` the unit
    semantic vector, ``g_s`` the modality direction ``gap`` [D] (:meth:`.SimWorld.modality_direction`) made
    orthogonal to ``s``, so the cosine to ``s`` is
    exactly ``c`` and every image embedding shares the offset along ``gap``. ``cosine`` 0: no gap (``s`` itself)."""
    s = unit(semantic)
    if cosine <= 0:
        return s
    g = unit(gap - np.asarray(s @ gap)[..., None] * s)  # [..., D]
    out = cosine * s + np.sqrt(1.0 - cosine**2) * g
    zero = np.linalg.norm(s, axis=-1, keepdims=True) < 1e-12
    return np.where(zero, unit(gap), out)  # a blank vector is all modality


@dataclass(frozen=True)
class MaskReport:
    """Why the simulated image encoder gave a mask the embedding it did (for tests and tuning)."""

    kind: str
    """"object", "part", "background" (mostly unannotated pixels), "spurious" (a shadow or texture patch) or "empty"
    (no pixels)."""
    region_id: int
    """The object or part it is named after (0 for background/spurious/empty)."""
    object_id: int
    name: str
    q_angle: float
    occluded_fraction: float
    quality: float
    """Weight of the true name embedding: ``q_angle * (1 - occlusion_penalty * occluded_fraction)``, times the
    first object's share of a mixed crop."""
    distractor: str
    """Phrase the embedding drifts towards with weight ``1 - quality``."""
    occluder_id: int
    mixed_share: float = 0.0
    """Share of the mask's pixels on a second object (a merge, a leak); counted when >= ``mixed_crop_min_share``."""


class SimulatedImageEncoder(Component, ImageEncoder):
    """Name embedding of the region a mask covers, degraded by viewing angle and occlusion towards a distractor."""

    name = f"{BACKEND_NAME}-image-encoder"

    def __init__(self, world: SimWorld):
        super().__init__(world)
        self.embedding_dim = int(world.text_encoder.embedding_dim)

    def encode_masks(self, frame: Frame, masks: np.ndarray) -> np.ndarray:
        return self.encode_masks_with_reports(frame, masks)[0]

    def explain(self, frame: Frame, masks: np.ndarray) -> list[MaskReport]:
        """What each mask was recognised as, and how badly (no embeddings computed)."""
        info = self._world.info(frame)
        masks = check_masks(info.objects.shape, masks, "SimulatedImageEncoder.explain")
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
            noise = world.rng(frame.index, TAG_NOISE, r.region_id, k).standard_normal(d) / np.sqrt(d)
            out[k] = r.quality * table[r.name] + (1.0 - r.quality) * table[r.distractor] + cfg.noise_std * noise
        if cfg.modality_gap_cosine > 0:
            out = apply_modality_gap(out, world.modality_direction(), cfg.modality_gap_cosine)
        return unit(out).astype(np.float32), reports

    def _report(self, frame: Frame, info: FrameInfo, mask: np.ndarray, k: int) -> MaskReport:
        world, cfg = self._world, self._world.config
        area = int(mask.sum())
        if area == 0:
            return MaskReport("empty", 0, 0, "", 1.0, 0.0, 1.0, cfg.generic_phrases[0], 0)
        if self._is_spurious(info, mask, area):
            u = world.rng(frame.index, TAG_DISTRACT, 0, k).random()
            generic = cfg.generic_phrases[min(int(u * len(cfg.generic_phrases)), len(cfg.generic_phrases) - 1)]
            return MaskReport("spurious", 0, 0, cfg.background_phrase, 1.0, 0.0, cfg.spurious_quality, generic, 0)
        values = info.objects[mask]
        (oid, ofrac), (second, sfrac) = _top_two(values)
        if oid == 0 or float(np.mean(values != 0)) < cfg.object_min_fraction:
            rng = world.rng(frame.index, TAG_DISTRACT, 0, k)
            distractor = cfg.generic_phrases[int(rng.integers(len(cfg.generic_phrases)))]
            return MaskReport("background", 0, 0, cfg.background_phrase, 1.0, 0.0, 1.0, distractor, 0)
        kind, rid = "object", oid
        pid, pfrac = _top_two(info.parts[mask])[0]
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
        if second and sfrac >= cfg.mixed_crop_min_share:
            # Two objects in one crop (a merge, a leak): CLIP sees both, in proportion.
            quality *= ofrac / (ofrac + sfrac)
            distractor = world.name(second)
        else:
            sfrac = 0.0
        return MaskReport(kind, rid, oid, world.name(rid), q_angle, occ_frac, quality, distractor, occluder, sfrac)

    def _is_spurious(self, info: FrameInfo, mask: np.ndarray, area: int) -> bool:
        for patch in info.patches:
            inter = int(np.count_nonzero(mask & patch.mask))
            if inter and inter / (area + int(patch.mask.sum()) - inter) >= SPURIOUS_MIN_IOU:
                return True
        return False

    def _occlusion(self, info: FrameInfo, mask: np.ndarray, oid: int) -> tuple[float, int]:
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

    def _distractor(self, frame: Frame, info: FrameInfo, kind: str, rid: int, oid: int, occluder: int, k: int) -> str:
        world, cfg = self._world, self._world.config
        rng = world.rng(frame.index, TAG_DISTRACT, rid, k)
        u, pick = rng.random(), rng.random()
        if occluder and u < cfg.occluder_distractor_prob:
            return world.name(occluder)
        return world.pick_similar(world.name(rid), world.distractor_pool(info, kind, rid, oid), pick)


def _top_two(values: np.ndarray) -> tuple[tuple[int, float], tuple[int, float]]:
    """The two most frequent non-zero values with their shares of all values ((0, 0.0) where missing)."""
    nz = values[values != 0]
    if nz.size == 0:
        return (0, 0.0), (0, 0.0)
    ids, counts = np.unique(nz, return_counts=True)
    order = np.argsort(-counts, kind="stable")
    top = [(int(ids[j]), float(counts[j]) / values.size) for j in order[:2]]
    return top[0], (top[1] if len(top) > 1 else (0, 0.0))
