"""The SfM package's pure-numpy parts: TUM files, Umeyama / ATE, levelling, scale, sparse depth maps, conventions,
and the folder sources (transforms.json, image folders, 3DMatch layout). No pycolmap run here."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from opennerf_core.sfm import (
    SfmOptions,
    TriangulatedPoints,
    align_trajectory,
    level_rotation,
    read_tum,
    scale_from_depth,
    scale_from_reference,
    sparse_depth_maps,
    trajectory_extent,
    umeyama,
    write_tum,
)
from opennerf_core.sfm.conventions import K_to_colmap_params
from opennerf_core.sfm.errors import SfmError
from ros2_opennerf.sources import SourceError, open_folder, read_transforms_json


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3))
    return poses


def _quat_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Hamilton quaternion -> rotation, written out by hand (independent of scipy, which the writer uses)."""
    n = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    x, y, z, w = qx / n, qy / n, qz / n, qw / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_tum_file_read_back_by_an_independent_parser(tmp_path):
    poses = _random_poses(7)
    stamps = np.arange(7, dtype=np.float64) * 0.5 + 1.7e9
    path = write_tum(tmp_path / "trajectory.tum", stamps, poses)
    rows = [line.split() for line in path.read_text().splitlines() if line and not line.startswith("#")]
    assert len(rows) == 7 and all(len(r) == 8 for r in rows)
    for row, stamp, pose in zip(rows, stamps, poses, strict=True):
        values = [float(v) for v in row]
        assert values[0] == pytest.approx(stamp, abs=1e-6)
        np.testing.assert_allclose(values[1:4], pose[:3, 3], atol=1e-8)
        np.testing.assert_allclose(_quat_to_matrix(*values[4:8]), pose[:3, :3], atol=1e-7)
    stamps_back, poses_back = read_tum(path)
    np.testing.assert_allclose(stamps_back, stamps, atol=1e-6)
    np.testing.assert_allclose(poses_back, poses, atol=1e-7)


def test_tum_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="one stamp per pose"):
        write_tum(tmp_path / "t.tum", [0.0], _random_poses(2))
    bad = tmp_path / "bad.tum"
    bad.write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match=r"bad.tum:1: expected 8 numbers"):
        read_tum(bad)


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3))
    R = Rotation.from_euler("xyz", [20, -35, 110], degrees=True).as_matrix()
    s, t = 2.7, np.array([0.3, -4.0, 1.5])
    dst = s * src @ R.T + t
    s_est, R_est, t_est = umeyama(src, dst)
    assert s_est == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(R_est, R, atol=1e-10)
    np.testing.assert_allclose(t_est, t, atol=1e-10)
    s1, R1, _ = umeyama(src, src @ R.T, with_scale=False)
    assert s1 == 1.0 and np.allclose(R1, R)
    with pytest.raises(ValueError, match="collinear"):
        umeyama(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))


def test_align_trajectory_ate_is_the_rms_of_the_added_noise():
    ref = _random_poses(40, seed=1)
    est = ref.copy()
    # The estimate is the reference in another frame and scale, plus known position noise.
    R = Rotation.from_euler("z", 77, degrees=True).as_matrix()
    est[:, :3, :3] = R.T @ ref[:, :3, :3]
    noise = np.random.default_rng(2).normal(scale=0.01, size=(40, 3))
    est[:, :3, 3] = ((ref[:, :3, 3] + noise) - np.array([1.0, 2.0, 3.0])) @ R / 0.25
    result = align_trajectory(est, ref)
    assert result.scale == pytest.approx(0.25, rel=0.01)
    assert result.ate_rmse == pytest.approx(np.sqrt((noise**2).sum(1).mean()), rel=0.15)
    assert result.rotation_errors_deg.max() < 0.5  # the rotation comes from noisy positions
    np.testing.assert_allclose(result.apply(est)[:, :3, 3], ref[:, :3, 3], atol=0.05)
    assert trajectory_extent(ref) > 0


def test_level_rotation_turns_camera_up_into_world_z():
    poses = _random_poses(1)
    R = level_rotation(poses)
    up = R @ (-poses[0, :3, 1])
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-9)
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)


def _scene_points():
    """Two cameras 1 m apart looking along +z at points 2-4 m away, with known observations."""
    rng = np.random.default_rng(0)
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 0, 3] = 1.0
    pts = np.column_stack([rng.uniform(-0.5, 1.5, 30), rng.uniform(-0.5, 0.5, 30), rng.uniform(2, 4, 30)])
    obs = []
    for pose in poses:
        p = pts - pose[:3, 3]
        uv = (p @ K.T)[:, :2] / p[:, 2:3]
        obs.append((uv, np.arange(30)))
    errors = np.linspace(0.1, 1.0, 30)
    return TriangulatedPoints(points=pts, errors=errors, observations=obs), K, poses


