"""The geometric tracker: warping against analytic references, matching against brute force, the tracker on
synthetic views, and association precision / recall on the generated scene against its ground-truth ids."""

from __future__ import annotations

import dataclasses
import itertools
import threading

import numpy as np
import pytest

from opennerf_core.backends.geometric_tracker import (
    GeometricTracker,
    GeometricTrackerConfig,
    mask_overlaps,
    match_masks,
    paint_ids,
    project_visible,
    warp_mask,
)
from opennerf_core.tracking_eval import mask_gt_ids, pair_counts
from opennerf_core.types import Frame

H, W = 40, 60
K = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])


def _pose(tx: float = 0.0, ty: float = 0.0, tz: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (tx, ty, tz)
    return T


def _rect(y0: int, y1: int, x0: int, x1: int, shape=(H, W)) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[y0:y1, x0:x1] = True
    return m


# --- pure geometry ------------------------------------------------------------------------------------------------


def test_identity_warp_returns_the_mask():
    mask = _rect(5, 20, 10, 30) | _rect(25, 35, 40, 55)
    depth = np.full((H, W), 2.0, np.float32)
    got = warp_mask(mask, depth, K, _pose(), K, _pose(), (H, W), depth, close_px=0)
    np.testing.assert_array_equal(got, mask)


def test_warp_of_a_plane_under_translation_shifts_by_the_disparity():
    # A fronto-parallel plane at z = 2: a camera moved by 0.4 m along +x sees it shifted by f * 0.4 / 2 = 10 px left.
    depth = np.full((H, W), 2.0)
    mask = _rect(10, 30, 20, 40)
    got = warp_mask(mask, depth, K, _pose(), K, _pose(tx=0.4), (H, W), depth, close_px=0)
    np.testing.assert_array_equal(got, _rect(10, 30, 10, 30))
    # Moving towards the plane by 1 m doubles its image around the principal point (zoom: the splat has holes,
    # which closing fills).
    near = np.full((H, W), 1.0)
    got = warp_mask(_rect(15, 25, 25, 35), depth, K, _pose(), K, _pose(tz=1.0), (H, W), near, close_px=1)
    ref = _rect(10, 30, 20, 40)
    iou, _ = mask_overlaps(got[None], ref[None])
    assert iou[0, 0] > 0.9


def test_z_test_drops_what_the_new_view_sees_occluded_and_invalid_depth():
    depth = np.full((H, W), 2.0)
    mask = _rect(10, 30, 20, 40)
    new_depth = depth.copy()
    new_depth[:, :30] = 1.0  # an occluder covers the left half of the new view
    new_depth[:, 35:38] = np.nan  # invalid depth fails the test too
    got = warp_mask(mask, depth, K, _pose(), K, _pose(), (H, W), new_depth, close_px=0)
    np.testing.assert_array_equal(got, mask & ~_rect(0, H, 0, 30) & ~_rect(0, H, 35, 38))
    # Without depth for the new view there is no occlusion test.
    np.testing.assert_array_equal(warp_mask(mask, depth, K, _pose(), K, _pose(), (H, W), None, close_px=0), mask)
    # Pixels without stored depth cannot be warped.
    holey = depth.copy()
    holey[10:20] = 0.0
    got = warp_mask(mask, holey, K, _pose(), K, _pose(), (H, W), depth, close_px=0)
    np.testing.assert_array_equal(got, mask & ~_rect(10, 20, 0, W))


def test_project_visible_rejects_behind_and_outside():
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [10.0, 0.0, 2.0], [0.0, 0.0, 1e-9]])
    idx = project_visible(pts, K, _pose(), (H, W), None, 0.05, 0.02)
    assert idx[0] == (H // 2) * W + W // 2
    assert idx[1:].tolist() == [-1, -1, -1]


def test_mask_overlaps_against_counting():
    rng = np.random.default_rng(0)
    a, b = rng.random((3, 8, 9)) < 0.4, rng.random((4, 8, 9)) < 0.5
    a[2] = False
    iou, cont = mask_overlaps(b, a)
    for k, j in itertools.product(range(3), range(4)):
        inter, union = (a[k] & b[j]).sum(), (a[k] | b[j]).sum()
        small = min(a[k].sum(), b[j].sum())
        assert iou[k, j] == pytest.approx(inter / union if union else 0.0)
        assert cont[k, j] == pytest.approx(inter / small if small else 0.0)


@pytest.mark.parametrize("seed", range(8))
def test_match_masks_is_the_best_admissible_one_to_one_assignment(seed):
    rng = np.random.default_rng(seed)
    k, t = int(rng.integers(1, 5)), int(rng.integers(1, 5))
    score, sim = rng.random((k, t)), rng.uniform(-1, 1, (k, t))
    got = match_masks(score, sim, 0.3, 0.0)
    ok = (score >= 0.3) & (sim >= 0.0)
    assigned = got[got >= 0]
    assert len(set(assigned.tolist())) == len(assigned)  # one to one
    assert all(ok[i, c] for i, c in enumerate(got) if c >= 0)
    total = sum(score[i, c] for i, c in enumerate(got) if c >= 0)
    best = 0.0  # brute force over partial injections
    for perm in itertools.permutations(list(range(t)) + [-1] * k, k):
        if any(c >= 0 and not ok[i, c] for i, c in enumerate(perm)):
            continue
        best = max(best, sum(score[i, c] for i, c in enumerate(perm) if c >= 0))
    assert total == pytest.approx(best)


def test_paint_ids_puts_smaller_masks_on_top():
    big, small = _rect(0, 20, 0, 20), _rect(5, 10, 5, 10)
    img = paint_ids(np.stack([small, big]), np.array([7, 3]))
    assert img.dtype == np.int32 and img[7, 7] == 7 and img[15, 15] == 3 and img[30, 30] == 0


# --- the tracker on synthetic views -------------------------------------------------------------------------------


def _frame(index: int, pose: np.ndarray, depth: np.ndarray | None) -> Frame:
    return Frame(index, index, np.zeros((H, W, 3), np.uint8), K.copy(), pose, depth=depth)


def _two_objects(tx: float):
    """Two boxes on a plane at z = 2, seen from x = tx: masks [2, H, W] and depth."""
    shift = int(round(50 * tx / 2.0))
    depth = np.full((H, W), 2.0)
    masks = np.stack([_rect(5, 20, 5 - shift + 10, 20 - shift + 10), _rect(22, 38, 30 - shift + 10, 50 - shift + 10)])
    return masks, depth


def _emb(*vs):
    e = np.asarray(vs, np.float32)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def test_tracks_persist_and_appearance_vetoes_a_join():
    tracker = GeometricTracker()
    emb = _emb([1, 0, 0], [0, 1, 0])
    ids_seen = []
    for i, tx in enumerate((0.0, 0.08, 0.16, 0.24)):
        masks, depth = _two_objects(tx)
        img = tracker.track(_frame(i, _pose(tx=tx), depth), "object", masks, emb)
        ids_seen.append((img[masks[0]].max(), img[masks[1]].max()))
        assert (img[~(masks[0] | masks[1])] == 0).all()
    assert len(set(ids_seen)) == 1 and ids_seen[0][0] != ids_seen[0][1] and min(ids_seen[0]) > 0
    # Same place, different appearance (below min_similarity): a new track, not the old one.
    masks, depth = _two_objects(0.32)
    img = tracker.track(_frame(4, _pose(tx=0.32), depth), "object", masks, _emb([-1, 0.1, 0], [0, 1, 0]))
    assert img[masks[0]].max() not in ids_seen[0] and img[masks[1]].max() == ids_seen[0][1]
    # The part level has its own bank: the same masks there start tracks of their own.
    img = tracker.track(_frame(5, _pose(tx=0.32), depth), "part", masks, emb)
    assert not set(np.unique(img[img > 0]).tolist()) & set(ids_seen[0])
    tracker.reset()
    assert tracker.num_tracks("object") == 0


def test_bank_is_bounded_and_old_tracks_are_forgotten():
    tracker = GeometricTracker(bank_size=2)
    depth = np.full((H, W), 2.0)
    for i in range(6):  # a different, non-overlapping mask each frame: a new track each time
        mask = _rect(0, 10, 10 * i, 10 * i + 8)[None]
        tracker.track(_frame(i, _pose(), depth), "object", mask, _emb([1, 0]))
    assert tracker.num_tracks("object") == 2
    assert len(tracker._levels["object"].bank) == 2


def test_depth_provider_stands_in_for_missing_depth():
    calls = []

    def provider(frame):
        calls.append(frame.index)
        return np.full((frame.height, frame.width), 2.0)

    emb = _emb([1, 0, 0], [0, 1, 0])
    without = GeometricTracker()
    with_provider = GeometricTracker()
    with_provider.set_depth_provider(provider)
    for i, tx in enumerate((0.0, 0.08)):
        masks, _ = _two_objects(tx)
        a = without.track(_frame(i, _pose(tx=tx), None), "object", masks, emb)
        b = with_provider.track(_frame(i, _pose(tx=tx), None), "object", masks, emb)
    assert calls == [0, 1]
    assert b[masks[0]].max() == 1 and b[masks[1]].max() == 2  # joined the first frame's tracks
    assert a[masks[0]].max() == 3 and a[masks[1]].max() == 4  # nothing to warp: new tracks
    # Appearance-only matching when asked for, for views without any depth.
    appearance = GeometricTracker(appearance_only_similarity=0.9)
    for i in range(2):
        masks, _ = _two_objects(0.08 * i)
        c = appearance.track(_frame(i, _pose(tx=0.08 * i), None), "object", masks, emb)
    assert c[masks[0]].max() == 1 and c[masks[1]].max() == 2


def test_thread_safe_across_levels():
    masks_depth = [_two_objects(0.08 * i) for i in range(4)]
    emb = _emb([1, 0, 0], [0, 1, 0])

    def run(tracker, level, out):
        for i, (masks, depth) in enumerate(masks_depth):
            out.append(tracker.track(_frame(i, _pose(tx=0.08 * i), depth), level, masks, emb))

    ref_tracker, ref = GeometricTracker(), []
    run(ref_tracker, "object", ref)
    shared, outs = GeometricTracker(), {"object": [], "part": []}
    threads = [threading.Thread(target=run, args=(shared, lv, outs[lv])) for lv in outs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for lv in outs:  # ids differ (one counter), the partition into tracks does not
        for got, want in zip(outs[lv], ref):
            assert len(np.unique(got)) == len(np.unique(want))
            assert (got[masks_depth[0][0][0]] == 0).sum() == (want[masks_depth[0][0][0]] == 0).sum()


def test_errors_name_the_input():
    tracker = GeometricTracker()
    masks, depth = _two_objects(0.0)
    with pytest.raises(ValueError, match="level must be one of"):
        tracker.track(_frame(0, _pose(), depth), "scene", masks, np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"masks must be \[K, H, W\]"):
        tracker.track(_frame(0, _pose(), depth), "object", masks[:, :10], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="frame depth must be"):
        tracker.track(_frame(0, _pose(), depth[:10]), "object", masks, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="unknown option"):
        GeometricTracker(bank=3)
    with pytest.raises(ValueError, match="bank_size"):
        GeometricTrackerConfig(bank_size=0)


def test_is_the_onnx_backends_default_tracker():
    from opennerf_core.backends.onnx import build_default_tracker

    tracker = build_default_tracker(bank_size=3)
    assert isinstance(tracker, GeometricTracker) and tracker.config.bank_size == 3


# --- association scores -------------------------------------------------------------------------------------------


def test_pair_counts_against_brute_force():
    rng = np.random.default_rng(3)
    tracks, gts, frames = rng.integers(0, 4, 40), rng.integers(0, 4, 40), rng.integers(0, 5, 40)
    tp = pp = gp = 0
    for i, j in itertools.combinations(range(40), 2):
        if frames[i] == frames[j]:
            continue
        same_t = tracks[i] == tracks[j] != 0
        same_g = gts[i] == gts[j] != 0
        tp, pp, gp = tp + (same_t and same_g), pp + same_t, gp + same_g
    assert pair_counts(tracks, gts, frames) == (tp, pp, gp)


def test_mask_gt_id_is_the_majority_annotation_including_background():
    gt = np.zeros((4, 10), np.int64)
    gt[:, :3] = 5
    masks = np.stack([_rect(0, 4, 0, 5, (4, 10)), _rect(0, 4, 0, 8, (4, 10))])
    assert mask_gt_ids(masks, gt).tolist() == [5, 0]


UNJUDGED_MASK_FAILURES = dict(
    shadow_prob=0.0, texture_patch_prob=0.0, mask_merge_prob=0.0, mask_leak_prob=0.0, mask_hole_prob=0.0,
    boundary_noise_px=2,
)
"""Simulated mask failures switched off for the association scores: ``tracking_eval`` gives a mask the id most
frequent under it, so a shadow's mask counts as its host surface and a merged or leaked mask as one of its two
objects, pairs no tracker should make (with them on, the geometric tracker scores object recall 0.82 and part
precision 0.86 here)."""


@pytest.fixture(scope="module")
def scene_masks():
    """24 generated frames at 160x120 through the simulated proposer, masks and image encoder: default noise except
    SAM's failures that the association scores cannot judge (:data:`UNJUDGED_MASK_FAILURES`)."""
    from opennerf_core.backends.simulated import make_simulated_backend
    from opennerf_core.scenes import SceneConfig, generate_frames
    from opennerf_core.tracking_eval import frame_masks

    frames, labels = generate_frames(SceneConfig(num_frames=24, width=160, height=120))
    backend = make_simulated_backend(labels=labels, **UNJUDGED_MASK_FAILURES)
    return frame_masks(list(frames), backend)


def test_association_precision_and_recall_on_the_generated_scene(scene_masks):
    from opennerf_core.tracking_eval import association_scores

    scores = association_scores(scene_masks, GeometricTracker())
    for level, s in scores.items():
        assert s.gt_pairs > 100, level
        assert s.precision >= 0.9, (level, s)
        assert s.recall >= 0.9, (level, s)
    # The same depth through the provider (frames without depth) gives the same associations.
    by_index = {m.frame.index: m.frame.depth for m in scene_masks}
    via_provider = association_scores(scene_masks, GeometricTracker(), depth_provider=lambda f: by_index[f.index])
    assert dataclasses.replace(via_provider["all"], seconds=0) == dataclasses.replace(scores["all"], seconds=0)


def test_frames_without_masks():
    tracker = GeometricTracker()
    masks, depth = _two_objects(0.0)
    empty = np.zeros((0, H, W), bool)
    img = tracker.track(_frame(0, _pose(), depth), "object", empty, np.zeros((0,), np.float32))
    assert img.shape == (H, W) and img.dtype == np.int32 and not img.any()
    tracker.track(_frame(1, _pose(), depth), "object", masks, _emb([1, 0], [0, 1]))
    assert not tracker.track(_frame(2, _pose(), depth), "object", empty, np.zeros((0, 2))).any()
    assert mask_overlaps(empty, masks).__len__() == 2 and mask_overlaps(empty, masks)[0].shape == (2, 0)
