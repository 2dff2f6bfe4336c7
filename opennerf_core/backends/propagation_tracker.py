"""The video-segmentation tracker: track ids propagated from a memory of recent keyframes through ONNX models.

The option next to :class:`~opennerf_core.backends.geometric_tracker.GeometricTracker` for cameras without depth or
with poor poses: it uses appearance only, the way semi-supervised video object segmentation (STM, STCN, XMem) does.

Per level ("object", "part") it keeps a memory of the last ``memory_frames`` keyframes, each as a grid of keys
``[h*w, C]`` and values ``[h*w, T]`` (the fraction of each cell covered by each track id, plus a "none" column for
cells no mask covers). For a new keyframe:

1. the key encoder (``tracker_keys.onnx`` when the models directory has one, else the CLIP dense tower
   ``clip_dense.onnx``) gives the new grid of keys;
2. the memory readout (``tracker_readout.onnx``: top-k softmax over cosine affinities) propagates the memory's
   values to every new cell: ``[h*w, T]`` probabilities of each track (and of "none");
3. each proposal mask gets the mean propagated probability of each track over its cells (a soft majority vote of the
   propagated labels inside the mask) as its score; an appearance check (the cosine of the mask's embedding with the
   track's mean) vetoes clearly different objects, and masks join tracks one to one
   (:func:`~opennerf_core.backends.geometric_tracker.match_masks`); the rest start new tracks;
4. the masks painted with their ids (larger first, smaller on top) are the returned id image and, pooled to the
   grid, the new memory values.

Keys are computed once per keyframe and shared by both levels. Export the readout with
``opennerf models export --out DIR --tracker propagation``; select the tracker with the onnx backend's
``tracker="propagation"`` (``--backend-option tracker='"propagation"'`` for replay, parameter ``onnx_tracker`` for
the node).
"""

from __future__ import annotations

import dataclasses
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opennerf_core.backends.base import Tracker
from opennerf_core.backends.geometric_tracker import check_track_inputs, match_masks, paint_ids
from opennerf_core.backends.manifest import REQUIRED_SIGNATURES, Manifest, ModelDirError, load_manifest
from opennerf_core.backends.onnx_clip import ClipDenseFeatures
from opennerf_core.backends.onnx_runtime import OnnxModel
from opennerf_core.types import Frame


@dataclass
class PropagationTrackerConfig:
    """Knobs of :class:`PropagationTracker`."""

    memory_frames: int = 6
    """Keyframes kept in each level's memory (memory and readout cost grow with it)."""
    min_score: float = 0.1
    """A mask joins a track when the mean propagated probability of that track over the mask reaches this (low:
    the memory's "none" column and neighbouring tracks share the mass; one-to-one matching and the appearance check
    keep neighbours apart)."""
    min_similarity: float = 0.2
    """... and the cosine of its embedding with the track's mean embedding reaches this (see the geometric
    tracker's ``min_similarity``; raise it to ~0.6 for CLIP crops)."""
    embedding_momentum: float = 0.0
    """0: a track's appearance is the mean of all its masks' embeddings; in (0, 1): an exponential moving average."""

    def __post_init__(self) -> None:
        if self.memory_frames < 1:
            raise ValueError(f"PropagationTracker: memory_frames={self.memory_frames}, expected >= 1")
        for name in ("min_score", "min_similarity"):
            v = getattr(self, name)
            if not -1.0 <= v <= 1.0:
                raise ValueError(f"PropagationTracker: {name}={v}, expected a value in [-1, 1]")
        if not 0.0 <= self.embedding_momentum < 1.0:
            raise ValueError(f"PropagationTracker: embedding_momentum={self.embedding_momentum}, expected [0, 1)")


class TrackerKeys(ClipDenseFeatures):
    """A dense key encoder ``tracker_keys.onnx``: ``image [N, 3, H, W] -> keys [N, h, w, C]`` (manifest config as
    ``clip_dense``'s: input_size, grid, mean, std, embedding_dim)."""

    name = "tracker_keys_onnx"
    key = "tracker_keys"
    output = "keys"


@dataclass
class _Memory:
    keys: np.ndarray  # [h*w, C] float32
    fractions: np.ndarray  # [h*w, J + 1] float32: column 0 = no mask, then one per track of ``ids``
    ids: np.ndarray  # [J] int64


