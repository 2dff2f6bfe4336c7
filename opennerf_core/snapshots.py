"""Making query snapshots: the surface points, their embedding features and the heads, copied from the live engine,
into feature arrays that are reused once no query holds them.

Why reuse: a snapshot's features are [P, C] float32, 46 MB for the node's 240,000 cloud points at 48 channels, and
the training thread takes a new snapshot every few seconds. An array that large is above glibc's largest mmap
threshold (32 MiB), so each one was a fresh mapping, handed back when the snapshot before it died: the node's
resident set swung by one snapshot between samples (2082 / 2125 MiB in the soak, half the 5 % it must stay within).
"""

from __future__ import annotations

import sys
import threading

import numpy as np
import torch

from opennerf_core.answering import Snapshot

FEATURE_ROWS_AT_ONCE = 65536
"""Points whose features are read from the field at a time."""


class FeatureBuffers:
    """[rows, C] float32 arrays handed out as views and handed out again once nothing refers to them. Whether one is
    free is read from CPython's reference count of the array that owns the memory: a snapshot's ``features`` (a view
    of it) and any view made of that hold it. Thread-safe; keeps at most ``keep`` arrays."""

    GROWTH = 1.125
    """A new array has this much headroom, so a cloud that grows by a few points reuses it."""

    def __init__(self, keep: int = 3) -> None:
        self.keep = int(keep)
        self._arrays: list[np.ndarray] = []
        self._lock = threading.Lock()
        self.allocated = 0
        """Arrays made so far (the rest of ``take``'s answers were reused)."""

    def take(self, rows: int, channels: int) -> np.ndarray:
        """A [rows, channels] float32 view of an array no one else refers to (contents undefined)."""
        with self._lock:
            # References to a free array: the pool's list and getrefcount's argument (no local name may hold one).
            free = [i for i in range(len(self._arrays)) if sys.getrefcount(self._arrays[i]) <= 2]
            for i in free:
                if self._arrays[i].shape[1] == channels and rows <= self._arrays[i].shape[0]:
                    return self._arrays[i][:rows]
            if len(self._arrays) >= self.keep and free:
                del self._arrays[free[0]]  # a free one too small (the cloud grew) or of other channels
            array = np.empty((max(1, int(np.ceil(rows * self.GROWTH))), channels), np.float32)
            self.allocated += 1
            if len(self._arrays) < self.keep:
                self._arrays.append(array)
            return array[:rows]


def take_snapshot(model, cloud, kb, heads: dict, latest_view, step: int,  # noqa: ANN001 - field, cloud, table
                  buffers: FeatureBuffers) -> Snapshot:
    """A snapshot of the surface ``cloud`` with the ``model``'s embedding features at its points, the linear
    ``heads`` and the fused table's objects (the caller holds the engine lock)."""
    points, colors = cloud.arrays()
    # Filled in place: a list of pieces and their concatenation would hold the features twice (with the previous
    # snapshot, which queries may still read, three times) while the new snapshot is made.
    features = buffers.take(len(points), model.config.embed_channels)
    device = next(model.parameters()).device
    with torch.no_grad():
        pts_t = torch.from_numpy(points)
        for s in range(0, len(points), FEATURE_ROWS_AT_ONCE):
            e = s + FEATURE_ROWS_AT_ONCE
            features[s:e] = model.embedding_features(pts_t[s:e].to(device)).cpu().numpy()
    objects = (kb.dense_table("object", model.embedding_dim)
               if "object" in kb.config.levels and kb.num_rows("object") else None)
    return Snapshot(step, points, colors, features, heads, latest_view, cloud.version, objects)


__all__ = ["FeatureBuffers", "take_snapshot"]
