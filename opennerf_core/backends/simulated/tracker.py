"""The tracker: per-pixel track ids from the annotation, with swaps, fragments, losses and boundary errors."""

from __future__ import annotations

import numpy as np

from opennerf_core.backends.base import Tracker
from opennerf_core.backends.simulated.world import (
    BACKEND_NAME,
    FRESH_TRACK_BASE,
    TAG_BOUNDARY,
    TAG_FRAGMENT,
    TAG_LOSS,
    TAG_PHASE,
    TAG_SWAP,
    Component,
    check_level,
)
from opennerf_core.types import Frame


class SimulatedTracker(Component, Tracker):
    """Per-pixel track ids from the annotation, with swaps, fragments, losses and boundary errors.

    Scheme: at "object" the id of a pixel is its object id; at "part" it is its part id, falling back to its object
    id on object pixels that no part covers (so every annotated pixel is tracked at both levels; object and part ids
    never collide). Background is 0. Without errors the track ids are the annotation ids themselves. Errors are
    drawn per (seed, frame index), so the tracker keeps no state: frames may be re-run in any order.
    """

    name = f"{BACKEND_NAME}-tracker"

    def track(self, frame: Frame, level: str, masks: np.ndarray, embeddings: np.ndarray) -> np.ndarray:
        lv = check_level(level)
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
        if world.rng(frame_index, TAG_LOSS, lv, tid).random() < cfg.track_loss_prob:
            return 0
        phase = int(world.rng(TAG_PHASE, lv, tid).integers(cfg.fragment_length))
        stretch = (frame_index + phase) // cfg.fragment_length
        if world.rng(TAG_FRAGMENT, lv, tid, stretch).random() < cfg.fragment_prob:
            return FRESH_TRACK_BASE + (stretch % 32000) * 65536 + (tid % 65536)
        return tid

    def _swap(self, frame_index: int, lv: int, mapped: np.ndarray) -> np.ndarray:
        cfg = self._world.config
        live = np.flatnonzero(mapped != 0)
        rng = self._world.rng(frame_index, TAG_SWAP, lv)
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
        rng = self._world.rng(frame_index, TAG_BOUNDARY, lv)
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
