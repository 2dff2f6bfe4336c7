"""The simulated 2D backend (and the MiniLM text encoder) on small ray-cast scenes of spheres on a floor."""

import threading

import numpy as np
import pytest

from opennerf_core.backends import make_backend
from opennerf_core.backends.minilm import MiniLMTextEncoder, shared_minilm_encoder
from opennerf_core.backends.simulated import FRESH_TRACK_BASE, SimulatedConfig, make_simulated_backend
from opennerf_core.fusion import FusedTable
from opennerf_core.tracking import majority_vote_ids
from opennerf_core.types import Frame, SceneLabels

H = W = 64
LABELS = SceneLabels(
    objects={1: "mug", 2: "bowl", 3: "banana", 4: "floor"},
    parts={11: ("handle", 1), 12: ("rim", 2)},
)
NAMES = ["mug", "bowl", "banana", "floor"]
# id, centre, radius; parts: part id, axis, threshold (a cap of the sphere where (p - c) . axis > t * r)
SPHERES = [(1, (0.35, 0.0, 0.25), 0.25), (2, (-0.4, 0.25, 0.2), 0.2), (3, (0.0, -0.45, 0.18), 0.18)]
PARTS = {1: (11, (1.0, 0.0, 0.0), 0.55), 2: (12, (0.0, 0.0, 1.0), 0.6)}
FLOOR_ID, FLOOR_RADIUS = 4, 1.2


