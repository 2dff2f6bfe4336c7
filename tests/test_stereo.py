"""Dense depth from posed stereo pairs (opennerf_core.sfm.stereo) against the renderer's exact depth."""

from __future__ import annotations

import numpy as np
import pytest

from opennerf_core.scenes import build_scene, intrinsics, look_at, render_view
from opennerf_core.sfm.stereo import (
    StereoOptions,
    choose_partners,
    depth_range,
    pair_depth,
    stereo_depth_maps,
    with_stereo_depth,
)

W, H = 320, 240
TARGET = np.array([0.0, 0.0, 0.8])  # the demo table's top
EYE = np.array([2.0, -1.2, 1.6])


@pytest.fixture(scope="module")
def views():
    scene, K = build_scene(0), intrinsics(W, H, 60.0)
    pose = look_at(EYE, TARGET)
    right, down, forward = pose[:3, 0], pose[:3, 1], pose[:3, 2]
    eyes = {"ref": EYE, "right": EYE + 0.25 * right, "left": EYE - 0.25 * right, "up": EYE - 0.25 * down,
            "forward": EYE + 0.3 * forward}
    out = {}
    for name, eye in eyes.items():
        p = look_at(eye, TARGET)
        out[name] = (render_view(scene, K, p, W, H), K, p)
    return out


