"""The procedural scene: determinism, exact ids and depth against the analytic geometry, multi-view consistency,
visibility of every object and part, and the camera path's conventions."""

from __future__ import annotations

import numpy as np
import pytest

from opennerf_core.scenes import (
    TABLE_TOP_Z,
    SceneConfig,
    build_scene,
    camera_path,
    generate_frames,
    intrinsics,
    look_at,
    object_contains,
    render_view,
    scene_summary,
    signed_distance,
)

SMALL = SceneConfig(num_frames=12, width=80, height=60)


@pytest.fixture(scope="module")
def scene():
    return build_scene(0)


@pytest.fixture(scope="module")
def frames_and_labels():
    frames, labels = generate_frames(SMALL)
    return list(frames), labels


def backproject(depth: np.ndarray, K: np.ndarray, pose_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] of the pixels with depth > 0 and their flat indices [N] (pixel centres at integers)."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return cam @ pose_c2w[:3, :3].T + pose_c2w[:3, 3], v * depth.shape[1] + u


def test_same_seed_same_arrays_other_seed_differs():
    cfg = SceneConfig(num_frames=3, width=64, height=48, seed=3)
    a, labels_a = generate_frames(cfg)
    b, labels_b = generate_frames(cfg)
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth, fb.depth)
        np.testing.assert_array_equal(fa.gt_objects, fb.gt_objects)
        np.testing.assert_array_equal(fa.gt_parts, fb.gt_parts)
        np.testing.assert_array_equal(fa.pose_c2w, fb.pose_c2w)
        assert fa.stamp_ns == fb.stamp_ns
    assert labels_a.to_json() == labels_b.to_json()
    other = next(generate_frames(SceneConfig(num_frames=3, width=64, height=48, seed=4))[0])
    first = next(generate_frames(cfg)[0])
    assert not np.array_equal(other.rgb, first.rgb)