def look_at(eye, target) -> np.ndarray:
    """[4, 4] camera(optical: x right, y down, z forward)-to-world pose."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = eye
    return pose


def render(index, pose, spheres=SPHERES, floor=True, size=(H, W)) -> Frame:
    """Ray-cast spheres (with cap parts) and a floor disc; depth is z in the optical frame."""
    h, w = size
    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:h, 0:w]
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # [3, N], z = 1
    d = (pose[:3, :3] @ rays).T  # [N, 3] world, t along it = optical depth
    o = pose[:3, 3]
    best = np.full(d.shape[0], np.inf)
    obj = np.zeros(d.shape[0], np.uint16)
    part = np.zeros(d.shape[0], np.uint16)
    if floor:
        down = d[:, 2] < -1e-9
        t = np.where(down, -o[2] / np.minimum(d[:, 2], -1e-9), 0.0)
        hit = down & (np.linalg.norm((o + t[:, None] * d)[:, :2], axis=1) < FLOOR_RADIUS)
        t = np.where(hit, t, np.inf)
        best = np.where(hit, t, best)
        obj[hit] = FLOOR_ID
    for oid, c, r in spheres:
        oc = o - np.asarray(c)
        b = d @ oc
        a = np.sum(d * d, axis=1)
        disc = b * b - a * (oc @ oc - r * r)
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
        hit = (disc > 0) & (t > 0) & (t < best)
        best[hit] = t[hit]
        obj[hit] = oid
        part[hit] = 0
        if oid in PARTS:
            pid, axis, thr = PARTS[oid]
            p = o + t[:, None] * d - np.asarray(c)
            part[hit & (p @ np.asarray(axis) > thr * r)] = pid
    depth = np.where(np.isfinite(best), best, 0.0).astype(np.float32).reshape(h, w)
    return Frame(
        index=index,
        stamp_ns=index * 100_000_000,
        rgb=np.zeros((h, w, 3), np.uint8),
        K=K,
        pose_c2w=pose,
        depth=depth,
        gt_objects=obj.reshape(h, w),
        gt_parts=part.reshape(h, w),
    )


def orbit(n=24, radius=1.5, height=0.9):
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        out.append(render(i, look_at((radius * np.cos(a), radius * np.sin(a), height), (0.0, 0.0, 0.15))))
    return out


@pytest.fixture(scope="module")
def frames():
    return orbit()


@pytest.fixture(scope="module")
def text():
    return shared_minilm_encoder()


def backend(**overrides):
    b = make_simulated_backend(**overrides)
    b.set_labels(LABELS)
    return b


def clean_backend(**overrides):
    b = make_simulated_backend(SimulatedConfig.clean(**overrides))
    b.set_labels(LABELS)
    return b


def part_level_ids(frame):
    return np.where(frame.gt_parts > 0, frame.gt_parts, frame.gt_objects).astype(np.int64)


def annotation_boxes(frame, level, min_pixels=16):
    """{region id: box} of what the clean proposer should propose."""
    out = {}
    for oid in np.unique(frame.gt_objects[frame.gt_objects > 0]):
        obj = frame.gt_objects == oid
        parts = [p for p in np.unique(frame.gt_parts[obj & (frame.gt_parts > 0)]) if (frame.gt_parts == p).sum() >= 16]
        if obj.sum() < min_pixels:
            continue
        regions = [(oid, obj)] if level == "object" or not parts else [(p, frame.gt_parts == p) for p in parts]
        for rid, m in regions:
            ys, xs = np.nonzero(m)
            out[int(rid)] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    return out


def box_iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def cosine(a, b):
    return float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def annotation_masks(frame, ids):
    return np.stack([(frame.gt_objects == i) | (frame.gt_parts == i) for i in ids])


# --- MiniLM -------------------------------------------------------------------------------------------------------


def test_minilm_embeddings_are_unit_cached_and_semantic(text):
    e = text.encode_text(["coffee cup", "mug", "bowl", "coffee cup"])
    assert e.shape == (4, 384) and e.dtype == np.float32 and text.embedding_dim == 384
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(e[0], e[3])
    assert e[0] @ e[1] > e[0] @ e[2]  # "coffee cup" is nearer to "mug" than to "bowl"
    assert text.encode_text([]).shape == (0, 384)
    with pytest.raises(TypeError, match="list"):
        text.encode_text("mug")


def test_minilm_is_thread_safe(text):
    phrases = [f"a photo of thing number {i}" for i in range(12)]
    results = {}

    def work(i):
        results[i] = text.encode_text(phrases[i % 3 :: 3] + phrases)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ref = MiniLMTextEncoder().encode_text(phrases)  # a fresh model, no shared cache
    assert len(results) == 4
    for i, out in results.items():
        np.testing.assert_allclose(out, np.concatenate([ref[i % 3 :: 3], ref]), atol=1e-5)


# --- backend plumbing ---------------------------------------------------------------------------------------------


def test_registered_as_simulated_and_named(text):
    b = make_backend("simulated", seed=3, drop_prob=0.0)
    assert b.name == "simulated" and b.embedding_dim == 384 and b.text_encoder is text
    assert "simulated" in repr(b.proposer) and "seed=3" in repr(b.tracker)
    with pytest.raises(ValueError, match="drop_probb"):
        make_simulated_backend(drop_probb=0.1)
    with pytest.raises(ValueError, match="drop_prob"):
        SimulatedConfig(drop_prob=1.5)


def test_frame_without_annotation_is_a_clear_error():
    f = render(0, look_at((1.5, 0, 0.9), (0, 0, 0.15)))
    f.gt_objects = None
    with pytest.raises(ValueError, match="gt_objects"):
        backend().proposer.propose(f, "object")
    with pytest.raises(ValueError, match="level"):
        backend().proposer.propose(render(0, look_at((1.5, 0, 0.9), (0, 0, 0.15))), "scene")


def test_outputs_have_the_documented_shapes_and_are_normalised(frames):
    b = backend()
    f = frames[5]
    for level in ("object", "part"):
        boxes = b.proposer.propose(f, level)
        assert boxes.dtype == np.float32 and boxes.ndim == 2 and boxes.shape[1] == 4 and len(boxes) > 0
        assert np.all(boxes[:, 2] > boxes[:, 0]) and np.all(boxes[:, 3] > boxes[:, 1])
        assert boxes.min() >= 0 and boxes[:, [0, 2]].max() <= W and boxes[:, [1, 3]].max() <= H
        masks = b.masks.segment(f, boxes)
        assert masks.dtype == bool and masks.shape == (len(boxes), H, W)
        emb = b.image_encoder.encode_masks(f, masks)
        assert emb.dtype == np.float32 and emb.shape == (len(boxes), 384)
        np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
        ids = b.tracker.track(f, level, masks, emb)
        assert ids.dtype == np.int32 and ids.shape == (H, W)
    feats = b.pixel_features.extract(f)
    assert feats.dtype == np.float32 and feats.shape == (H // 4, W // 4, 384)
    np.testing.assert_allclose(np.linalg.norm(feats, axis=-1), 1.0, atol=1e-5)
    assert b.masks.segment(f, np.zeros((0, 4), np.float32)).shape == (0, H, W)
    assert b.image_encoder.encode_masks(f, np.zeros((0, H, W), bool)).shape == (0, 384)


def run_all(b, frame):
    out = []
    for level in ("object", "part"):
        boxes = b.proposer.propose(frame, level)
        masks = b.masks.segment(frame, boxes)
        emb = b.image_encoder.encode_masks(frame, masks)
        out += [boxes, masks, emb, b.tracker.track(frame, level, masks, emb)]
    return out + [b.pixel_features.extract(frame)]


def test_deterministic_per_seed_and_frame(frames):
    a, b, c = backend(seed=7), backend(seed=7), backend(seed=8)
    outs_a = [run_all(a, f) for f in frames[:6]]
    outs_b = [run_all(b, f) for f in reversed(frames[:6])][::-1]  # order does not matter
    for xa, xb in zip(outs_a, outs_b):
        for u, v in zip(xa, xb):
            np.testing.assert_array_equal(u, v)
    outs_c = [run_all(c, f) for f in frames[:6]]
    assert any(not np.array_equal(u[-1], v[-1]) for u, v in zip(outs_a, outs_c))


# --- clean configuration == annotations ---------------------------------------------------------------------------


@pytest.mark.parametrize("level", ["object", "part"])
def test_clean_config_reproduces_the_annotation(frames, text, level):
    # part_max_relative_area=1: a part that fills most of its visible object is otherwise (rightly) named the object.
    b = clean_backend(part_max_relative_area=1.0)
    for f in frames[::3]:
        want = annotation_boxes(f, level)
        boxes = b.proposer.propose(f, level)
        got = sorted(tuple(int(v) for v in box) for box in boxes)
        assert got == sorted(want.values())
        np.testing.assert_array_equal(boxes, np.round(boxes))
        ids = [rid for box in got for rid, wbox in want.items() if wbox == box]
        masks = b.masks.segment(f, np.asarray(got, np.float32))
        np.testing.assert_array_equal(masks, annotation_masks(f, ids))
        emb = b.image_encoder.encode_masks(f, masks)
        names = text.encode_text([LABELS.name_of(i) for i in ids])
        np.testing.assert_allclose(emb, names, atol=1e-5)
        want_ids = f.gt_objects.astype(np.int64) if level == "object" else part_level_ids(f)
        np.testing.assert_array_equal(b.tracker.track(f, level, masks, emb), want_ids)


def test_clean_pixel_features_are_the_name_embeddings(frames, text):
    f = frames[2]
    feats = clean_backend().pixel_features.extract(f)
    cells = f.gt_objects[2::4, 2::4]
    table = {i: text.encode_text([LABELS.name_of(i) or "background"])[0] for i in np.unique(cells)}
    want = np.stack([table[i] for i in cells.ravel()]).reshape(feats.shape)
    np.testing.assert_allclose(feats, want, atol=1e-5)


# --- proposer knobs -------------------------------------------------------------------------------------------------


def test_drop_prob_removes_that_share_of_proposals(frames):
    full = sum(len(clean_backend().proposer.propose(f, "object")) for f in frames)
    half = sum(len(clean_backend(drop_prob=0.5).proposer.propose(f, "object")) for f in frames)
    assert all(
        len(clean_backend(drop_prob=1.0).proposer.propose(f, lv)) == 0 for f in frames for lv in ("object", "part")
    )
    assert 0.3 * full < half < 0.7 * full


def test_box_jitter_moves_the_boxes(frames):
    ious = []
    for f in frames:
        want = annotation_boxes(f, "object")
        for box in clean_backend(box_jitter=0.3).proposer.propose(f, "object"):
            ious.append(max(box_iou(box, w) for w in want.values()))
    assert 0.3 < np.mean(ious) < 0.85


def test_split_part_prob_proposes_a_part_instead_of_its_object(frames):
    b = clean_backend(split_part_prob=1.0)
    seen = 0
    for f in frames:
        parts = annotation_boxes(f, "part")
        objs = annotation_boxes(f, "object")
        got = {tuple(int(v) for v in box) for box in b.proposer.propose(f, "object")}
        for oid, (pid, _, _) in PARTS.items():
            if pid in parts and oid in objs:
                assert parts[pid] in got and objs[oid] not in got
                seen += 1
    assert seen >= 5


def test_merge_parts_prob_proposes_whole_objects_at_part_level(frames):
    b = clean_backend(merge_parts_prob=1.0)
    for f in frames[::2]:
        got = sorted(tuple(int(v) for v in box) for box in b.proposer.propose(f, "part"))
        assert got == sorted(annotation_boxes(f, "object").values())


def test_part_drop_prob_removes_part_boxes_only(frames):
    b = clean_backend(part_drop_prob=1.0)
    for f in frames[::2]:
        parts = annotation_boxes(f, "part")
        got = {tuple(int(v) for v in box) for box in b.proposer.propose(f, "part")}
        objects_without_parts = {box for rid, box in parts.items() if rid in LABELS.objects}
        assert got == objects_without_parts


# --- mask generator -------------------------------------------------------------------------------------------------


def test_boundary_noise_changes_masks_near_their_boundary_only(frames):
    from scipy import ndimage

    b = clean_backend(boundary_noise_prob=1.0, boundary_noise_px=2)
    changed, ious = 0, []
    for f in frames[::4]:
        want = annotation_boxes(f, "object")
        ids, boxes = list(want), np.asarray(list(want.values()), np.float32)
        ref = annotation_masks(f, ids)
        got = b.masks.segment(f, boxes)
        for g, r in zip(got, ref):
            band = ndimage.binary_dilation(r, iterations=2) & ~ndimage.binary_erosion(r, iterations=2)
            assert not np.any((g ^ r) & ~band)
            changed += int(np.any(g ^ r))
            ious.append((g & r).sum() / (g | r).sum())
    assert changed >= 0.8 * len(ious) and 0.3 < np.mean(ious) < 0.95


def test_mask_is_the_best_fitting_region_cut_to_the_box(frames):
    f = frames[0]
    b = clean_backend()
    ys, xs = np.nonzero(f.gt_objects == FLOOR_ID)
    empty = [0, 0, 6, 6]  # sky: no region fits
    half_floor = [xs.min(), ys.min(), (xs.min() + xs.max()) // 2, ys.max() + 1]
    masks = b.masks.segment(f, np.array([empty, half_floor], np.float32))
    assert not masks[0].any()
    want = (f.gt_objects == FLOOR_ID).copy()
    want[:, half_floor[2] :] = False
    np.testing.assert_array_equal(masks[1], want)


# --- image encoder --------------------------------------------------------------------------------------------------


def object_masks(frame):
    want = annotation_boxes(frame, "object")
    return list(want), annotation_masks(frame, list(want))


def test_viewing_angle_degrades_recognition_smoothly(frames, text):
    b = clean_backend(angle_penalty=0.85)
    q, sim = [], []
    for f in frames:
        ids, masks = object_masks(f)
        emb, reports = b.image_encoder.encode_masks_with_reports(f, masks)
        for i, e, r in zip(ids, emb, reports):
            if i == 1:  # the mug, never occluded much from this orbit
                q.append(r.quality)
                sim.append(cosine(e, text.encode_text(["mug"])[0]))
    q, sim = np.array(q), np.array(sim)
    assert q.min() < 0.35 and q.max() > 0.8 and q.min() >= 0.15 - 1e-9
    assert np.corrcoef(q, sim)[0, 1] > 0.9
    # Smooth in the camera angle: neighbouring views (15 degrees apart) change quality by little.
    assert np.max(np.abs(np.diff(np.r_[q, q[0]]))) < 0.25


def test_occlusion_by_a_nearer_object_degrades_recognition(text):
    # The mug stands behind the banana on the camera's line of sight; both rest on the floor (contact != occlusion).
    spheres = [(1, (0.0, 0.0, 0.25), 0.25), (3, (0.7, 0.1, 0.18), 0.18)]
    f = render(0, look_at((1.6, 0.0, 0.6), (0.0, 0.0, 0.2)), spheres=spheres)
    b = clean_backend(occlusion_penalty=1.0, occluder_distractor_prob=1.0)
    ids, masks = object_masks(f)
    emb, reports = b.image_encoder.encode_masks_with_reports(f, masks)
    rep = dict(zip(ids, reports))
    assert rep[1].occluded_fraction > 0.15 and rep[1].occluder_id == 3 and rep[1].distractor == "banana"
    assert rep[1].quality == pytest.approx(1 - rep[1].occluded_fraction)
    assert rep[3].occluded_fraction == 0.0 and rep[3].quality == 1.0  # the floor under it does not occlude it
    mug = text.encode_text(["mug"])[0]
    assert cosine(emb[ids.index(1)], mug) < 0.99
    np.testing.assert_allclose(emb[ids.index(3)], text.encode_text(["banana"])[0], atol=1e-5)
    # Without occlusion penalty the same view is clean.
    emb0 = clean_backend().image_encoder.encode_masks(f, masks)
    np.testing.assert_allclose(emb0[ids.index(1)], mug, atol=1e-5)


def test_noise_std_spreads_the_embeddings(frames, text):
    f = frames[3]
    ids, masks = object_masks(f)
    names = text.encode_text([LABELS.name_of(i) for i in ids])
    sims = np.sum(clean_backend(noise_std=0.5).image_encoder.encode_masks(f, masks) * names, axis=1)
    assert np.all(sims < 0.97) and np.all(sims > 0.6)


def test_part_masks_are_named_after_the_part(frames, text):
    f = next(f for f in frames if 16 <= (f.gt_parts == 11).sum() < 0.5 * (f.gt_objects == 1).sum())
    mask = (f.gt_parts == 11)[None]
    _, reports = clean_backend().image_encoder.encode_masks_with_reports(f, mask)
    assert reports[0].kind == "part" and reports[0].name == "handle" and reports[0].object_id == 1
    emb, reports = clean_backend().image_encoder.encode_masks_with_reports(f, (f.gt_objects == 0)[None])
    assert reports[0].kind == "background"
    np.testing.assert_allclose(emb[0], text.encode_text(["background"])[0], atol=1e-5)


# --- tracker --------------------------------------------------------------------------------------------------------


def test_swap_prob_exchanges_two_tracks(frames):
    b = clean_backend(swap_prob=1.0)
    for f in frames[::3]:
        for level, base in (("object", f.gt_objects.astype(np.int64)), ("part", part_level_ids(f))):
            got = b.tracker.track(f, level, np.zeros((0, H, W), bool), np.zeros((0, 384)))
            pairs = {(int(a), int(g)) for a, g in zip(base.ravel(), got.ravel())}
            moved = {(a, g) for a, g in pairs if a != g}
            assert len(moved) == 2 and {(g, a) for a, g in moved} == moved
            assert all(a != 0 for a, _ in moved)


def test_fragment_prob_gives_fresh_ids_for_stretches_of_frames(frames):
    b = clean_backend(fragment_prob=1.0, fragment_length=6)
    seen: dict[int, list[int]] = {}
    for f in frames:
        got = b.tracker.track(f, "object", np.zeros((0, H, W), bool), np.zeros((0, 384)))
        for oid in np.unique(f.gt_objects[f.gt_objects > 0]):
            vals = np.unique(got[f.gt_objects == oid])
            assert vals.size == 1 and vals[0] >= FRESH_TRACK_BASE
            seen.setdefault(int(oid), []).append(int(vals[0]))
    for ids in seen.values():
        runs = 1 + int(np.sum(np.diff(ids) != 0))
        assert 4 <= runs <= 5  # 24 frames in stretches of 6 (at a per-track offset)
    all_ids = [set(v) for v in seen.values()]
    assert all(not (a & c) for i, a in enumerate(all_ids) for c in all_ids[i + 1 :])
    some = clean_backend(fragment_prob=0.3)
    frac = np.mean(
        [
            some.tracker.track(f, "object", np.zeros((0, H, W), bool), np.zeros((0, 384)))[f.gt_objects == 1][0]
            >= FRESH_TRACK_BASE
            for f in frames
        ]
    )
    assert 0.0 < frac < 1.0


def test_track_loss_prob_untracks_everything_at_one():
    f = orbit(2)[1]
    got = clean_backend(track_loss_prob=1.0).tracker.track(f, "part", np.zeros((0, H, W), bool), np.zeros((0, 384)))
    assert not got.any()


def test_boundary_errors_stay_on_boundaries_and_the_vote_fixes_them(frames):
    from scipy import ndimage

    b = clean_backend(boundary_error_prob=1.0)
    for f in frames[::4]:
        base = part_level_ids(f)
        got = b.tracker.track(f, "part", np.zeros((0, H, W), bool), np.zeros((0, 384)))
        edge = np.zeros_like(base, bool)
        for i in np.unique(base):
            m = base == i
            edge |= m & ~ndimage.binary_erosion(m, border_value=1)
        wrong = got != base
        assert wrong.sum() > 0.2 * edge.sum() and not np.any(wrong & ~edge)
        ids = [int(i) for i in np.unique(base) if i and (base == i).sum() >= 30]
        votes = majority_vote_ids(np.stack([base == i for i in ids]), got)
        np.testing.assert_array_equal(votes, ids)


# --- pixel features -------------------------------------------------------------------------------------------------


def test_pixel_features_are_worse_than_clean_but_informative(frames, text):
    names = text.encode_text(NAMES)
    acc = []
    for f in frames[::2]:
        feats = backend().pixel_features.extract(f)
        cells = f.gt_objects[2::4, 2::4]
        pred = np.argmax(feats @ names.T, axis=-1) + 1
        acc.append(np.mean(pred[cells > 0] == cells[cells > 0]))
    assert 0.35 < np.mean(acc) < 0.95  # clean features score 1.0 (test above)
    feats = clean_backend(pixel_blur_sigma=2.0).pixel_features.extract(frames[0])
    sims = np.einsum("hwd,kd->hwk", feats, names).max(axis=-1)
    assert sims.min() < 0.95  # blurred cells mix neighbouring regions


# --- the failure the paper exists for ---------------------------------------------------------------------------------


def test_default_knobs_make_fusion_clearly_better_than_single_views(frames, text):
    """Run proposals -> masks -> embeddings -> tracking -> vote -> fusion over an orbit: the fused embedding of a
    track names its object far more often than the single-view embeddings do."""
    names = text.encode_text(NAMES)
    for seed in (0, 1):
        # The synthetic objects fill much of these 64x64 views: keep the large-region rule out of this test.
        b = backend(seed=seed, large_region_fraction=1.0)
        table, votes = FusedTable(), []
        for f in frames:
            masks = b.masks.segment(f, b.proposer.propose(f, "object"))
            masks = masks[masks.reshape(len(masks), -1).sum(axis=1) >= 16]
            emb, reports = b.image_encoder.encode_masks_with_reports(f, masks)
            tids = majority_vote_ids(masks, b.tracker.track(f, "object", masks, emb))
            table.add("object", tids, emb)
            votes += [(r.object_id, int(np.argmax(names @ e)) + 1, t) for e, r, t in zip(emb, reports, tids)]
        fused = dict(zip(*[x.tolist() if i == 0 else list(x) for i, x in enumerate(table.table("object"))]))
        single = np.mean([gt == pred for gt, pred, _ in votes])
        after = np.mean([gt == int(np.argmax(names @ fused[t])) + 1 for gt, _, t in votes if t in fused])
        assert single < 0.75 and after > single + 0.2, (seed, single, after)


def test_large_regions_are_recognised_cleanly(frames):
    """A mask that fills at least large_region_fraction of the view is recognised at full quality; with the rule
    off the same masks degrade (viewing angle, occlusion)."""
    on = backend(large_region_fraction=0.0)
    off = backend(large_region_fraction=1.0)
    worse = 0
    for f in frames:
        masks = on.masks.segment(f, on.proposer.propose(f, "object"))
        masks = masks[masks.reshape(len(masks), -1).sum(axis=1) >= 16]
        if not len(masks):
            continue
        _, rep_on = on.image_encoder.encode_masks_with_reports(f, masks)
        _, rep_off = off.image_encoder.encode_masks_with_reports(f, masks)
        assert all(r.quality == 1.0 for r in rep_on if r.object_id and not r.mixed_share)  # a mixed crop is not clean
        worse += sum(r.quality < 1.0 for r in rep_off if r.object_id)
    assert worse > 0
