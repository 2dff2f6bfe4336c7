"""Association precision and recall of a tracker against ground-truth ids.

A mask's *track id* is the majority id of the tracker's id image inside it (what the engine uses,
:func:`opennerf_core.tracking.majority_vote_ids`); its *ground-truth id* is its majority annotation id (background,
id 0, counts as a candidate: a mask mostly on background has ground truth 0). Over all pairs of masks of one level in
*different* frames:

- precision = pairs sharing a (non-zero) track id that also share a (non-zero) ground-truth id, over pairs
  sharing a track id;
- recall = the same count / pairs sharing a ground-truth id.

Ground-truth ids per level follow the simulated tracker's scheme: the object id at "object"; at "part" the part id,
falling back to the object id on object pixels that no part covers.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from opennerf_core.backends.base import Backend2D, Tracker
from opennerf_core.tracking import majority_vote_ids
from opennerf_core.types import LEVELS, Frame


@dataclass
class FrameMasks:
    """One frame's 2D-stage output that a tracker consumes."""

    frame: Frame
    masks: dict[str, np.ndarray]
    """level -> [K, H, W] bool proposal masks"""
    embeddings: dict[str, np.ndarray]
    """level -> [K, D] float32 crop embeddings"""


@dataclass
class AssociationScores:
    """Pair counts and the scores they give."""

    true_pairs: int
    predicted_pairs: int
    gt_pairs: int
    masks: int
    """masks scored"""
    seconds: float = 0.0
    """time spent in the tracker"""

    @property
    def precision(self) -> float:
        return self.true_pairs / self.predicted_pairs if self.predicted_pairs else 1.0

    @property
    def recall(self) -> float:
        return self.true_pairs / self.gt_pairs if self.gt_pairs else 1.0


def gt_id_image(frame: Frame, level: str) -> np.ndarray:
    """``[H, W] int64`` ground-truth ids of ``frame`` at ``level`` (see the module docstring)."""
    if frame.gt_objects is None:
        raise ValueError(f"frame {frame.index}: association scores need gt_objects (a generated scene)")
    objects = np.asarray(frame.gt_objects, np.int64)
    if level == "object" or frame.gt_parts is None:
        return objects
    parts = np.asarray(frame.gt_parts, np.int64)
    return np.where(parts > 0, parts, objects)


def mask_gt_ids(masks: np.ndarray, gt_ids: np.ndarray) -> np.ndarray:
    """``masks [K, H, W]``, ``gt_ids [H, W]`` -> ``[K]`` the most frequent id under each mask, 0 included."""
    # Shift by one so background (0) takes part in the vote, then shift back.
    return majority_vote_ids(masks, gt_ids + 1, min_fraction=0.0) - 1


def pair_counts(track_ids: np.ndarray, gt_ids: np.ndarray, frame_ids: np.ndarray) -> tuple[int, int, int]:
    """``[M]`` track ids (0 = none), ground-truth ids (0 = none), frames of M masks -> (true, predicted, gt) counts
    of cross-frame pairs."""

    def same_pairs(*keys: np.ndarray) -> int:
        ok = np.all([k != 0 for k in keys], axis=0)
        if not ok.any():
            return 0
        key = np.stack([k[ok] for k in keys], axis=1)
        _, n_all = np.unique(key, axis=0, return_counts=True)
        _, n_frame = np.unique(np.column_stack([key, frame_ids[ok]]), axis=0, return_counts=True)
        # all pairs sharing the key minus those inside one frame
        return int((np.sum(n_all * (n_all - 1)) - np.sum(n_frame * (n_frame - 1))) // 2)

    track_ids, gt_ids, frame_ids = (np.asarray(a, np.int64) for a in (track_ids, gt_ids, frame_ids))
    return same_pairs(track_ids, gt_ids), same_pairs(track_ids), same_pairs(gt_ids)


def frame_masks(
    frames: Iterable[Frame], backend: Backend2D, levels: tuple[str, ...] = LEVELS, min_mask_pixels: int = 16
) -> list[FrameMasks]:
    """Run the proposer, mask generator and image encoder of ``backend`` on ``frames`` (as the 2D stage does)."""
    out = []
    for frame in frames:
        h, w = frame.height, frame.width
        masks, embeddings = {}, {}
        for level in levels:
            boxes = np.asarray(backend.proposer.propose(frame, level), np.float32).reshape(-1, 4)
            m = np.asarray(backend.masks.segment(frame, boxes), bool).reshape(-1, h, w) if len(boxes) else (
                np.zeros((0, h, w), bool))
            m = m[m.reshape(len(m), h * w).sum(axis=1) >= min_mask_pixels]
            e = (np.asarray(backend.image_encoder.encode_masks(frame, m), np.float32) if len(m)
                 else np.zeros((0, backend.embedding_dim), np.float32))
            masks[level], embeddings[level] = m, e
        out.append(FrameMasks(frame, masks, embeddings))
    return out


def association_scores(
    items: list[FrameMasks],
    tracker: Tracker,
    levels: tuple[str, ...] | None = None,
    depth_provider: Callable[[Frame], np.ndarray | None] | None = None,
) -> dict[str, AssociationScores]:
    """Run ``tracker`` over ``items`` in order (after ``reset()``) and score its associations per level, plus
    ``"all"`` (the levels' pair counts summed).

    ``depth_provider``: frames reach the tracker *without* depth and the tracker's ``set_depth_provider`` gets this
    callable (e.g. depth rendered from a trained field); None: the frames' own (sensor) depth.
    """
    levels = tuple(items[0].masks) if levels is None and items else tuple(levels or ())
    tracker.reset()
    if depth_provider is not None:
        if not hasattr(tracker, "set_depth_provider"):
            raise ValueError(f"association_scores: {tracker!r} has no set_depth_provider(); pass depth_provider=None")
        tracker.set_depth_provider(depth_provider)
    per = {lv: ([], [], []) for lv in levels}
    seconds = dict.fromkeys(levels, 0.0)
    for item in items:
        frame = dataclasses.replace(item.frame, depth=None) if depth_provider is not None else item.frame
        for lv in levels:
            masks = item.masks[lv]
            t0 = time.perf_counter()
            ids_image = tracker.track(frame, lv, masks, item.embeddings[lv])
            seconds[lv] += time.perf_counter() - t0
            if not len(masks):
                continue
            tracks, gts, frames = per[lv]
            tracks.append(majority_vote_ids(masks, np.asarray(ids_image)))
            gts.append(mask_gt_ids(masks, gt_id_image(item.frame, lv)))
            frames.append(np.full(len(masks), item.frame.index, np.int64))
    out: dict[str, AssociationScores] = {}
    for lv in levels:
        tracks, gts, frames = (np.concatenate(a) if a else np.zeros(0, np.int64) for a in per[lv])
        tp, pp, gp = pair_counts(tracks, gts, frames)
        out[lv] = AssociationScores(tp, pp, gp, len(tracks), seconds[lv])
    out["all"] = AssociationScores(
        sum(s.true_pairs for s in out.values()), sum(s.predicted_pairs for s in out.values()),
        sum(s.gt_pairs for s in out.values()), sum(s.masks for s in out.values()), sum(seconds.values()),
    )
    return out