def test_frames_have_documented_types_and_stamps(frames_and_labels):
    frames, _ = frames_and_labels
    assert len(frames) == SMALL.num_frames
    for i, f in enumerate(frames):
        assert f.index == i and f.frame_id == "camera_optical_frame"
        assert f.rgb.shape == (60, 80, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (60, 80) and f.depth.dtype == np.float32
        assert f.gt_objects.dtype == np.uint16 and f.gt_parts.dtype == np.uint16
        assert f.stamp_ns == SMALL.start_ns + i * 100_000_000  # 10 Hz
        # Background: id 0 exactly where depth is 0 (= invalid).
        np.testing.assert_array_equal(f.depth > 0, f.gt_objects > 0)


def test_labels_ids_do_not_collide_and_images_use_them(frames_and_labels):
    frames, labels = frames_and_labels
    assert all(1 <= k <= 99 for k in labels.objects) and all(k >= 100 for k in labels.parts)
    assert {"table", "mug", "toy car", "bowl", "soccer ball", "book", "traffic cone", "water bottle", "donut"} <= set(
        labels.objects.values()
    )
    assert len(labels.objects) >= 10
    assert {"handle", "wheel", "bottle cap"} <= {name for name, _ in labels.parts.values()}
    assert len({obj for _, obj in labels.parts.values()}) >= 2
    for f in frames:
        assert set(np.unique(f.gt_objects)) - {0} <= set(labels.objects)
        assert set(np.unique(f.gt_parts)) - {0} <= set(labels.parts)
        # A part's pixels carry the id of the object it belongs to.
        for pid in set(np.unique(f.gt_parts)) - {0}:
            assert np.all(f.gt_objects[f.gt_parts == pid] == labels.parts[pid][1])


def test_ids_and_depth_match_the_geometry(scene, frames_and_labels):
    frames, labels = frames_and_labels
    for f in frames[::3]:
        points, flat = backproject(f.depth, f.K, f.pose_c2w)
        objects = f.gt_objects.reshape(-1)[flat]
        parts = f.gt_parts.reshape(-1)[flat]
        for gid in labels.objects:
            sel = objects == gid
            if sel.any():
                # On the surface of its own object (float32 depth: ~1e-7 relative), inside it with a margin.
                assert np.abs(signed_distance(scene, gid, points[sel])).max() < 2e-5
                assert object_contains(scene, gid, points[sel], margin=1e-4).all()
        for pid in labels.parts:
            sel = parts == pid
            if sel.any():
                assert object_contains(scene, pid, points[sel], margin=1e-4).all()
        # Pixels off parts are not on a part's surface (up to where a part meets its object's body).
        off = parts == 0
        for pid in labels.parts:
            assert (signed_distance(scene, pid, points[off]) < -1e-4).sum() == 0


def render_through(scene, pose_c2w: np.ndarray, point_cam: np.ndarray):
    """Render the single ray of camera ``pose_c2w`` that passes through ``point_cam`` [3] (camera coordinates):
    a 1x1 image whose principal point puts pixel (0, 0) on that ray."""
    f = 100.0
    K = np.array([[f, 0.0, -f * point_cam[0] / point_cam[2]], [0.0, f, -f * point_cam[1] / point_cam[2]], [0, 0, 1]])
    view = render_view(scene, K, pose_c2w, 1, 1)
    return float(view.depth[0, 0]), int(view.objects[0, 0])


def test_depth_and_ids_agree_between_two_views(scene):
    # Every surface point seen by view a, looked at exactly from view b, is either seen there at the same depth
    # with the same id, or hidden behind something closer: never behind the surface and never missed.
    poses = camera_path(SceneConfig(num_frames=24))
    a, b = poses[0], poses[3]
    K = intrinsics(80, 60, 60.0)
    va = render_view(scene, K, a)
    points, flat = backproject(va.depth, K, a)
    ids_a = va.objects.reshape(-1)[flat]
    pick = np.random.default_rng(0).choice(len(points), size=150, replace=False)
    same = 0
    for k in pick:
        cam_b = (points[k] - b[:3, 3]) @ b[:3, :3]
        if cam_b[2] <= 0.05:
            continue
        depth_b, id_b = render_through(scene, b, cam_b)
        assert depth_b > 0, "a ray through a surface point missed every object"
        assert depth_b <= cam_b[2] + 1e-4
        if abs(depth_b - cam_b[2]) < 1e-4:
            same += 1
            assert id_b == ids_a[k]
    assert same > 0.5 * len(pick)


def test_every_object_is_seen_in_several_frames(frames_and_labels):
    frames, labels = frames_and_labels
    for oid, name in labels.objects.items():
        seen = sum(int((f.gt_objects == oid).sum() >= 3) for f in frames)
        assert seen >= 6, f"{name} visible in only {seen} of {len(frames)} frames"
    for pid, (name, _) in labels.parts.items():
        assert any((f.gt_parts == pid).any() for f in frames), f"part {pid} {name} never visible"


def test_parts_are_visible_up_close(scene):
    info = scene_summary(scene)
    K = intrinsics(96, 72, 50.0)
    for pid, (name, oid) in scene.labels.parts.items():
        centre = info[pid].centre
        outward = centre - info[oid].centre
        outward[2] = 0.0
        outward = outward / np.linalg.norm(outward) if np.linalg.norm(outward) > 1e-6 else np.array([1.0, 0, 0])
        eye = centre + 0.35 * outward + np.array([0.0, 0.0, 0.15])
        view = render_view(scene, K, look_at(eye, centre))
        assert (view.parts == pid).sum() >= 20, f"part {pid} {name} hardly visible from outside"


def test_several_objects_occlude_each_other(frames_and_labels):
    # Occlusion between objects: in some frame, an object's bounding region in the image holds another object's
    # pixels that are closer to the camera.
    frames, labels = frames_and_labels
    occluded = set()
    for f in frames:
        for oid in labels.objects:
            if oid in (1, 2):
                continue
            rows, cols = np.nonzero(f.gt_objects == oid)
            if len(rows) < 3:
                continue
            box_ids = f.gt_objects[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
            box_depth = f.depth[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
            far = np.median(f.depth[rows, cols])
            others = (box_ids > 2) & (box_ids != oid) & (box_depth < far - 0.05)
            if others.sum() >= 2:
                occluded.add(oid)
    assert len(occluded) >= 3


def test_object_contains_and_summary(scene):
    info = scene_summary(scene)
    ball = next(k for k, v in info.items() if v.name == "soccer ball")
    c = info[ball].centre
    pts = np.array([c, c + [0.0, 0.0, 0.105], c + [0.0, 0.0, 0.115], c + [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(object_contains(scene, ball, pts), [True, True, False, False])
    np.testing.assert_array_equal(object_contains(scene, ball, pts, margin=0.01), [True, True, True, False])
    mug = next(k for k, v in info.items() if v.name == "mug")
    # The mug is hollow: the middle of its box (in the cup's cavity) is not inside it, its wall is.
    assert not object_contains(scene, mug, info[mug].centre[None])[0]
    for gid, entry in info.items():
        assert np.all(entry.bbox_min <= entry.centre) and np.all(entry.centre <= entry.bbox_max)
        assert (entry.parent_id is None) == (gid in scene.labels.objects)
    table = info[1]
    assert table.bbox_max[2] == pytest.approx(TABLE_TOP_Z)
    with pytest.raises(ValueError, match="no object or part with id 77"):
        object_contains(scene, 77, pts)


def test_points_on_bbox_are_in_summary_box(scene, frames_and_labels):
    frames, labels = frames_and_labels
    info = scene_summary(scene)
    f = frames[0]
    points, flat = backproject(f.depth, f.K, f.pose_c2w)
    ids = f.gt_objects.reshape(-1)[flat]
    for oid in set(np.unique(ids)):
        p = points[ids == oid]
        assert np.all(p >= info[oid].bbox_min - 1e-4) and np.all(p <= info[oid].bbox_max + 1e-4)


def test_camera_path_conventions():
    cfg = SceneConfig(num_frames=60)
    poses = camera_path(cfg)
    assert len(poses) == 60
    target = np.array([0.0, 0.0, TABLE_TOP_Z])
    angles = []
    for T in poses:
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        x, y, z = R[:, 0], R[:, 1], R[:, 2]
        assert abs(x[2]) < 1e-9  # no roll: image rows stay horizontal
        assert y[2] < 0  # optical y points down
        to_target = (target - T[:3, 3]) / np.linalg.norm(target - T[:3, 3])
        assert z @ to_target > np.cos(np.radians(5))  # looking at the table centre, with mild jitter
        radius = np.hypot(T[0, 3], T[1, 3])
        assert cfg.radius_min - 1e-9 <= radius <= cfg.radius_max + 1e-9
        assert cfg.height_min - 1e-9 <= T[2, 3] <= cfg.height_max + 1e-9
        angles.append(np.arctan2(T[1, 3], T[0, 3]))
    steps = np.diff(np.unwrap(angles))
    assert np.all(steps > 0) and np.all(steps < np.radians(12))  # smooth, one direction, all the way round
    assert np.unwrap(angles)[-1] - angles[0] > np.radians(340)


def test_render_view_at_640x480(scene):
    K = intrinsics(640, 480, 60.0)
    view = render_view(scene, K, camera_path(SceneConfig(num_frames=8))[1])
    assert view.rgb.shape == (480, 640, 3) and view.depth.shape == (480, 640)
    assert len(set(np.unique(view.objects)) - {0}) >= 8
    with pytest.raises(ValueError, match="pose_c2w must be"):
        render_view(scene, K, np.eye(3))


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="num_frames"):
        generate_frames(SceneConfig(num_frames=0))
    with pytest.raises(ValueError, match="radius"):
        camera_path(SceneConfig(radius_min=2.0, radius_max=1.0))
