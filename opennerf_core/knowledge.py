"""The 2D stage of one keyframe: proposals -> masks -> tracking -> majority vote -> crop embeddings -> fusion, and
the per-pixel maps that the field distils.

Maps hold *rows* of a per-level embedding table rather than painted D-dimensional images: a keyframe costs
``H x W`` integers per level, and when later views update an object's fused embedding every keyframe that shows it
sees the new value at once (fusion is incremental by nature: the table keeps running sums).
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass, field

import numpy as np

from opennerf_core.backends.base import Backend2D
from opennerf_core.fusion import FusedTable
from opennerf_core.imaging import resize_frame, resize_image
from opennerf_core.tracking import majority_vote_ids
from opennerf_core.types import LEVELS, Frame
from opennerf_core.visibility import fusion_weights, mask_visibility

UNTRACKED_KEY_BASE = 1 << 40
"""Table keys for masks that do not join a track (no integration, or no tracked id): never a tracker id."""


@dataclass
class KnowledgeConfig:
    """How the 2D stage turns proposals into per-pixel knowledge."""

    integration: bool = True
    """Fuse the embeddings of one tracked object across views (the paper). False: each mask keeps its own embedding
    ("without integration" in the paper's ablation)."""
    levels: tuple[str, ...] = LEVELS
    """Granularities to propose at."""
    min_mask_pixels: int = 16
    """Masks smaller than this are ignored."""
    background_dtype: str = "float16"
    """Storage of the per-pixel background features."""
    visibility_weighting: bool = True
    """Weight each mask's crop embedding in the fusion by how much of the object it shows (:mod:`opennerf_core.
    visibility`: the share of its outline neither occluded, by depth, nor cut by the image border); False: the
    paper's plain ``sum / |sum|``."""
    visibility_power: float = 2.0
    """The weight is ``max(visibility_floor, visibility) ** visibility_power``."""
    visibility_floor: float = 0.05
    """See ``visibility_power``: a fully occluded view still counts a little (an object seen only so is kept)."""
    center_embeddings: bool = True
    """Distil embeddings minus their model's mean: the fused table fuses crop embeddings minus the mean of every
    crop embedding seen (``sum_l w_l (e_l - m) / |...|``), and the per-pixel features are taken minus the mean of
    the keyframes' per-pixel features and renormalised. CLIP's image embeddings share a large offset, the modality
    gap (a clean crop's cosine to its own name is ~0.3); with it, ``sum / |sum|`` makes an object's relevancy
    proportional to how consistently its views agree (the shared offset adds up coherently, the semantic parts
    only as far as they agree), so an object seen with varying distractors ranks below a single noisy per-pixel
    feature. Centring removes the offset (and the mean semantic content) before fusion. False: the paper's plain
    fusion of raw embeddings. Measured on the demo: README.md, "What the demo shows"."""


@dataclass
class KeyframeKnowledge:
    """What the 2D stage learnt about one keyframe."""

    frame_index: int
    rows: dict[str, np.ndarray]
    """level -> [H, W] int32 row of that level's table (0 = no mask covers the pixel)"""
    background: np.ndarray
    """[h, w, D] per-pixel (background level) features on a coarse grid"""
    num_masks: dict[str, int] = field(default_factory=dict)
    track_ids: dict[str, np.ndarray] = field(default_factory=dict)
    """level -> [K] track id each kept mask voted for (0: untracked)"""


class KnowledgeBase:
    """The fused table plus the row allocation shared by all keyframes (thread-safe)."""

    def __init__(self, config: KnowledgeConfig) -> None:
        self.config = config
        self.table = FusedTable()
        self._rows: dict[str, dict[int, int]] = {lv: {} for lv in config.levels}
        self._keys: dict[str, list[int]] = {lv: [0] for lv in config.levels}  # row -> key; row 0 unused
        self._next_untracked = UNTRACKED_KEY_BASE
        self._lock = threading.Lock()
        self._background_sum: np.ndarray | None = None  # [D] float64 sum of the per-pixel features seen
        self._background_count = 0
        self.background_version = 0
        """Incremented when the per-pixel features' mean changes (the trainer re-reads it)."""

    def observe_background(self, features: np.ndarray) -> None:
        """Count a keyframe's per-pixel features ``[h, w, D]`` into their running mean."""
        flat = np.asarray(features, np.float64).reshape(-1, features.shape[-1])
        if not len(flat):
            return
        with self._lock:
            if self._background_sum is None or self._background_sum.shape != flat.shape[1:]:
                self._background_sum, self._background_count = np.zeros(flat.shape[1]), 0
            self._background_sum += flat.sum(axis=0)
            self._background_count += len(flat)
            self.background_version += 1

    def background_center(self) -> np.ndarray | None:
        """``[D]`` what the per-pixel features are centred on (their running mean), or None: no centring (off, or
        nothing seen yet)."""
        if not self.config.center_embeddings:
            return None
        with self._lock:
            if self._background_sum is None or not self._background_count:
                return None
            return self._background_sum / self._background_count

    def table_center(self) -> np.ndarray | None:
        """``[D]`` what the fused table's crop embeddings are centred on (their weighted mean), or None."""
        return self.table.mean() if self.config.center_embeddings else None

    def row_for(self, level: str, key: int) -> int:
        with self._lock:
            rows = self._rows[level]
            if key not in rows:
                rows[key] = len(self._keys[level])
                self._keys[level].append(key)
            return rows[key]

    def fresh_key(self) -> int:
        with self._lock:
            self._next_untracked += 1
            return self._next_untracked

    def num_rows(self, level: str) -> int:
        return len(self._keys[level])

    def dense_table(self, level: str, dim: int) -> np.ndarray:
        """[rows, D] fused embeddings in row order (row 0 and empty rows are zero)."""
        with self._lock:
            keys = list(self._keys[level])
        out = np.zeros((len(keys), dim), dtype=np.float32)
        ids, emb = self.table.table(level, self.table_center())
        if len(ids):
            lookup = {int(k): i for i, k in enumerate(ids)}
            for row, key in enumerate(keys):
                i = lookup.get(key)
                if i is not None:
                    out[row] = emb[i]
        return out

    def tracked_objects(self) -> int:
        """Number of fused entries at the object level."""
        ids, _ = self.table.table("object") if "object" in self.config.levels else ([], None)
        return len(ids)

    def state_dict(self) -> dict:
        """Arrays (the table's sums) and JSON values (level names, counters, row keys): what a checkpoint stores."""
        table = self.table.state_dict()
        # The table's npz form keeps its names in a string array; a checkpoint holds names as JSON.
        table.update(dim=int(table["dim"]), version=int(table["version"]),
                     levels=[str(lv) for lv in np.asarray(table["levels"]).reshape(-1).tolist()])
        with self._lock:
            keys = {lv: list(map(int, ks)) for lv, ks in self._keys.items()}
            next_untracked = int(self._next_untracked)
            background = {"count": int(self._background_count)}
            if self._background_sum is not None:
                background["sum"] = self._background_sum.copy()
        return {"table": table, "keys": keys, "next_untracked": next_untracked, "background": background}

    def load_state_dict(self, state: dict) -> None:
        self.table = FusedTable.from_state_dict(state["table"])
        self._keys = {lv: [int(k) for k in ks] for lv, ks in state["keys"].items()}
        self._rows = {lv: {k: i for i, k in enumerate(ks) if i > 0} for lv, ks in self._keys.items()}
        self._next_untracked = int(state["next_untracked"])
        background = state.get("background") or {}  # absent in checkpoints written before centring
        self._background_sum = (np.asarray(background["sum"], np.float64).copy() if "sum" in background else None)
        self._background_count = int(background.get("count", 0)) if self._background_sum is not None else 0
        self.background_version += 1


def extract_knowledge(frame: Frame, backend: Backend2D, kb: KnowledgeBase,
                      pixel_frame: Frame | None = None) -> KeyframeKnowledge:
    """Run the 2D stage on one frame (frames must arrive in order: trackers keep state); the per-pixel features
    come from ``pixel_frame`` when given (the same view at another resolution)."""
    cfg = kb.config
    rows: dict[str, np.ndarray] = {}
    num_masks: dict[str, int] = {}
    votes: dict[str, np.ndarray] = {}
    h, w = frame.height, frame.width
    for level in cfg.levels:
        boxes = np.asarray(backend.proposer.propose(frame, level), dtype=np.float32).reshape(-1, 4)
        masks = np.asarray(backend.masks.segment(frame, boxes), dtype=bool).reshape(-1, h, w) if len(boxes) else (
            np.zeros((0, h, w), dtype=bool)
        )
        areas = masks.reshape(masks.shape[0], h * w).sum(axis=1)  # h * w, not -1: a level may have no masks
        keep = areas >= cfg.min_mask_pixels
        masks, areas = masks[keep], areas[keep]
        embeddings = (
            np.asarray(backend.image_encoder.encode_masks(frame, masks), dtype=np.float32)
            if len(masks)
            else np.zeros((0, backend.embedding_dim), dtype=np.float32)
        )
        ids_image = backend.tracker.track(frame, level, masks, embeddings)
        track_ids = majority_vote_ids(masks, ids_image) if len(masks) else np.zeros(0, dtype=np.int64)
        keys = np.empty(len(masks), dtype=np.int64)
        for k, tid in enumerate(track_ids):
            keys[k] = int(tid) if (cfg.integration and tid > 0) else kb.fresh_key()
        if len(masks):
            weights = None
            if cfg.visibility_weighting:
                weights = fusion_weights(mask_visibility(masks, frame.depth), cfg.visibility_power,
                                         cfg.visibility_floor)
            kb.table.add(level, keys, embeddings, weights)
        level_rows = np.zeros((h, w), dtype=np.int32)
        # Large masks first so that smaller ones (nearer, or finer) stay visible on top.
        for k in np.argsort(-areas, kind="stable"):
            level_rows[masks[k]] = kb.row_for(level, int(keys[k]))
        rows[level] = level_rows
        num_masks[level] = int(len(masks))
        votes[level] = track_ids
    background = np.asarray(backend.pixel_features.extract(pixel_frame or frame), dtype=cfg.background_dtype)
    kb.observe_background(background)
    return KeyframeKnowledge(frame.index, rows, background, num_masks, votes)


def resample_knowledge(knowledge: KeyframeKnowledge, height: int, width: int) -> KeyframeKnowledge:
    """The row (id) maps of a keyframe's knowledge nearest-neighbour resampled to [height, width] (the background
    grid is sampled by relative position in training, whatever its size, so it is kept)."""
    rows = {lv: resize_image(r, width, height, "nearest") for lv, r in knowledge.rows.items()}
    return dataclasses.replace(knowledge, rows=rows)


def prepare_keyframe(frame: Frame, backend: Backend2D, kb: KnowledgeBase, knowledge_max_width: int,
                     train_max_width: int) -> tuple[Frame, KeyframeKnowledge]:
    """A keyframe as the camera saw it -> (the frame at training resolution, its knowledge at that resolution).

    Proposals, masks, crops for the image encoder and tracking run on the frame at up to ``knowledge_max_width``
    (the camera's own width when smaller), independent of the field's training resolution (``train_max_width``);
    their id maps are then resampled to the training frame (nearest). The per-pixel (background) features run on
    the knowledge frame too, except for backends whose feature grid follows the image size (a
    ``grid_shape(height, width)`` method, as the simulated one has): they run on the training frame, which gives
    such a grid at the density training samples it (and a keyframe keeps its memory); fixed grids (a ViT's patches)
    gain from the sharper input.
    """
    if knowledge_max_width < 1 or train_max_width < 1:
        raise ValueError(f"knowledge_max_width, train_max_width: expected >= 1, got {knowledge_max_width}, "
                         f"{train_max_width}")
    seen = resize_frame(frame, knowledge_max_width)
    if seen.width == min(frame.width, train_max_width):  # the 2D stage runs at the training resolution
        return seen, extract_knowledge(seen, backend, kb)
    train = resize_frame(frame, train_max_width)  # from the camera's frame: one resampling of the colour, not two
    follows_image = hasattr(backend.pixel_features, "grid_shape")
    knowledge = extract_knowledge(seen, backend, kb, pixel_frame=train if follows_image else None)
    return train, resample_knowledge(knowledge, train.height, train.width)