def test_sparse_depth_maps_put_each_point_at_its_pixel_with_error_weights():
    tri, K, poses = _scene_points()
    maps = sparse_depth_maps(tri, K, poses, [(64, 48), (64, 48)])
    for (depth, weight), (uv, idx) in zip(maps, tri.observations, strict=True):
        assert depth.shape == (48, 64) and depth.dtype == np.float32 and weight.dtype == np.float32
        inside = (np.rint(uv[:, 0]) >= 0) & (np.rint(uv[:, 0]) < 64) & (np.rint(uv[:, 1]) >= 0) & (
            np.rint(uv[:, 1]) < 48)
        u, v = np.rint(uv[inside]).astype(int).T
        z = tri.points[idx[inside], 2]
        # Where two points share a pixel the nearer one wins.
        for ui, vi, zi in zip(u, v, z, strict=True):
            assert depth[vi, ui] <= zi + 1e-5
        assert np.isfinite(depth).sum() == len(set(zip(u, v, strict=True)))
        assert np.all(weight[np.isnan(depth)] == 0) and np.all(weight[np.isfinite(depth)] > 0)
    # The lowest-error point has the highest weight: exp(-(e / mean e)^2).
    d0, w0 = maps[0]
    u, v = np.rint(tri.observations[0][0][0]).astype(int)
    assert w0[v, u] == pytest.approx(np.exp(-((0.1 / tri.errors.mean()) ** 2)), rel=1e-5)


def test_scale_from_depth_is_the_median_ratio_and_ignores_outliers():
    tri, K, poses = _scene_points()
    model = tri.scaled(0.5)  # the model is at half scale
    model_poses = poses.copy()
    model_poses[:, :3, 3] *= 0.5
    depths = [np.zeros((48, 64), dtype=np.float32) for _ in poses]
    for i, pose in enumerate(poses):  # sensor depth at each observed pixel, in metres
        uv, idx = tri.observations[i]
        for (u, v), j in zip(np.rint(uv).astype(int), idx, strict=True):
            if 0 <= u < 64 and 0 <= v < 48:
                depths[i][v, u] = tri.points[j, 2] - pose[2, 3]
    wild = np.argwhere(depths[0] > 0)[:3]
    depths[0][wild[:, 0], wild[:, 1]] = 50.0  # a few wild readings: the median ignores them
    scale, n = scale_from_depth(model, model_poses, depths, min_samples=5)
    assert scale == pytest.approx(2.0, rel=1e-3) and n >= 10
    with pytest.raises(SfmError, match="valid sensor depth"):
        scale_from_depth(model, model_poses, [None, None])
    assert scale_from_reference(model_poses, poses) == pytest.approx(2.0)  # two cameras: the path-length ratio


def test_colmap_pixel_convention_shifts_the_principal_point_by_half_a_pixel():
    K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    assert K_to_colmap_params(K) == [500.0, 510.0, 320.0, 240.0]
    assert K_to_colmap_params(K, "SIMPLE_PINHOLE") == [505.0, 320.0, 240.0]
    with pytest.raises(ValueError, match="PINHOLE or SIMPLE_PINHOLE"):
        K_to_colmap_params(K, "OPENCV")


def _write_png(path, shape=(24, 32), value=0):
    img = np.zeros((*shape, 3), dtype=np.uint8)
    img[..., 0] = value
    img[..., 1] = np.arange(shape[1], dtype=np.uint8)[None] * 4
    Image.fromarray(img).save(path)