@dataclass
class _LevelState:
    memory: deque = field(default_factory=deque)
    emb_sum: dict[int, np.ndarray] = field(default_factory=dict)


def cell_index(shape: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """``[H * W] int64``: the grid cell (row-major over ``grid``) of each pixel of an image of ``shape``."""
    (H, W), (h, w) = shape, grid
    rows = (np.arange(H) * h) // H
    cols = (np.arange(W) * w) // W
    return (rows[:, None] * w + cols[None, :]).reshape(-1)


def pool_to_grid(masks: np.ndarray, cells: np.ndarray, num_cells: int) -> np.ndarray:
    """``masks [K, H, W]`` bool -> ``[K, num_cells]`` the fraction of each cell that each mask covers."""
    k = len(masks)
    counts = np.bincount(cells, minlength=num_cells).astype(np.float32)
    out = np.zeros((k, num_cells), np.float32)
    flat = masks.reshape(k, -1)
    for i in range(k):
        out[i] = np.bincount(cells[flat[i]], minlength=num_cells)
    return out / np.maximum(counts, 1.0)[None, :]


class PropagationTracker(Tracker):
    """Memory-readout video segmentation on ONNX keys (see the module docstring). Thread-safe."""

    name = "propagation-tracker"

    def __init__(self, models_dir: str | Path | Manifest, config: PropagationTrackerConfig | None = None, *,
                 providers: list[str] | None = None, intra_op_threads: int | None = None, **overrides) -> None:
        if overrides:
            known = {f.name for f in dataclasses.fields(PropagationTrackerConfig)}
            unknown = sorted(set(overrides) - known)
            if unknown:
                raise ValueError(f"PropagationTracker: unknown option(s) {unknown}; expected some of {sorted(known)}")
            config = dataclasses.replace(config or PropagationTrackerConfig(), **overrides)
        self.config = config or PropagationTrackerConfig()
        manifest = models_dir if isinstance(models_dir, Manifest) else load_manifest(models_dir)
        if not manifest.has("tracker_readout"):
            raise ModelDirError(
                f"{manifest.root}: the propagation tracker needs tracker_readout.onnx; export it with "
                "`opennerf models export --out DIR --tracker propagation`")
        if manifest.has("tracker_keys"):
            self.keys = TrackerKeys(manifest, providers, intra_op_threads)
        elif manifest.has("clip_dense"):
            self.keys = ClipDenseFeatures(manifest, providers, intra_op_threads)
        else:
            raise ModelDirError(f"{manifest.root}: the propagation tracker needs keys: tracker_keys.onnx or "
                                "clip_dense.onnx (export CLIP with its dense tower)")
        entry = manifest.entry("tracker_readout")
        self.top_k = int(entry.config.get("top_k", 5))
        cells = int(np.prod(self.keys.grid))
        if self.top_k > cells:
            raise ModelDirError(
                f"{manifest.path(entry.file)}: top_k {self.top_k} exceeds the {cells} cells of one key grid "
                f"{tuple(self.keys.grid)} ({self.keys.key}); export the readout with a smaller top_k")
        self.readout = OnnxModel.from_entry(manifest.root, entry, REQUIRED_SIGNATURES["tracker_readout"],
                                            providers=providers, intra_op_threads=intra_op_threads)
        self._lock = threading.Lock()
        self._levels: dict[str, _LevelState] = {}
        self._next_id = 1
        self._key_cache: tuple[tuple, np.ndarray] | None = None

    def load(self) -> PropagationTracker:
        self.keys.load()
        self.readout.load()
        return self

    def reset(self) -> None:
        with self._lock:
            self._levels.clear()
            self._next_id = 1
            self._key_cache = None

    def num_tracks(self, level: str) -> int:
        with self._lock:
            state = self._levels.get(level)
            return 0 if state is None else len(state.emb_sum)

    def frame_keys(self, frame: Frame) -> np.ndarray:
        """``[h*w, C] float32`` keys of ``frame`` (computed once for both levels)."""
        tag = (frame.index, frame.stamp_ns, frame.rgb.shape, id(frame.rgb))
        if self._key_cache is not None and self._key_cache[0] == tag:
            return self._key_cache[1]
        keys = np.ascontiguousarray(self.keys.extract(frame), np.float32)
        keys = keys.reshape(-1, keys.shape[-1])
        self._key_cache = (tag, keys)
        return keys

    def propagate(self, state: _LevelState, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Read the level's memory at ``keys``: ``([h*w, T + 1] probabilities, [T] track ids)``; column 0 is "none"."""
        ids = np.unique(np.concatenate([m.ids for m in state.memory])) if state.memory else np.zeros(0, np.int64)
        if not len(ids):
            return np.zeros((len(keys), 1), np.float32), ids
        col = {int(t): j + 1 for j, t in enumerate(ids)}
        values = []
        for m in state.memory:
            v = np.zeros((len(m.keys), len(ids) + 1), np.float32)
            v[:, 0] = m.fractions[:, 0]
            for j, t in enumerate(m.ids):
                v[:, col[int(t)]] = m.fractions[:, j + 1]
            values.append(v)
        memory_keys = np.concatenate([m.keys for m in state.memory])
        out = self.readout.run({"query_keys": keys, "memory_keys": memory_keys,
                                "memory_values": np.concatenate(values)})["values"]
        return out, ids

    def track(self, frame: Frame, level: str, masks: np.ndarray, embeddings: np.ndarray) -> np.ndarray:
        shape, masks, embeddings = check_track_inputs("PropagationTracker", frame, level, masks, embeddings)
        with self._lock:
            keys = self.frame_keys(frame)
            grid = tuple(self.keys.grid)
            if len(keys) != grid[0] * grid[1]:
                raise ValueError(f"PropagationTracker: {self.keys.key} returned {len(keys)} keys, expected the "
                                 f"{grid[0]}x{grid[1]} grid of its manifest entry")
            cells = cell_index(shape, grid)
            pooled = pool_to_grid(masks, cells, len(keys))  # [K, h*w]
            state = self._levels.setdefault(level, _LevelState())
            ids = self._assign(state, keys, pooled, embeddings)
            painted = paint_ids(masks, ids)
            self._remember(state, keys, painted, cells, masks, embeddings, ids)
        return painted

    def _assign(self, state: _LevelState, keys: np.ndarray, pooled: np.ndarray, embeddings: np.ndarray) -> np.ndarray:
        cfg = self.config
        ids = np.zeros(len(pooled), np.int64)
        if len(pooled) == 0:
            return ids
        pick = np.full(len(pooled), -1, np.int64)
        probs, tracks = self.propagate(state, keys)
        if len(tracks):
            area = pooled.sum(axis=1, keepdims=True)
            score = (pooled @ probs[:, 1:]) / np.maximum(area, 1e-6)  # [K, T] mean probability of each track
            known = [state.emb_sum.get(int(t)) for t in tracks]
            if all(m is not None and m.shape == embeddings.shape[1:] for m in known):
                sim = _unit_rows(embeddings) @ np.stack([_unit(m) for m in known]).T
            else:  # no embeddings to compare: propagation alone decides
                sim = np.ones_like(score)
            pick = match_masks(score, sim, cfg.min_score, cfg.min_similarity)
        for k in range(len(pooled)):
            if pick[k] >= 0:
                ids[k] = tracks[pick[k]]
            else:
                ids[k] = self._next_id
                self._next_id += 1
        return ids

    def _remember(self, state: _LevelState, keys: np.ndarray, painted: np.ndarray, cells: np.ndarray,
                  masks: np.ndarray, embeddings: np.ndarray, ids: np.ndarray) -> None:
        present = np.unique(painted[painted > 0]).astype(np.int64)
        layers = np.stack([painted == 0] + [painted == t for t in present])  # [J + 1, H, W]
        fractions = pool_to_grid(layers, cells, len(keys)).T  # [h*w, J + 1]
        state.memory.append(_Memory(keys, fractions, present))
        while len(state.memory) > self.config.memory_frames:
            state.memory.popleft()
        momentum = self.config.embedding_momentum
        for k, t in enumerate(ids.tolist()):
            e = _unit(embeddings[k])
            old = state.emb_sum.get(t)
            state.emb_sum[t] = e if old is None else (momentum * _unit(old) + (1 - momentum) * e if momentum
                                                      else old + e)
        alive = {int(t) for m in state.memory for t in m.ids}
        for t in list(state.emb_sum):
            if t not in alive:
                del state.emb_sum[t]

    def __repr__(self) -> str:
        return f"PropagationTracker({self.config}, keys={self.keys.key}, top_k={self.top_k})"


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _unit_rows(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
