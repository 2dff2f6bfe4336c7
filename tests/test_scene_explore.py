"""The explore layout (a table, a walk, a desk with other objects, in a room) and its corridor version, the
renderer's frustum culling, and the renderer's pixel convention against opennerf_core.geometry."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_fast_backend

from opennerf_core.geometry import backproject_depth, pixel_rays, project_points
from opennerf_core.knowledge import KnowledgeBase, KnowledgeConfig, extract_knowledge
from opennerf_core.scene import (
    DESK_OBJECTS,
    LAYOUTS,
    OBJECT_NAMES,
    SceneConfig,
    build_layout,
    camera_path,
    camera_rays,
    candidate_rays,
    copy_centres,
    generate_frames,
    intrinsics,
    look_at,
    render_view,
    renderer,
    signed_distance,
    visible_primitives,
)
from opennerf_core.scene.model import Primitive, Scene
from opennerf_core.scene.shapes import Sphere
from opennerf_core.scene.textures import Solid
from opennerf_core.types import SceneLabels

EXPLORE = SceneConfig(layout="explore", num_frames=40, width=80, height=60)
TABLE_OBJECTS = [name for oid, name in OBJECT_NAMES.items() if oid > 2]


@pytest.fixture(scope="module")
def explore():
    frames, labels = generate_frames(EXPLORE)
    return list(frames), labels, build_layout(EXPLORE)


def ids_named(labels: SceneLabels, names) -> dict[str, int]:
    return {name: oid for oid, name in labels.objects.items() if name in names}


def test_desk_objects_enter_the_view_only_in_the_second_half(explore):
    frames, labels, _ = explore
    desk = ids_named(labels, (*DESK_OBJECTS, "desk"))
    table = ids_named(labels, TABLE_OBJECTS)
    assert set(desk) == {*DESK_OBJECTS, "desk"} and set(table) == set(TABLE_OBJECTS)
    half = len(frames) // 2
    seen_at = [i for i, f in enumerate(frames) if np.isin(f.gt_objects, list(desk.values())).any()]
    assert seen_at and seen_at[0] >= half, f"a desk object is in view at frame {seen_at[0]} of {len(frames)}"
    for name, oid in desk.items():
        views = sum(int((f.gt_objects == oid).sum() >= 10) for f in frames[half:])
        assert views >= 5, f"{name} seen in only {views} frames of the second half"
    for name, oid in table.items():
        views = sum(int((f.gt_objects == oid).sum() >= 10) for f in frames[:half])
        assert views >= 5, f"{name} seen in only {views} frames of the first half"


def test_the_camera_walks_from_the_table_to_the_desk_inside_a_room(explore):
    frames, labels, _ = explore
    (table_xy, desk_xy), = copy_centres(1)
    eyes = np.array([f.pose_c2w[:3, 3] for f in frames])
    to_table = np.linalg.norm(eyes[:, :2] - table_xy, axis=1)
    to_desk = np.linalg.norm(eyes[:, :2] - desk_xy, axis=1)
    near = EXPLORE.radius_max + 0.05
    assert np.all(to_table[: len(frames) * 4 // 10] <= near)
    assert np.all(to_desk[-len(frames) * 3 // 10 :] <= near)
    leave = np.flatnonzero(to_table <= near).max()
    arrive = np.flatnonzero(to_desk <= near).min()
    walked = np.linalg.norm(np.diff(eyes[leave : arrive + 1], axis=0), axis=1).sum()
    assert walked >= 3.0
    assert {"floor", "wall", "ceiling"} <= set(labels.objects.values())
    for f in frames:  # a closed room: every ray hits a surface
        assert (f.depth > 0).all() and (f.gt_objects > 0).all()


def test_explore_ids_and_depth_lie_on_the_geometry(explore):
    # The renderer's depth, back-projected by the pipeline's own geometry.backproject_depth (same pixel
    # convention), lands on the surface of the object its id names.
    frames, labels, scene = explore
    checked = set()
    for f in frames[::6]:
        points, rc = backproject_depth(f.depth, f.K, f.pose_c2w)
        ids = f.gt_objects[rc[:, 0], rc[:, 1]]
        for oid in np.unique(ids):
            sel = ids == oid
            assert np.abs(signed_distance(scene, int(oid), points[sel])).max() < 2e-4, labels.objects[int(oid)]
            checked.add(int(oid))
    assert len(checked) >= 15


def test_labels_carry_aliases_and_the_desk_has_other_objects(explore):
    _, labels, _ = explore
    names = list(labels.objects.values())
    assert len(names) == len(set(names))  # one copy: every object has its own name
    assert not set(DESK_OBJECTS) & set(TABLE_OBJECTS)
    for oid in (*labels.objects, *labels.parts):
        aliases = labels.aliases[oid]
        assert len(aliases) >= 2 and labels.name_of(oid) not in aliases
    assert SceneLabels.from_json(labels.to_json()) == labels
    demo_labels = generate_frames(SceneConfig(num_frames=1, width=16, height=12))[1]
    assert {oid: labels.objects[oid] for oid in demo_labels.objects} == demo_labels.objects  # table ids as the demo
    assert all(len(a) >= 2 for a in demo_labels.aliases.values()) and set(demo_labels.aliases) == {
        *demo_labels.objects, *demo_labels.parts}


def test_corridor_repeats_the_layout_over_30_m_and_culling_is_exact(monkeypatch):
    config = SceneConfig(layout="explore", repeat=4, num_frames=160, width=64, height=48)
    scene = build_layout(config)
    single = build_layout(SceneConfig(layout="explore"))
    labels = scene.labels
    assert {oid: labels.objects[oid] for oid in single.labels.objects} == single.labels.objects  # copy 0 unchanged
    assert sum(name == "laptop" for name in labels.objects.values()) == 4
    assert min(labels.parts) > max(labels.objects)
    poses = camera_path(config)
    xs = np.array([p[0, 3] for p in poses])
    assert xs.max() - xs.min() >= 30.0
    K = intrinsics(config.width, config.height, config.fov_deg)

    def ray_tests(s, pose):
        return sum(config.width * config.height if px is None else len(px) for _, px in candidate_rays(s, K, pose,
                   config.width, config.height))

    # Cost follows what is in view: around copy 0, the corridor's three later copies (in view down the corridor
    # during the walk) add what they cover in the image to the single layout's ray tests, not their full share.
    ratios = [ray_tests(scene, pose) / ray_tests(single, pose) for pose in poses[:80:2] if pose[0, 3] < 5.0]
    assert len(ratios) >= 12 and max(ratios) <= 1.25
    assert len(visible_primitives(scene, K, poses[5], config.width, config.height)) < 0.2 * len(scene.primitives)
    culled = [render_view(scene, K, poses[i]) for i in (10, 75, 140)]
    monkeypatch.setattr(renderer, "visible_primitives", lambda s, *a: list(range(len(s.primitives))))
    for view, i in zip(culled, (10, 75, 140)):
        full = render_view(scene, K, poses[i])
        np.testing.assert_array_equal(view.objects, full.objects)
        np.testing.assert_array_equal(view.depth, full.depth)
        np.testing.assert_array_equal(view.rgb, full.rgb)


def test_renderer_pixels_follow_the_geometry_convention():
    # The renderer's rays are geometry.pixel_rays' rays (off-centre principal point), and a 1 mm ball on the ray
    # K^-1 [u, v, 1] of integer pixel (u, v) shows in that pixel alone, where geometry.project_points puts it;
    # half a pixel away (the old +0.5 convention) the ray misses it.
    import torch

    K = np.array([[70.0, 0.0, 30.2], [0.0, 70.0, 19.7], [0.0, 0.0, 1.0]])
    pose = look_at(np.array([0.3, -1.5, 1.2]), np.array([0.0, 0.0, 0.8]))
    _, dirs = camera_rays(K, pose, 64, 40)
    v, u = np.divmod(np.arange(64 * 40), 64)
    _, ref, _ = pixel_rays(torch.as_tensor(K), torch.as_tensor(pose), torch.as_tensor(u), torch.as_tensor(v))
    np.testing.assert_allclose(dirs, ref.numpy(), atol=1e-12)
    radius = 0.001
    for col, row, z in ((17, 9, 1.5), (0, 0, 1.2), (63, 39, 2.0), (30, 20, 1.7)):
        cam = np.array([(col - K[0, 2]) / K[0, 0] * z, (row - K[1, 2]) / K[1, 1] * z, z])
        centre = pose[:3, :3] @ cam + pose[:3, 3]
        uv, depth, _ = project_points(centre[None], K, pose)
        np.testing.assert_allclose(uv[0], [col, row], atol=1e-9)
        ball = Primitive(Sphere(radius), np.eye(3), centre, 1, 0, Solid((1.0, 0.0, 0.0)))
        scene = Scene(0, [ball], SceneLabels({1: "ball"}))
        view = render_view(scene, K, pose, 64, 40)
        assert list(zip(*np.nonzero(view.objects))) == [(row, col)]
        # The ray meets the ball |c| - r from the camera, at z-depth (|c| - r) z / |c|.
        assert view.depth[row, col] == pytest.approx((np.linalg.norm(cam) - radius) * z / np.linalg.norm(cam), abs=1e-6)
        shifted = K.copy()
        shifted[0, 2] -= 0.5
        assert not render_view(scene, shifted, pose, 64, 40).objects.any()


def test_simulated_backend_names_the_desk_objects(explore):
    # The simulated backend reads the new objects' ids and names from the labels: with every failure knob off,
    # each desk object's pixels point at the knowledge row of that object's track.
    frames, labels, _ = explore
    backend = make_fast_backend(labels, clean=True)
    kb = KnowledgeBase(KnowledgeConfig(integration=True))
    desk = ids_named(labels, DESK_OBJECTS)
    frame = max(frames[len(frames) // 2 :], key=lambda f: np.isin(f.gt_objects, list(desk.values())).sum())
    knowledge = extract_knowledge(frame, backend, kb)
    checked = 0
    for name, oid in desk.items():
        mask = frame.gt_objects == oid
        inner = mask.copy()
        inner[1:] &= mask[:-1]
        inner[:-1] &= mask[1:]
        inner[:, 1:] &= mask[:, :-1]
        inner[:, :-1] &= mask[:, 1:]
        if inner.sum() < 15:
            continue
        rows, counts = np.unique(knowledge.rows["object"][inner], return_counts=True)
        assert rows[np.argmax(counts)] == kb.row_for("object", oid), name
        checked += 1
    assert checked >= 4


def test_make_scene_explore_command(tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    from ros2_opennerf.cli import main
    from ros2_opennerf.commands import make_scene

    assert make_scene.LAYOUTS == LAYOUTS
    out = tmp_path / "explore.mcap"
    args = ["make-scene", str(out), "--layout", "explore", "--frames", "4", "--size", "48x32", "--quiet"]
    assert main(args) == 0
    assert "layout explore" in capsys.readouterr().out
    with AnyReader([out]) as reader:
        connection = next(c for c in reader.connections if c.topic == "/opennerf/gt/labels")
        raw = next(reader.messages(connections=[connection]))[2]
        labels = SceneLabels.from_json(reader.deserialize(raw, connection.msgtype).data)
    assert set(DESK_OBJECTS) <= set(labels.objects.values())
    assert labels.aliases[next(k for k, v in labels.objects.items() if v == "laptop")][0] == "notebook computer"
    assert main(["make-scene", str(out), "--repeat", "2", "--frames", "4"]) == 2
    assert "--repeat 2: must be >= 1, and 1 unless --layout explore" in capsys.readouterr().err
    assert main(["make-scene", str(out), "--layout", "explore", "--repeat", "0"]) == 2
    with pytest.raises(SystemExit) as exc:  # argparse refuses an unknown layout, listing the choices
        main(["make-scene", str(out), "--layout", "corridor"])
    assert exc.value.code == 2 and "choose from 'table', 'explore'" in capsys.readouterr().err
