"""Integrating the per-view embeddings of one object (the paper's fusion, Sec. 3.1).

The fused embedding of object ``j`` seen in ``L`` sub-images is ``E_j = sum_l e_jl / |sum_l e_jl|``: a plain mean is
not unit length and would bias the dot products with (unit) text embeddings. :class:`FusedTable` keeps the sums
incrementally per (level, track id), so frames can be added as they arrive and the field trains on the current table.

:meth:`FusedTable.table` can also fuse *centred* embeddings, ``sum_l w_l (e_jl - m) / |...|`` with ``m`` the mean of
every embedding added (:meth:`FusedTable.mean`; see ``KnowledgeConfig.center_embeddings`` for why): the sums are kept
raw, so the centre can change as views arrive and every row is recomputed exactly from them.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from opennerf_core.tracking import UNTRACKED

_NORM_EPS = 1e-12
"""Sums shorter than this are treated as zero (no direction to normalise)."""


def normalize_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[..., D]`` -> (rows divided by their norm, ``[...]`` bool "row had a direction"); zero rows stay zero."""
    x = np.asarray(x, np.float64)
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    valid = norm[..., 0] > _NORM_EPS
    out = np.divide(x, norm, out=np.zeros_like(x), where=norm > _NORM_EPS)
    return out, valid


def fuse_embeddings(
    embeddings: np.ndarray, weights: np.ndarray | None = None, return_valid: bool = False
) -> np.ndarray | tuple[np.ndarray, bool]:
    """``[L, D]`` embeddings of one object -> ``[D] float32`` ``sum / |sum|`` (optionally weighted).

    A sum of (near) zero length has no direction: the result is zeros, without a numpy warning; with
    ``return_valid`` the function returns ``(fused, valid)`` so callers can tell that case apart.
    """
    embeddings = np.asarray(embeddings, np.float64)
    if embeddings.ndim != 2:
        raise ValueError(f"fuse_embeddings: embeddings must be [L, D], got shape {embeddings.shape}")
    if weights is not None:
        weights = np.asarray(weights, np.float64)
        if weights.shape != (embeddings.shape[0],):
            raise ValueError(f"fuse_embeddings: weights must be [L] = [{embeddings.shape[0]}], got {weights.shape}")
        embeddings = embeddings * weights[:, None]
    fused, valid = normalize_rows(embeddings.sum(axis=0))
    fused = fused.astype(np.float32)
    return (fused, bool(valid)) if return_valid else fused


class _LevelSums:
    """Running sums of one level: row ``i`` belongs to track ``ids[i]`` (rows in insertion order)."""

    def __init__(self, dim: int):
        self.index: dict[int, int] = {}
        self.ids = np.zeros(0, np.int64)  # [M]
        self.sums = np.zeros((0, dim), np.float64)  # [M, D] sum of w * e
        self.counts = np.zeros(0, np.int64)  # [M] number of embeddings added
        self.weights = np.zeros(0, np.float64)  # [M] sum of w

    def rows_for(self, ids: np.ndarray) -> np.ndarray:
        """Row of each id, appending rows for ids seen for the first time."""
        new = [int(i) for i in dict.fromkeys(ids.tolist()) if int(i) not in self.index]
        if new:
            start = self.ids.size
            for offset, tid in enumerate(new):
                self.index[tid] = start + offset
            n = len(new)
            self.ids = np.concatenate([self.ids, np.asarray(new, np.int64)])
            self.sums = np.concatenate([self.sums, np.zeros((n, self.sums.shape[1]))])
            self.counts = np.concatenate([self.counts, np.zeros(n, np.int64)])
            self.weights = np.concatenate([self.weights, np.zeros(n)])
        return np.fromiter((self.index[int(i)] for i in ids), np.int64, count=ids.size)


