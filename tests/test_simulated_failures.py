"""The simulated backend fails as the real models fail: the modality gap, SAM's mask failures (leaks, merges, holes,
boundary noise, masks of shadows and texture), distractors drawn by text similarity; and docs/SIMULATOR.md lists
every knob with its default."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, make_fast_backend
from scipy import ndimage

from opennerf_core.backends.minilm import shared_minilm_encoder
from opennerf_core.backends.simulated import SimulatedConfig, make_simulated_backend
from opennerf_core.backends.simulated.world import SimWorld
from opennerf_core.scenes import SceneConfig, generate_frames
from opennerf_core.vocabulary import FOUND_VOCABULARY


@pytest.fixture(scope="module")
def scene():
    """8 frames, 120x90, of the demo table (11 objects, many of them touching the table top) and its labels."""
    frames, labels = generate_frames(SceneConfig(num_frames=8, width=120, height=90))
    return list(frames), labels


def object_boxes(frame, min_pixels=16):
    """(object ids, [K, 4] tight boxes) of the objects with at least ``min_pixels`` visible pixels."""
    ids, boxes = [], []
    for oid in np.unique(frame.gt_objects[frame.gt_objects > 0]).tolist():
        ys, xs = np.nonzero(frame.gt_objects == oid)
        if ys.size >= min_pixels:
            ids.append(oid)
            boxes.append((xs.min(), ys.min(), xs.max() + 1, ys.max() + 1))
    return ids, np.asarray(boxes, np.float32)


def masks_of(backend, frame):
    ids, boxes = object_boxes(frame)
    return ids, backend.masks.segment(frame, boxes)


def touching_ids(frame, oid):
    region = frame.gt_objects == oid
    ring = ndimage.binary_dilation(region) & ~region
    return set(np.unique(frame.gt_objects[ring]).tolist()) - {0}


def cosines(a, b):
    return np.asarray(a, np.float64) @ np.asarray(b, np.float64).T


# --- modality gap ---------------------------------------------------------------------------------------------------


def test_modality_gap_puts_image_embeddings_at_clips_cosine(scene):
    frames, labels = scene
    text = shared_minilm_encoder()
    f = frames[1]
    ids, boxes = object_boxes(f)
    masks = np.stack([f.gt_objects == i for i in ids])
    names = text.encode_text([labels.name_of(i) for i in ids])
    off_diagonal = ~np.eye(len(ids), dtype=bool)
    for noise_std in (0.0, 0.15):
        b = make_simulated_backend(SimulatedConfig.clean(modality_gap_cosine=0.3, noise_std=noise_std), labels=labels)
        c = cosines(b.image_encoder.encode_masks(f, masks), names)
        assert np.all((np.diag(c) > 0.25) & (np.diag(c) < 0.35)), np.diag(c)
        assert c[off_diagonal].mean() < np.diag(c).mean() - 0.1  # other names: lower on average
        assert c[off_diagonal].max() < 0.3 and c[off_diagonal].min() > -0.1  # ... but on the same scale
    # Every image embedding shares the offset: crops of different objects look alike, as in CLIP's cone.
    clean = make_simulated_backend(SimulatedConfig.clean(modality_gap_cosine=0.3), labels=labels)
    e = clean.image_encoder.encode_masks(f, masks)
    assert cosines(e, e)[off_diagonal].min() > 0.85
    # The ranking of texts is kept: no name of the found vocabulary describes a clean crop better than its own name
    # (the found decision is a rank against this vocabulary).
    vocab = text.encode_text(list(FOUND_VOCABULARY))
    assert np.all(cosines(e, vocab).max(axis=1) <= np.sum(e * names, axis=1) + 1e-6)
    # The pixel features (LSeg-like) are image-side too: each cell at 0.3 from the name of the object under it.
    feats = clean.pixel_features.extract(f)
    s = clean.pixel_features.grid_shape(f.height, f.width)
    rows = np.minimum(np.arange(s[0]) * 4 + 2, f.height - 1)
    cols = np.minimum(np.arange(s[1]) * 4 + 2, f.width - 1)
    cells = f.gt_objects[np.ix_(rows, cols)]
    on = np.isin(cells, ids)
    own = names[[ids.index(i) for i in cells[on]]]
    np.testing.assert_allclose(np.sum(feats[on] * own, axis=1), 0.3, atol=1e-4)
    # Off: a clean crop is its name's text embedding.
    off = make_simulated_backend(SimulatedConfig.clean(modality_gap_cosine=0.0), labels=labels)
    np.testing.assert_allclose(np.diag(cosines(off.image_encoder.encode_masks(f, masks), names)), 1.0, atol=1e-5)


def test_modality_gap_is_on_by_default_and_off_in_clean():
    assert SimulatedConfig().modality_gap_cosine == pytest.approx(0.3)
    clean = SimulatedConfig.clean()
    assert clean.modality_gap_cosine == 0.0
    for name in ("mask_merge_prob", "mask_leak_prob", "mask_hole_prob", "shadow_prob", "texture_patch_prob"):
        assert getattr(SimulatedConfig(), name) > 0, name
        assert getattr(clean, name) == 0.0, name


# --- mask failures, one at a time ---------------------------------------------------------------------------------


def test_clean_masks_of_the_generated_scene_are_the_annotation(scene):
    frames, labels = scene
    b = make_fast_backend(labels, clean=True)
    for f in frames[:4]:
        ids, boxes = object_boxes(f)
        assert len(b.proposer.propose(f, "object")) == len(ids)  # no spurious proposal
        np.testing.assert_array_equal(b.masks.segment(f, boxes), np.stack([f.gt_objects == i for i in ids]))


def test_a_leak_covers_pixels_of_a_touching_object_of_similar_colour(scene):
    frames, labels = scene
    leaks = 0
    for f in frames[:4]:
        ids, masks = masks_of(make_fast_backend(labels, clean=True, mask_leak_prob=1.0), f)
        for oid, m in zip(ids, masks):
            region = f.gt_objects == oid
            assert np.all(m[region])  # a leak only adds
            into = set(np.unique(f.gt_objects[m & ~region]).tolist())
            if into:
                assert len(into) == 1 and into <= touching_ids(f, oid)
                (nb,) = into
                mean = [f.rgb[f.gt_objects == i].reshape(-1, 3).mean(axis=0) for i in (oid, nb)]
                assert np.linalg.norm(mean[0] - mean[1]) <= SimulatedConfig().mask_leak_max_colour_distance
                assert (m & (f.gt_objects == nb)).sum() < (f.gt_objects == nb).sum() or nb != 1  # not the whole
                leaks += 1
        # Regions of no similar colour never leak; any colour does at a large enough distance.
        _, none = masks_of(make_fast_backend(labels, clean=True, mask_leak_prob=1.0,
                                             mask_leak_max_colour_distance=0.0), f)  # fmt: skip
        np.testing.assert_array_equal(none, np.stack([f.gt_objects == i for i in ids]))
    assert leaks >= 3


def test_a_merge_covers_two_touching_objects(scene):
    frames, labels = scene
    merges = 0
    for f in frames[:4]:
        ids, masks = masks_of(make_fast_backend(labels, clean=True, mask_merge_prob=1.0), f)
        for oid, m in zip(ids, masks):
            covered = [i for i in np.unique(f.gt_objects[m]).tolist() if i]
            if len(covered) == 2:
                other = covered[0] if covered[1] == oid else covered[1]
                assert other in touching_ids(f, oid)
                np.testing.assert_array_equal(m, (f.gt_objects == oid) | (f.gt_objects == other))
                merges += 1
            else:
                assert covered == [oid]
    assert merges >= 5


def test_a_hole_leaves_an_interior_pixel_uncovered(scene):
    frames, labels = scene
    holes = 0
    for f in frames[:4]:
        ids, masks = masks_of(make_fast_backend(labels, clean=True, mask_hole_prob=1.0), f)
        for oid, m in zip(ids, masks):
            region = f.gt_objects == oid
            assert not np.any(m & ~region)  # a hole only removes
            holes += int(np.any(ndimage.binary_fill_holes(m) & ~m & region))
    assert holes >= 4  # the larger objects (table, floor, book); small ones have no room for a hole


def test_boundary_noise_moves_the_boundary_by_several_pixels(scene):
    frames, labels = scene
    moves = []
    for f in frames[:4]:
        ids, masks = masks_of(make_fast_backend(labels, clean=True, boundary_noise_prob=1.0, boundary_noise_px=4), f)
        for oid, m in zip(ids, masks):
            region = f.gt_objects == oid
            dist = np.where(region, ndimage.distance_transform_edt(region),
                            ndimage.distance_transform_edt(~region))  # fmt: skip
            changed = m ^ region
            if changed.any():
                moves.append(dist[changed].max())
    moves = np.array(moves)
    assert len(moves) >= 10 and moves.max() <= 4.0 + 1e-9
    assert np.mean(moves > 1.5) > 0.5  # most masks move by more than a pixel somewhere
    assert SimulatedConfig().boundary_noise_px >= 3


@pytest.mark.parametrize("knob", ["shadow_prob", "texture_patch_prob"])
def test_shadow_and_texture_masks_cover_no_object(scene, knob):
    frames, labels = scene
    b = make_fast_backend(labels, clean=True, **{knob: 1.0})
    text = b.text_encoder
    names = text.encode_text([labels.name_of(i) for i in sorted(labels.objects)])
    background = text.encode_text(["background"])[0]
    seen = 0
    for f in frames[:4]:
        for level in ("object", "part"):
            n_real = len(make_fast_backend(labels, clean=True).proposer.propose(f, level))
            boxes = b.proposer.propose(f, level)
            extra = b.masks.segment(f, boxes[n_real:])
            emb, reports = b.image_encoder.encode_masks_with_reports(f, extra)
            for m, e, r in zip(extra, emb, reports):
                assert m.sum() >= 16
                for oid in np.unique(f.gt_objects).tolist():
                    if oid:
                        assert (m & (f.gt_objects == oid)).sum() < 0.3 * (f.gt_objects == oid).sum()
                assert r.kind == "spurious" and r.object_id == 0
                assert e @ background > np.max(names @ e) + 0.2  # a meaningless crop: background-ish
                seen += 1
    assert seen >= 4


def test_raising_a_failure_probability_only_adds_failures(scene):
    frames, labels = scene
    for knob in ("mask_hole_prob", "mask_leak_prob", "mask_merge_prob", "boundary_noise_prob"):
        changed = {}
        for p in (0.3, 0.7):
            b = make_fast_backend(labels, clean=True, **{knob: p})
            changed[p] = {}
            for f in frames[:4]:
                ids, masks = masks_of(b, f)
                for oid, m in zip(ids, masks):
                    if not np.array_equal(m, f.gt_objects == oid):
                        changed[p][(f.index, oid)] = m
        assert len(changed[0.3]) < len(changed[0.7]), knob
        for key, m in changed[0.3].items():
            np.testing.assert_array_equal(changed[0.7][key], m)


# --- distractors by text similarity -------------------------------------------------------------------------------


def test_a_similar_name_is_the_distractor_more_often_than_a_dissimilar_one(scene):
    text = shared_minilm_encoder()
    world = SimWorld(SimulatedConfig(), text)
    pool = ["coffee cup", "giraffe", "thing"]
    picks = [world.pick_similar("mug", pool, u) for u in np.random.default_rng(0).random(2000)]
    share = {p: picks.count(p) / len(picks) for p in pool}
    assert share["coffee cup"] > 2 * share["giraffe"] and share["giraffe"] > 0
    uniform = SimWorld(SimulatedConfig(distractor_temperature=0.0), text)
    picks = [uniform.pick_similar("mug", pool, u) for u in np.random.default_rng(0).random(2000)]
    assert abs(picks.count("coffee cup") - picks.count("giraffe")) < 150
    # Through the encoder: a mug seen from its poor side drifts to "coffee cup" far more often than to "giraffe".
    frames, labels = scene
    counts = {"coffee cup": 0, "giraffe": 0}
    for seed in range(6):
        config = SimulatedConfig.clean(
            seed=seed, angle_penalty=0.9, neighbour_candidates=0, occluder_distractor_prob=0.0,
            generic_phrases=("coffee cup", "giraffe"),
        )
        b = make_simulated_backend(config, labels=labels)
        for f in frames:
            ids, boxes = object_boxes(f)
            for r in b.image_encoder.explain(f, np.stack([f.gt_objects == i for i in ids])):
                if r.name == "mug":
                    counts[r.distractor] += 1
    assert counts["coffee cup"] > 3 * counts["giraffe"], counts


# --- the one place that lists the knobs ---------------------------------------------------------------------------


def test_every_knob_is_documented_with_its_default():
    doc = (Path(REPO) / "docs" / "SIMULATOR.md").read_text()
    missing = [
        f.name for f in dataclasses.fields(SimulatedConfig) if f"| `{f.name}` | `{f.default!r}` |" not in doc
    ]
    assert not missing, f"docs/SIMULATOR.md lacks (or has another default for) {missing}"
