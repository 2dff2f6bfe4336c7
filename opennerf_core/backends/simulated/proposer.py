"""The region proposer: boxes of the annotated objects or parts, with drops, jitter and granularity changes, and
boxes of the frame's spurious patches (shadows, texture) after them."""

from __future__ import annotations

import numpy as np

from opennerf_core.backends.base import RegionProposer
from opennerf_core.backends.simulated.world import BACKEND_NAME, TAG_PROPOSE, Component, check_level
from opennerf_core.types import Frame


class SimulatedRegionProposer(Component, RegionProposer):
    """Boxes of the annotated objects ("object") or parts ("part"), with drops, jitter and granularity changes."""

    name = f"{BACKEND_NAME}-proposer"

    def propose(self, frame: Frame, level: str) -> np.ndarray:
        lv = check_level(level)
        info = self._world.info(frame)
        cfg = self._world.config
        big = {rid: r for rid, r in info.regions.items() if r.area >= max(cfg.min_region_pixels, 1)}
        boxes: list[tuple[int, int, int, int]] = []
        keys: list[int] = []  # the region each box came from, to seed its jitter
        for oid in sorted(r.id for r in big.values() if r.kind == "object"):
            rng = self._world.rng(frame.index, TAG_PROPOSE, lv, oid)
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
                    p_drop, p_missing = self._world.rng(frame.index, TAG_PROPOSE, lv, oid, pid).random(2)
                    if p_drop >= cfg.drop_prob and p_missing >= cfg.part_drop_prob:
                        boxes.append(big[pid].box)
                        keys.append(pid)
        # Spurious patches last: the boxes above keep their indices (which seed their masks' failures).
        for patch in info.patches:
            boxes.append(patch.box)
            keys.append(patch.key)
        if not boxes:
            return np.zeros((0, 4), np.float32)
        out = np.asarray(boxes, np.float64)  # [K, 4]
        if cfg.box_jitter > 0:
            size = np.stack([out[:, 2] - out[:, 0], out[:, 3] - out[:, 1]] * 2, axis=1)
            noise = np.stack([self._world.rng(frame.index, TAG_PROPOSE, lv, 0, key).standard_normal(4) for key in keys])
            out = out + noise * cfg.box_jitter * size
        h, w = info.objects.shape
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, w)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, h)
        out[:, 2] = np.maximum(out[:, 2], np.minimum(out[:, 0] + 1, w))
        out[:, 0] = np.minimum(out[:, 0], out[:, 2] - 1)
        out[:, 3] = np.maximum(out[:, 3], np.minimum(out[:, 1] + 1, h))
        out[:, 1] = np.minimum(out[:, 1], out[:, 3] - 1)
        return out.astype(np.float32)