@dataclass(frozen=True)
class FusedTableSnapshot:
    """An immutable copy of a :class:`FusedTable` at one version (for the query and render threads)."""

    version: int
    dim: int
    tables: Mapping[str, tuple[np.ndarray, np.ndarray]]
    """level -> (ids [M] int64 sorted, fused [M, D] float32 unit rows); arrays are read-only."""
    level_counts: Mapping[str, np.ndarray]
    """level -> [M] int64 number of embeddings fused into each row (aligned with ``tables``)."""

    @property
    def levels(self) -> list[str]:
        return sorted(self.tables)

    def table(self, level: str) -> tuple[np.ndarray, np.ndarray]:
        if level not in self.tables:
            return np.zeros(0, np.int64), np.zeros((0, self.dim), np.float32)
        return self.tables[level]

    def counts(self, level: str) -> np.ndarray:
        return self.level_counts.get(level, np.zeros(0, np.int64))

    def embedding(self, level: str, track_id: int) -> np.ndarray:
        ids, emb = self.table(level)
        pos = int(np.searchsorted(ids, track_id))
        if pos >= ids.size or ids[pos] != track_id:
            raise KeyError(f"FusedTableSnapshot: no fused embedding for track {track_id} at level {level!r}")
        return emb[pos]


class FusedTable:
    """Incremental ``sum / |sum|`` fusion keyed by (level, track id); thread-safe.

    Track id 0 (untracked, see :func:`opennerf_core.tracking.majority_vote_ids`) is never fused: :meth:`add` skips it.
    ``version`` increases on every change, so renderers can cache anything derived from the table.
    """

    def __init__(self, dim: int | None = None):
        self._dim = None if dim is None else int(dim)
        self._levels: dict[str, _LevelSums] = {}
        self._version = 0
        self._lock = threading.RLock()

    def __repr__(self) -> str:
        with self._lock:
            sizes = ", ".join(f"{lv}={s.ids.size}" for lv, s in sorted(self._levels.items()))
            return f"FusedTable(dim={self._dim}, version={self._version}, tracks: {sizes or 'none'})"

    @property
    def dim(self) -> int | None:
        """Embedding width (None until the first :meth:`add` when not given)."""
        return self._dim

    @property
    def version(self) -> int:
        return self._version

    @property
    def levels(self) -> list[str]:
        with self._lock:
            return sorted(self._levels)

    def add(self, level: str, ids: np.ndarray, embeddings: np.ndarray, weights: np.ndarray | None = None) -> int:
        """Add ``embeddings`` [K, D] for track ``ids`` [K] (repeats allowed) at ``level``; returns how many were used.

        ``weights`` [K] (default 1) scale each contribution; ids equal to 0 are skipped.
        """
        ids = np.asarray(ids).reshape(-1)
        embeddings = np.asarray(embeddings, np.float64)
        if embeddings.ndim != 2 or embeddings.shape[0] != ids.size:
            raise ValueError(
                f"FusedTable.add: embeddings must be [K, D] with K = {ids.size} ids, got {embeddings.shape}"
            )
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"FusedTable.add: ids must be integers, got dtype {ids.dtype}")
        w = np.ones(ids.size) if weights is None else np.asarray(weights, np.float64).reshape(-1)
        if w.size != ids.size:
            raise ValueError(f"FusedTable.add: weights must be [K] = [{ids.size}], got shape {np.shape(weights)}")
        keep = ids != UNTRACKED
        ids, embeddings, w = ids[keep].astype(np.int64), embeddings[keep], w[keep]
        with self._lock:
            if self._dim is None:
                self._dim = int(embeddings.shape[1])
            if embeddings.shape[1] != self._dim:
                raise ValueError(
                    f"FusedTable.add: embeddings have D = {embeddings.shape[1]}, the table has {self._dim}"
                )
            if ids.size == 0:
                return 0
            sums = self._levels.setdefault(level, _LevelSums(self._dim))
            rows = sums.rows_for(ids)
            np.add.at(sums.sums, rows, embeddings * w[:, None])
            np.add.at(sums.counts, rows, 1)
            np.add.at(sums.weights, rows, w)
            self._version += 1
            return int(ids.size)

    def clear(self) -> None:
        with self._lock:
            self._levels.clear()
            self._version += 1

    def __contains__(self, key: tuple[str, int]) -> bool:
        level, tid = key
        with self._lock:
            return level in self._levels and int(tid) in self._levels[level].index

    def embedding(self, level: str, track_id: int) -> np.ndarray:
        """``[D] float32`` fused embedding of one track; KeyError when it has none."""
        with self._lock:
            sums = self._levels.get(level)
            if sums is None or int(track_id) not in sums.index:
                raise KeyError(f"FusedTable: no fused embedding for track {track_id} at level {level!r}")
            row = sums.sums[sums.index[int(track_id)]]
            return normalize_rows(row)[0].astype(np.float32)

    def mean(self) -> np.ndarray | None:
        """``[D] float64`` weighted mean of every embedding added, over all levels (None while empty)."""
        with self._lock:
            total = sum(float(s.weights.sum()) for s in self._levels.values())
            if not total > 0:
                return None
            return sum(s.sums.sum(axis=0) for s in self._levels.values()) / total

    def table(self, level: str, center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(ids ``[M] int64`` sorted, fused ``[M, D] float32`` unit rows; zero rows where a sum cancelled out).
        With ``center`` ``[D]``, each row fuses the embeddings minus it: ``(sum - weight * center) / |...|``."""
        with self._lock:
            sums = self._levels.get(level)
            if sums is None:
                return np.zeros(0, np.int64), np.zeros((0, self._dim or 0), np.float32)
            order = np.argsort(sums.ids, kind="stable")
            rows = sums.sums[order]
            if center is not None:
                rows = rows - sums.weights[order, None] * np.asarray(center, np.float64)[None]
            return sums.ids[order].copy(), normalize_rows(rows)[0].astype(np.float32)

    def counts(self, level: str) -> np.ndarray:
        """``[M] int64`` number of embeddings fused per track, aligned with :meth:`table`'s ids."""
        with self._lock:
            sums = self._levels.get(level)
            if sums is None:
                return np.zeros(0, np.int64)
            return sums.counts[np.argsort(sums.ids, kind="stable")].copy()

    def snapshot(self) -> FusedTableSnapshot:
        """An immutable copy for readers on other threads."""
        with self._lock:
            tables, counts = {}, {}
            for level in self._levels:
                ids, emb = self.table(level)
                cnt = self.counts(level)
                for arr in (ids, emb, cnt):
                    arr.setflags(write=False)
                tables[level], counts[level] = (ids, emb), cnt
            return FusedTableSnapshot(self._version, self._dim or 0, tables, counts)

    def state_dict(self) -> dict[str, np.ndarray]:
        """The raw sums as plain numpy arrays (``np.savez`` can store them without pickling)."""
        with self._lock:
            levels = sorted(self._levels)
            state = {
                "dim": np.asarray(self._dim if self._dim is not None else -1, np.int64),
                "version": np.asarray(self._version, np.int64),
                "levels": np.asarray(levels, dtype=np.str_),
            }
            for level in levels:
                s = self._levels[level]
                state[f"{level}/ids"] = s.ids.copy()
                state[f"{level}/sums"] = s.sums.copy()
                state[f"{level}/counts"] = s.counts.copy()
                state[f"{level}/weights"] = s.weights.copy()
            return state

    @classmethod
    def from_state_dict(cls, state: Mapping[str, np.ndarray]) -> FusedTable:
        """Rebuild a table from :meth:`state_dict` (also from an ``np.load`` of a saved npz)."""
        for key in ("dim", "version", "levels"):
            if key not in state:
                raise ValueError(f"FusedTable.from_state_dict: missing key {key!r} (have {sorted(state)})")
        dim = int(np.asarray(state["dim"]))
        table = cls(None if dim < 0 else dim)
        for level in np.asarray(state["levels"]).reshape(-1).tolist():
            try:
                ids, sums = np.asarray(state[f"{level}/ids"], np.int64), np.asarray(state[f"{level}/sums"], np.float64)
                counts = np.asarray(state[f"{level}/counts"], np.int64)
                weights = np.asarray(state[f"{level}/weights"], np.float64)
            except KeyError as exc:
                raise ValueError(f"FusedTable.from_state_dict: level {level!r} lacks {exc.args[0]!r}") from None
            if sums.shape != (ids.size, dim) or counts.shape != ids.shape or weights.shape != ids.shape:
                raise ValueError(
                    f"FusedTable.from_state_dict: level {level!r} has ids {ids.shape}, sums {sums.shape}, "
                    f"counts {counts.shape}, weights {weights.shape}; expected [M], [M, {dim}], [M], [M]"
                )
            s = _LevelSums(dim)
            s.ids, s.sums, s.counts, s.weights = ids.copy(), sums.copy(), counts.copy(), weights.copy()
            s.index = {int(t): i for i, t in enumerate(ids.tolist())}
            table._levels[str(level)] = s
        table._version = int(np.asarray(state["version"]))
        return table
