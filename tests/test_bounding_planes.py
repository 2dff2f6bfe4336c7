"""Bounding planes (opennerf_core.sfm.bounding_planes): found, the depth they give masks, and the embedding that rays
past the field take from them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opennerf_core.sfm.bounding_planes import distance_to_planes, fit_bounding_planes, plane_extents, rays_to_planes


def table_scene(rng: np.random.Generator, floor_share: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Depth targets as a demo without depth has them: most on a table top (z = 0.76) and its objects, a few on
    the floor (z = 0, noisy by 2 cm), some wrong matches anywhere, below the floor too; cameras on a ring above."""
    n = 20000
    floor = np.c_[rng.uniform(-3.0, 3.0, (int(floor_share * n), 2)), rng.normal(0.0, 0.02, int(floor_share * n))]
    top = np.c_[rng.uniform(-0.6, 0.6, (n // 2, 2)), rng.normal(0.76, 0.005, n // 2)]
    objects = np.c_[rng.uniform(-0.4, 0.4, (n // 3, 2)), rng.uniform(0.76, 1.0, n // 3)]
    wrong = rng.uniform([-3, -3, -0.5], [3, 3, 1.5], (n // 200, 3))
    angle = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    cams = np.c_[2.0 * np.cos(angle), 2.0 * np.sin(angle), rng.uniform(1.05, 1.6, 40)]
    return np.concatenate([floor, top, objects, wrong]), cams


def test_the_floor_bounds_a_table_scene_and_the_table_top_does_not():
    pts, cams = table_scene(np.random.default_rng(0))
    planes = fit_bounding_planes(pts, cams)
    assert planes.shape == (1, 4)  # the table top has the floor beyond it; the ring of cameras has no wall
    n, d = planes[0, :3], planes[0, 3]
    assert n[2] > np.cos(np.radians(1.0)) and abs(d) < 0.01  # z = 0 within a centimetre, within a degree
    assert np.all(cams @ n + d > 0)


def test_a_room_is_bounded_by_its_floor_walls_and_ceiling_and_cameras_on_both_sides_bound_nothing():
    rng = np.random.default_rng(1)
    lo, hi = np.array([0.0, -2.0, 0.0]), np.array([6.0, 2.0, 2.8])
    faces = []
    for axis in range(3):
        for side in (lo, hi):
            p = rng.uniform(lo, hi, (1500, 3))
            p[:, axis] = side[axis] + rng.normal(0, 0.01, 1500)
            faces.append(p)
    clutter = rng.uniform([1, -1, 0], [5, 1, 1], (6000, 3))
    cams = rng.uniform([0.5, -1.5, 0.8], [5.5, 1.5, 1.6], (30, 3))
    planes = fit_bounding_planes(np.concatenate([*faces, clutter]), cams)
    assert len(planes) == 6
    normals = np.round(planes[:, :3]).astype(int)
    assert {tuple(v) for v in normals} == {(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)}
    # A wall with cameras on both sides of it bounds no ray.
    cams_through = np.concatenate([cams, [[6.5, 0.0, 1.2]]])
    walls = fit_bounding_planes(np.concatenate([*faces, clutter]), cams_through)
    assert not any(np.allclose(p[:3], [-1, 0, 0], atol=0.1) for p in walls)
    assert fit_bounding_planes(np.zeros((5, 3)), cams).shape == (0, 4)  # too few points: none, no error


def test_distance_to_planes_is_the_nearest_plane_ahead_and_inf_for_none():
    planes = torch.tensor([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 1.0]])  # z = 0 (up), x = -1 (facing +x)
    o = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    s = 2**-0.5
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [-s, 0.0, -s]])
    t = distance_to_planes(o, d, planes)
    torch.testing.assert_close(t[0], torch.tensor(1.0))
    assert torch.isinf(t[1])  # heading up, away from the floor
    torch.testing.assert_close(t[2], torch.tensor(2**0.5))  # the floor and the wall meet where this ray goes
    assert torch.isinf(distance_to_planes(o, d, torch.zeros(0, 4))).all()


def floor_view():
    """A camera 1.5 m above the floor z = 0 looking down at 45 degrees; a box (mask 2) stands in the middle of the
    image, the rest of the floor is mask 1. Returns (K, c2w, rows, true z-depth of the floor per pixel, W, H)."""
    from opennerf_core.geometry import image_rays
    from opennerf_core.scenes import intrinsics, look_at

    W, H = 80, 60
    K, c2w = intrinsics(W, H, 60.0), look_at(np.array([0.0, -1.5, 1.5]), np.array([0.0, 0.0, 0.0]))
    o, d, cos = image_rays(K, c2w, W, H)
    z_floor = (distance_to_planes(o.double(), d.double(), torch.tensor([[0.0, 0, 1, 0]], dtype=torch.float64))
               * cos.double()).numpy().reshape(H, W)
    rows = np.where(np.isfinite(z_floor), 1, 0).astype(np.int32)
    rows[25:40, 30:50] = 2
    return K, c2w, rows, z_floor, W, H


def test_a_plane_counts_only_as_far_as_it_was_seen():
    """The floor's extent is the convex hull of the points on it: a ray that meets the plane inside it heads for
    the floor, one that meets the plane beyond it (past the floor's edge, below the horizon) heads for nothing."""
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-1, 1, (400, 2)), np.zeros(400)]
    above = np.c_[rng.uniform(-0.3, 0.3, (200, 2)), rng.uniform(0.2, 0.6, 200)]  # an object: not on the plane
    cams = np.array([[0.0, -2.0, 1.0], [2.0, 0.0, 1.0]])
    planes = np.array([[0.0, 0.0, 1.0, 0.0]])
    ext = plane_extents(np.r_[floor, above], planes, cams)
    assert ext.shape[0] == 1 and ext.shape[2] == 3
    o = torch.tensor([[0.0, -2.0, 1.0]] * 3, dtype=torch.float64)
    targets = torch.tensor([[0.5, 0.5, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 2.0]], dtype=torch.float64)  # in, beyond, up
    d = torch.nn.functional.normalize(targets - o, dim=1)
    t, index = rays_to_planes(o, d, torch.as_tensor(planes), torch.as_tensor(ext))
    assert index.tolist() == [0, -1, -1]
    np.testing.assert_allclose(t[0].item(), torch.linalg.norm(targets[0] - o[0]).item(), rtol=1e-9)
    assert rays_to_planes(o, d, torch.as_tensor(planes))[1].tolist() == [0, 0, -1]  # the unbounded plane
    # Too few points on a plane: it is seen nowhere.
    assert (rays_to_planes(o, d, torch.as_tensor(planes),
                           torch.as_tensor(plane_extents(above, planes, cams)))[1] == -1).all()


def test_a_mask_whose_targets_lie_on_the_floor_takes_the_floors_depth_and_an_object_standing_on_it_does_not():
    from opennerf_core.sfm.bounding_planes import plane_depth_targets

    K, c2w, rows, z_floor, W, H = floor_view()
    rng = np.random.default_rng(0)
    depth = np.full((H, W), np.nan, np.float32)
    on_floor = np.flatnonzero((rows == 1).reshape(-1))
    picked = rng.choice(on_floor, 40, replace=False)
    depth.reshape(-1)[picked] = z_floor.reshape(-1)[picked] * rng.normal(1.0, 0.01, 40)  # good floor targets
    depth.reshape(-1)[picked[:12]] *= 0.8  # and 30 % matched wrong, in front (a periodic floor's)
    depth[25:40, 30:50][::3, ::3] = 0.8 * z_floor[25:40, 30:50][::3, ::3]  # the box's targets, well in front
    planes = np.array([[0.0, 0.0, 1.0, 0.0]])
    out = plane_depth_targets(depth, rows, K, c2w, planes, max_depth=10.0)
    filled = np.isfinite(out)
    np.testing.assert_allclose(out[filled], z_floor[filled], rtol=1e-5)
    assert filled.sum() > 0.6 * ((rows == 1) & ~np.isfinite(depth)).sum()
    assert not np.isfinite(out[rows == 2]).any()  # the box keeps its own geometry
    ring = np.zeros_like(filled)
    ring[24:41, 29:51] = True
    ring[25:40, 30:50] = False
    ring[[24, 24, 40, 40], [29, 50, 29, 50]] = False  # the diagonal corners (the 3x3 ellipse is a cross)
    assert not (filled & ring).any()  # and the floor's pixels next to it none (a mask's outline is noisy)
    assert not np.isfinite(out[np.isfinite(depth)]).any()  # measured targets stay as they are
    merged = np.where(rows == 2, 1, rows)  # the 2D stage merged the box into the floor's mask: its targets say so
    assert not np.isfinite(plane_depth_targets(depth, merged, K, c2w, planes, 10.0)[27:38, 32:48]).any()
    near = plane_depth_targets(depth, rows, K, c2w, planes, max_depth=2.0)
    assert np.isfinite(near).any() and np.nanmax(near) <= 2.0  # no plane depth beyond the map's depth range
    assert not np.isfinite(plane_depth_targets(depth, rows, K, c2w, planes[:0], 10.0)).any()


def test_the_store_replaces_plane_targets_and_never_overwrites_a_measured_one():
    from opennerf_core.knowledge import KeyframeKnowledge
    from opennerf_core.ray_store import Keyframe, RayStore
    from opennerf_core.types import Frame

    H, W = 4, 5
    frame = Frame(index=0, stamp_ns=0, rgb=np.zeros((H, W, 3), np.uint8), K=np.eye(3), pose_c2w=np.eye(4))
    kn = KeyframeKnowledge(frame_index=0, rows={"object": np.zeros((H, W), np.int32)},
                           background=np.zeros((2, 2, 4), np.float32))
    store = RayStore(("object",), torch.device("cpu"))
    store.add(Keyframe(frame, kn))
    measured = np.full((H, W), np.nan, np.float32)
    measured[0, 0] = 1.0
    store.set_sparse_depth(0, measured, np.where(np.isfinite(measured), 0.9, 0.0).astype(np.float32))
    first = np.full((H, W), 2.0, np.float32)
    assert store.set_plane_depth(0, first, 0.5) == H * W - 1
    second = np.full((H, W), np.nan, np.float32)
    second[1, 1] = 3.0
    assert store.set_plane_depth(0, second, 0.5) == 1  # the first plane targets are gone
    data = store.stacked()
    depth, weight = data["depth"][0].numpy(), data["depth_weight"][0].numpy()
    assert depth[0, 0] == 1.0 and weight[0, 0] == np.float32(0.9)
    assert depth[1, 1] == 3.0 and weight[1, 1] == 0.5 and bool(data["depth_dense"][0, 1, 1])
    assert np.isfinite(depth).sum() == 2 and int(data["depth_plane"][0].sum()) == 1
    store.set_sparse_depth(0, measured, np.where(np.isfinite(measured), 0.9, 0.0).astype(np.float32))
    assert int(store.stacked()["depth_plane"][0].sum()) == 0  # new measurements clear the plane flags


@pytest.fixture(scope="module")
def demo_engine_without_depth():
    """The demo's orbit in 24 views without depth, triangulated (its bounding planes found)."""
    import dataclasses

    from conftest import make_fast_backend
    from test_engine import engine_config

    from opennerf_core.engine import Engine
    from opennerf_core.scenes import SceneConfig, generate_frames

    frames, labels = generate_frames(SceneConfig(num_frames=24, width=200, height=150))
    frames = list(frames)
    # One COLMAP thread: the same points every run (with all cores the plane tilted by up to 2 degrees in 1 of ~8)
    engine = Engine(engine_config(triangulate_threads=1), backend=make_fast_backend(labels))
    engine.set_labels(labels)
    for f in frames:
        engine.add_keyframe(dataclasses.replace(f, depth=None))
    engine.triangulate_keyframes(window=0)
    return engine, frames, labels


def test_an_engine_without_depth_finds_the_demo_floor_and_gives_its_masks_the_floors_depth(demo_engine_without_depth):
    """The demo's orbit in 24 views without depth: triangulation and stereo give the floor a few targets, enough for
    its plane; the floor's masks then take the plane's depth, and nothing else does."""
    engine, frames, labels = demo_engine_without_depth
    planes = engine.bounding_planes.numpy()
    # z = 0, within 2 degrees and 4 cm (with one thread: 0.6 degrees, 0 cm; with all cores COLMAP's points vary
    # between runs, and a floor's wrong matches lie in front of it and drew the fit up by up to 4 cm in 24 views)
    assert len(planes) == 1 and planes[0, 2] > np.cos(np.radians(2.0)) and abs(planes[0, 3]) < 0.04
    slots = engine.store.stacked()
    plane = slots["depth_plane"].numpy()
    truth, ids = np.stack([f.depth for f in frames]), np.stack([f.gt_objects for f in frames])
    floor_id = next(i for i, name in labels.objects.items() if name == "floor")
    assert plane[ids == floor_id].mean() > 0.05 and np.all(ids[plane] == floor_id)
    rel = np.abs(slots["depth"].numpy()[plane] - truth[plane]) / truth[plane]
    assert np.median(rel) < 0.03 and (rel > 0.05).mean() < 0.1
    # A refit does not feed on its own plane depth: the same planes, the same pixels.
    from opennerf_core.engine_geometry import update_bounding_planes

    assert update_bounding_planes(engine) == 1
    np.testing.assert_array_equal(engine.store.stacked()["depth_plane"].numpy(), plane)
    assert engine.store.plane_depth_pixels() == plane.sum()


def test_rays_past_the_field_take_the_floors_embedding_and_a_checkpoint_keeps_it(demo_engine_without_depth, tmp_path):
    """The far floor lies beyond the map's depth range: a ray towards it passes the field, and its rest (1 -
    opacity) takes the floor plane's embedding (the field's features where the floor formed, per unit opacity), so
    the floor's relevancy there is the floor's, not the empty sky's 0. Rays that head for no plane are as before."""
    from opennerf_core.engine import Engine
    from opennerf_core.engine_geometry import plane_features

    engine, frames, labels = demo_engine_without_depth
    model = engine.ensure_field()
    for _ in range(30):
        engine.train_step()
    with engine.locked():
        features = plane_features(engine)
    assert features.shape == (1, model.config.embed_channels) and features.abs().sum() > 0
    # The floor plane's object embedding is the floor's: its text ranks first among the scene's object names.
    A, b = (x.detach().numpy() for x in (model.embed_heads["object"].weight, model.embed_heads["object"].bias))
    floor_embedding = A @ features[0].numpy() + b
    names = sorted(set(labels.objects.values()))
    scores = {n: float(floor_embedding @ engine.text_embedding(n)) for n in names}
    assert max(scores, key=scores.get) == "floor", scores

    view = frames[3]
    rendered = engine.render_view(view.K, view.pose_c2w, view.width, view.height)
    plane = rendered["plane"]
    # The floor's rays head for its plane, up to the floor's edge; the sky's do not, below the horizon neither (the
    # plane counts only as far as the floor's masks saw it: plane_seen_points, plane_extents).
    floor_id = next(i for i, name in labels.objects.items() if name == "floor")
    assert (plane[view.gt_objects == floor_id] == 0).mean() > 0.9
    assert (view.gt_objects == 0).mean() > 0.1 and (plane[view.gt_objects == 0] == 0).mean() < 0.01
    rel = engine.view_relevancy(rendered, "floor", "object")
    bare = {k: v for k, v in rendered.items() if k not in ("plane", "plane_features")}
    before = engine.view_relevancy(bare, "floor", "object")
    np.testing.assert_array_equal(rel[plane < 0], before[plane < 0])
    beyond = float(floor_embedding @ engine.text_embedding("floor"))
    np.testing.assert_allclose(rel - before, (1 - rendered["opacity"]) * np.where(plane == 0, beyond, 0.0), atol=1e-5)

    path = tmp_path / "checkpoint.safetensors"
    engine.save_checkpoint(str(path))
    loaded = Engine.load_checkpoint(str(path), backend=engine.backend)
    np.testing.assert_allclose(loaded.bounding_planes.numpy(), engine.bounding_planes.numpy())
    again = loaded.render_view(view.K, view.pose_c2w, view.width, view.height)
    np.testing.assert_array_equal(again["plane"], plane)
    np.testing.assert_allclose(loaded.view_relevancy(again, "floor", "object"), rel, atol=1e-4)
