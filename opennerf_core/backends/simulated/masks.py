"""The mask generator (SAM-like): a box prompt gets the annotated region (or spurious patch) that fits it best, cut
to the box, and then SAM's failures, each behind its knob and drawn from its own random stream (frame, box index): a
displaced boundary (inside the box), merges with a touching object and leaks into a touching region of similar
colour (both reaching past the box: SAM returns the whole of what it segments), holes."""

from __future__ import annotations

import numpy as np

from opennerf_core.backends.base import MaskGenerator
from opennerf_core.backends.simulated import mask_failures
from opennerf_core.backends.simulated.world import (
    BACKEND_NAME,
    TAG_HOLE,
    TAG_LEAK,
    TAG_MASK,
    TAG_MERGE,
    Component,
    FrameInfo,
)
from opennerf_core.imaging import box_iou
from opennerf_core.types import Frame


class SimulatedMaskGenerator(Component, MaskGenerator):
    """Box -> the annotated region (object or part) whose bounding box fits it best, cut to the box, with failures."""

    name = f"{BACKEND_NAME}-masks"

    def segment(self, frame: Frame, boxes: np.ndarray) -> np.ndarray:
        info = self._world.info(frame)
        cfg = self._world.config
        h, w = info.objects.shape
        boxes = np.asarray(boxes, np.float64)
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"SimulatedMaskGenerator.segment: boxes must be [K, 4] x0 y0 x1 y1, got {boxes.shape}")
        out = np.zeros((boxes.shape[0], h, w), bool)
        # Larger regions first, so an exact tie in IoU (a part spanning its object's box) goes to the whole; patches
        # after all regions (a tie goes to the real region).
        regions = sorted(info.regions.values(), key=lambda r: (-r.area, r.id))
        candidates = [("region", r) for r in regions] + [("patch", p) for p in info.patches]
        if not candidates or boxes.shape[0] == 0:
            return out
        iou = box_iou(boxes, np.asarray([c.box for _, c in candidates], np.float64))  # [K, C]
        best = np.argmax(iou, axis=1)
        for k, (box, j) in enumerate(zip(boxes, best)):
            if iou[k, j] < cfg.min_fit_iou or iou[k, j] <= 0:
                continue
            what, fit = candidates[j]
            x0, y0 = int(np.floor(max(box[0], 0))), int(np.floor(max(box[1], 0)))
            x1, y1 = int(np.ceil(min(box[2], w))), int(np.ceil(min(box[3], h)))
            if what == "region":
                image = info.objects if fit.kind == "object" else info.parts
                crop = image[y0:y1, x0:x1] == fit.id
                kind, rid = fit.kind, fit.id
            else:
                crop = fit.mask[y0:y1, x0:x1]
                kind, rid = "object", fit.host_id  # a patch's neighbours are those of the surface it lies on
            if not crop.any():
                continue
            out[k, y0:y1, x0:x1] = self._boundary_noise(crop, frame.index, k)  # inside the box, as SAM's edge errors
            out[k] = self._failures(frame.index, k, info, out[k], kind, rid)
        return out

    def _failures(self, frame_index: int, k: int, info: FrameInfo, mask: np.ndarray, kind: str, rid: int) -> np.ndarray:
        """``mask`` (of region ``rid`` of ``kind``) through the failures that reach past its box (merge, leak) and
        a hole."""
        world, cfg = self._world, self._world.config
        ids = info.level_ids(kind)
        if cfg.mask_merge_prob > 0:
            u, u_pick = world.rng(frame_index, TAG_MERGE, k).random(2)
            if u < cfg.mask_merge_prob:
                areas = {r.id: r.area for r in info.regions.values()}
                mask, _ = mask_failures.merge_touching(mask, ids, rid, areas, cfg.mask_merge_max_relative_area, u_pick)
        if cfg.mask_leak_prob > 0 and info.colours:
            u, u_pick, u_depth = world.rng(frame_index, TAG_LEAK, k).random(3)
            if u < cfg.mask_leak_prob:
                mask, _ = mask_failures.leak_into_similar(
                    mask, ids, rid, info.colours, cfg.mask_leak_max_colour_distance, cfg.mask_leak_extent,
                    u_pick, u_depth,
                )  # fmt: skip
        if cfg.mask_hole_prob > 0:
            u, u_centre, u_radius = world.rng(frame_index, TAG_HOLE, k).random(3)
            if u < cfg.mask_hole_prob:
                mask = mask_failures.punch_hole(mask, cfg.mask_hole_radius_fraction, u_centre, u_radius)
        return mask

    def _boundary_noise(self, crop: np.ndarray, frame_index: int, k: int) -> np.ndarray:
        """``crop`` (the region inside box ``k``) with its boundary displaced, inside the box."""
        cfg = self._world.config
        if cfg.boundary_noise_px < 1 or cfg.boundary_noise_prob <= 0:
            return crop
        rng = self._world.rng(frame_index, TAG_MASK, k)
        u, grow, radius = rng.random(), rng.random() < 0.5, int(rng.integers(1, cfg.boundary_noise_px + 1))
        if u >= cfg.boundary_noise_prob:
            return crop
        return mask_failures.displace_boundary(crop, radius, grow, cfg.boundary_noise_wobble, rng)