def test_transforms_json_conversion_on_a_hand_made_file(tmp_path):
    (tmp_path / "images").mkdir()
    for name in ("b.png", "a.png"):
        _write_png(tmp_path / "images" / name)
    # OpenGL camera 2 m above the origin looking straight down (-z world): camera z (backwards) = world +z.
    looking_down = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]
    # The second camera: moved 1 m along world x and rotated 90 degrees about the world z axis.
    turned = [[0, -1, 0, 1], [1, 0, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]
    data = {
        "fl_x": 40.0, "fl_y": 41.0, "cx": 16.0, "cy": 12.0, "w": 32, "h": 24,
        "frames": [
            {"file_path": "images/b.png", "transform_matrix": turned, "fl_x": 50.0},
            {"file_path": "images/a.png", "transform_matrix": looking_down},
        ],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    src = read_transforms_json(tmp_path)
    assert src.kind == "nerfstudio" and src.names == ["images/a.png", "images/b.png"]  # sorted by file_path
    a, b = src.frames
    assert a.stamp_ns == 0 and b.stamp_ns == 1_000_000_000
    # Optical frame: z forward = world -z (down), y down = world -y, x right = world x.
    np.testing.assert_allclose(a.pose_c2w, [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 2], [0, 0, 0, 1]])
    np.testing.assert_allclose(b.pose_c2w[:3, 2], [0, 0, -1])
    np.testing.assert_allclose(b.pose_c2w[:3, 0], [0, 1, 0])
    np.testing.assert_allclose(b.pose_c2w[:3, 3], [1, 0, 2])
    # Pixel centres: nerfstudio's cx is COLMAP's (+0.5); per-frame fl_x overrides the file's.
    np.testing.assert_allclose(a.K, [[40, 0, 15.5], [0, 41, 11.5], [0, 0, 1]])
    np.testing.assert_allclose(b.K, [[50, 0, 15.5], [0, 41, 11.5], [0, 0, 1]])
    assert open_folder(tmp_path).kind == "nerfstudio"


def test_transforms_json_errors_name_the_frame(tmp_path):
    _write_png(tmp_path / "a.png")
    (tmp_path / "transforms.json").write_text(json.dumps({"w": 32, "h": 24, "frames": [
        {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(SourceError, match=r"frame a.png: no focal length"):
        read_transforms_json(tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps({"w": 64, "h": 24, "fl_x": 30, "frames": [
        {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(SourceError, match="image is 32x24, transforms.json says 64x24"):
        read_transforms_json(tmp_path)
    (tmp_path / "transforms.json").write_text("{}")
    with pytest.raises(SourceError, match="non-empty 'frames' list"):
        read_transforms_json(tmp_path)


def test_image_folder_sorted_with_depth_and_3dmatch_layout(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "depth").mkdir()
    for i, name in enumerate(("frame_10.png", "frame_02.jpg", "frame_05.PNG")):
        _write_png(tmp_path / "images" / name, value=i * 50)
    Image.fromarray(np.full((24, 32), 1500, dtype=np.uint16)).save(tmp_path / "depth" / "frame_05.png")
    src = open_folder(tmp_path)
    assert src.kind == "images" and src.names == ["frame_02.jpg", "frame_05.PNG", "frame_10.png"]
    assert [f.stamp_ns for f in src.frames] == [0, 1_000_000_000, 2_000_000_000]
    assert src.frames[1].depth is not None and np.allclose(src.frames[1].depth, 1.5)
    assert src.frames[0].depth is None and not src.has_poses and not src.has_intrinsics

    seq = tmp_path / "seq"
    seq.mkdir()
    for i in (0, 3):
        _write_png(seq / f"frame-{i:06d}.color.png")
        Image.fromarray(np.full((24, 32), 800, dtype=np.uint16)).save(seq / f"frame-{i:06d}.depth.png")
        np.savetxt(seq / f"frame-{i:06d}.pose.txt", np.eye(4) + np.diag([0, 0, 0, 0]) * i)
    np.savetxt(seq / "camera-intrinsics.txt", [[30, 0, 16], [0, 30, 12], [0, 0, 1]])
    src = open_folder(seq)
    assert src.kind == "3dmatch" and len(src.frames) == 2 and src.has_poses and src.has_intrinsics
    assert src.frames[0].depth is not None and np.allclose(src.frames[0].depth, 0.8)

    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="no images"):
        open_folder(tmp_path / "empty")


def test_min_triangulation_angle_reaches_colmap_and_is_validated():
    pipeline = SfmOptions(min_triangulation_angle_deg=4.0).colmap_pipeline(2.0)
    assert pipeline.triangulation.min_angle == 4.0 and pipeline.mapper.filter_min_tri_angle == 4.0
    assert SfmOptions().colmap_pipeline(2.0).triangulation.min_angle == 1.5  # COLMAP's default
    for bad in (0.0, float("nan"), 90.0):
        with pytest.raises(ValueError, match="min_triangulation_angle_deg"):
            SfmOptions(min_triangulation_angle_deg=bad).validate()


@pytest.mark.parametrize(("size", "options", "factor"), [
    (200, {}, 2), (150, {}, 3), (120, {}, 4), (90, {}, 4), (400, {}, 1), (1024, {}, 1), (200, {"sfm_min_size": 0}, 1),
    (200, {"sfm_min_size": 640}, 4), (300, {"sfm_max_size": 512}, 1)])
def test_small_images_are_upsampled_by_an_integer_factor(size, options, factor):
    assert SfmOptions(**options).upscale_factor(size) == factor


def test_prepared_images_are_upsampled_and_say_by_how_much(tmp_path):
    from PIL import Image

    from opennerf_core.sfm.features import prepare_images

    rgb = (np.random.default_rng(0).random((150, 200, 3)) * 255).astype(np.uint8)
    path = tmp_path / "photo.jpg"
    Image.fromarray(rgb).save(path, quality=95)
    prepared = prepare_images([rgb, path], tmp_path / "work")
    assert prepared.scale == 2 and prepared.sizes == [(400, 300), (400, 300)]
    assert [Image.open(prepared.image_dir / n).size for n in prepared.names] == [(400, 300), (400, 300)]
    big = prepare_images([np.zeros((480, 640, 3), np.uint8)], tmp_path / "big")
    assert big.scale == 1 and big.sizes == [(640, 480)]
    with pytest.raises(ValueError, match="sfm_min_size"):
        SfmOptions(sfm_min_size=-1).validate()