def depth_error(depth: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """(share of the pixels with a true depth that got one, median relative error, share more than 5 % off)."""
    has = truth > 0
    ok = np.isfinite(depth) & has
    rel = np.abs(depth[ok] - truth[ok]) / truth[ok]
    return float(ok.sum() / has.sum()), float(np.median(rel)), float((rel > 0.05).mean())


def on_background(depth: np.ndarray, truth: np.ndarray) -> float:
    """Share of the depths given where there is no surface (the renderer's sky, depth 0)."""
    given = np.isfinite(depth)
    return float((given & ~(truth > 0)).sum() / max(1, given.sum()))


@pytest.mark.parametrize("partner", ["right", "left", "up"])
def test_a_pair_gives_the_rendered_depth_whichever_side_the_partner_is_on(views, partner):
    # Right: SGBM's own orientation; left: the pair mirrored; up: a vertical baseline, transposed.
    (ref, K, pose), (other, _, other_pose) = views["ref"], views[partner]
    truth = ref.depth
    near_far = (0.8 * truth[truth > 0].min(), 1.25 * truth.max())
    depth = pair_depth(ref.rgb, K, pose, other.rgb, K, other_pose, near_far, StereoOptions())
    coverage, median, wrong = depth_error(depth, truth)
    assert coverage > 0.4
    assert median < 0.015
    assert wrong < 0.2  # occlusion borders and textureless patches; two partners that agree remove most


def test_two_partners_that_agree_leave_few_wrong_depths(views):
    names = ["ref", "right", "left", "up"]
    images = [views[n][0].rgb for n in names]
    Ks = np.stack([views[n][1] for n in names])
    poses = np.stack([views[n][2] for n in names])
    truth = views["ref"][0].depth
    ranges = [(0.8 * truth[truth > 0].min(), 1.25 * truth.max())] * len(names)
    (depth, weight), *_ = stereo_depth_maps(images, Ks, poses, ranges)
    coverage, median, wrong = depth_error(depth, truth)
    assert coverage > 0.08 and median < 0.01 and wrong < 0.03  # one pair alone: 13-18 % more than 5 % off
    assert on_background(depth, truth) < 0.01  # a flat sky matches anywhere; outlines fatten over it
    assert set(np.unique(weight)) <= {0.0, StereoOptions().weight}
    assert np.all(np.isfinite(depth) == (weight > 0))


def test_partners_are_sideways_within_the_baseline_bounds(views):
    names = ["ref", "right", "left", "up", "forward"]
    poses = np.stack([views[n][2] for n in names])
    z = float(np.linalg.norm(EYE - TARGET))
    partners = choose_partners(poses, [z] * len(names), StereoOptions(), count=2)
    assert set(partners[0]) == {1, 2}  # one on either side; never the view ahead along its axis (index 4)
    assert 4 not in partners[0]
    assert choose_partners(poses, [np.nan] * len(names), StereoOptions())[0] == []  # no depth scale: no pair
    far = choose_partners(poses, [100 * z] * len(names), StereoOptions())  # baselines too short at that depth
    assert far[0] == []


def test_triangulated_points_keep_their_pixels_and_stereo_fills_between(views):
    names = ["ref", "right", "left"]
    images = [views[n][0].rgb for n in names]
    Ks = np.stack([views[n][1] for n in names])
    poses = np.stack([views[n][2] for n in names])
    rng = np.random.default_rng(0)
    sparse = []
    for n in names:
        truth = views[n][0].depth
        d, w = np.full((H, W), np.nan, np.float32), np.zeros((H, W), np.float32)
        ys, xs = np.nonzero(truth > 0)
        pick = rng.choice(len(ys), 200, replace=False)
        d[ys[pick], xs[pick]], w[ys[pick], xs[pick]] = truth[ys[pick], xs[pick]], 0.9
        sparse.append((d, w))
    (depth, weight), *_ = with_stereo_depth(sparse, images, Ks, poses)
    kept = np.isfinite(sparse[0][0])
    np.testing.assert_array_equal(depth[kept], sparse[0][0][kept])
    assert np.all(weight[kept] == 0.9)
    filled = np.isfinite(depth) & ~kept
    assert filled.sum() > 20 * kept.sum()
    assert np.all(weight[filled] == StereoOptions().weight)


@pytest.mark.parametrize("stereo", [True, False])
def test_keyframes_without_depth_get_stereo_targets_between_their_triangulated_points(stereo):
    import dataclasses

    from opennerf_core.engine import Engine
    from opennerf_core.scenes import SceneConfig, generate_frames
    from tests.conftest import make_fast_backend
    from tests.test_engine import engine_config

    frames, labels = generate_frames(SceneConfig(num_frames=48, width=200, height=150))
    frames = list(frames)[:8]  # 7.5 degrees apart around the table
    engine = Engine(engine_config(stereo_depth=stereo), backend=make_fast_backend(labels))
    engine.set_labels(labels)
    for f in frames:
        engine.add_keyframe(dataclasses.replace(f, depth=None))
    assert engine.triangulate_keyframes(window=0) == len(frames)
    slots = engine.store.stacked()
    depth, weight = slots["depth"].numpy(), slots["depth_weight"].numpy()
    truth = np.stack([f.depth for f in frames])
    has = np.isfinite(depth)
    stereo_pixels = has & (weight == StereoOptions().weight)
    assert (stereo_pixels.sum() > 10 * (has & ~stereo_pixels).sum()) == stereo
    if stereo:
        ok = stereo_pixels & (truth > 0)
        rel = np.abs(depth[ok] - truth[ok]) / truth[ok]
        assert ok.sum() > 0.05 * (truth > 0).sum()  # thousands of pixels a view, where SfM gives a few hundred
        assert np.median(rel) < 0.02 and (rel > 0.05).mean() < 0.1
        assert on_background(np.where(stereo_pixels, depth, np.nan), truth) < 0.01
    # Eight views 7.5 degrees apart see too little of the floor to trust a plane there (its few targets spread over
    # about one camera distance): no bounding plane, no plane depth.
    assert engine.bounding_planes is None or len(engine.bounding_planes) == 0
    assert not slots["depth_plane"].any()
    engine.train(2)  # a field without depth: its rays with targets get the free-space loss
    assert engine.trainer.last_losses["free_space"] > 0.0  # a new field has density in front of the targets


def test_real_frames_without_two_partners_get_no_stereo_depth():
    """3DMatch's five real frames (poses of a reconstruction): three are 1.5-3 cm apart at 3 m (disparities of a
    few pixels, below what their poses hold), the other two 1.1-1.4 m and 15-44 degrees from everything. No view
    has two partners, so none gets stereo depth; a lone pair of them matched mostly garbage (median error > 80 %)."""
    from ros2_opennerf.sources import open_folder
    from tests.helpers_bags import REAL_DATA

    frames = open_folder(REAL_DATA / "nvblox-3dmatch/seq-01").frames
    sparse = []
    for f in frames:
        d = np.full(f.depth.shape, np.nan, np.float32)
        d[::40, ::40] = np.where(f.depth[::40, ::40] > 0, f.depth[::40, ::40], np.nan)  # a sparse grid of the sensor's
        sparse.append((d, np.where(np.isfinite(d), 0.9, 0.0).astype(np.float32)))
    out = with_stereo_depth(sparse, [f.rgb for f in frames], np.stack([f.K for f in frames]),
                            np.stack([f.pose_c2w for f in frames]))
    for (d, w), (d0, w0) in zip(out, sparse):
        np.testing.assert_array_equal(d, d0)
        np.testing.assert_array_equal(w, w0)

    i, j = 3, 4  # frames 116 and 422, the one pair the baseline bounds allow
    truth = frames[i].depth
    near_far = depth_range(np.where(truth > 0, truth, np.nan))
    depth = pair_depth(frames[i].rgb, frames[i].K, frames[i].pose_c2w, frames[j].rgb, frames[j].K,
                       frames[j].pose_c2w, near_far, StereoOptions())
    assert depth_error(depth, truth)[1] > 0.5


@pytest.mark.parametrize("mode", ["triangulate", "no triangulation", "nothing to triangulate"])
def test_keyframes_without_depth_allocate_around_their_targets_not_their_frustum(mode):
    """A keyframe without depth that arrives after the field exists only stamps the blocks in its view; its own
    blocks come with its triangulated and stereo targets, so the space it looked through stays unallocated. Without
    triangulation it allocates its view frustum on arrival, as before, and so does one whose triangulation gives it
    nothing (flat images), once it has run."""
    import dataclasses

    from opennerf_core.engine import Engine
    from opennerf_core.scenes import SceneConfig, generate_frames
    from tests.conftest import make_fast_backend
    from tests.test_engine import engine_config

    frames, labels = generate_frames(SceneConfig(num_frames=48, width=200, height=150))
    frames = list(frames)[:8]  # 7.5 degrees apart around the table

    def far(f, i):  # the same views 6 m along x: a region the first bound does not hold
        pose = f.pose_c2w.copy()
        pose[0, 3] += 6.0
        rgb = np.full_like(f.rgb, 128) if mode == "nothing to triangulate" else f.rgb
        return dataclasses.replace(f, pose_c2w=pose, index=100 + i, depth=None, rgb=rgb)

    def engine_with_field(tri: bool) -> Engine:
        engine = Engine(engine_config(triangulate=tri), backend=make_fast_backend(labels))
        engine.set_labels(labels)
        for f in frames[:3]:
            engine.add_keyframe(f)
        engine.train(1)
        return engine

    engine = engine_with_field(mode != "no triangulation")
    blocks = engine.model.blocks.num_blocks
    for i, f in enumerate(frames):
        engine.add_keyframe(far(f, i))
    arrived = engine.model.blocks.num_blocks - blocks
    if mode == "no triangulation":
        assert arrived > 0 and engine.triangulate_keyframes(window=0) == 0
        return
    assert arrived == 0
    got = engine.triangulate_keyframes(window=0)
    assert not engine._deferred
    grown = engine.model.blocks.num_blocks - blocks
    frustum = engine_with_field(False)
    for i, f in enumerate(frames):
        frustum.add_keyframe(far(f, i))
    if mode == "nothing to triangulate":
        assert got == 0 and grown == frustum.model.blocks.num_blocks - blocks
        return
    assert got == len(frames)
    parts = [engine._target_points(i) for i in range(3, len(engine.store))]
    tri = np.concatenate([p[0] for p in parts if p[0] is not None])
    stereo = np.concatenate([p[1] for p in parts if p[1] is not None])
    assert len(stereo) > len(tri) > 0  # stereo fills in where triangulation has no point
    block_map = engine.model.blocks
    for targets in (tri, stereo):  # every target of the far keyframes lies in an allocated block
        assert bool((block_map.lookup(block_map.block_coords_of(targets)) >= 0).all())
    assert 0 < grown < 0.5 * (frustum.model.blocks.num_blocks - blocks)
