"""Structure from motion and triangulation with pycolmap on a small generated sequence (the textured procedural
scene, 200x150, a 60-degree arc of its orbit), `opennerf poses` end to end, and each failure as a named CLI error.
Quality numbers at full size are in bench/bench_sfm.py."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from opennerf_core.scenes import SceneConfig, build_scene, generate_frames, signed_distance
from opennerf_core.sfm import (
    SfmOptions,
    TooFewRegisteredError,
    align_trajectory,
    read_tum,
    relative_rotation_errors_deg,
    run_sfm,
    sparse_depth_maps,
    trajectory_extent,
    triangulate_with_poses,
)
from opennerf_core.sfm.model_io import read_model, registered_images
from ros2_opennerf.cli import main
from tests.helpers_bags import McapBag

pycolmap = pytest.importorskip("pycolmap")

N_FRAMES = 12
"""Frames 0..11 of the demo's 72-frame orbit: 5 degrees apart."""


@pytest.fixture(scope="module")
def frames():
    config = SceneConfig(num_frames=72)
    return [f for f, _ in zip(generate_frames(config)[0], range(N_FRAMES), strict=False)]


def _true_poses(frames):
    return np.stack([f.pose_c2w for f in frames])


def test_generated_sequence_registers_every_frame_with_small_ate(frames, tmp_path):
    result = run_sfm([f.rgb for f in frames], frames[0].K, SfmOptions(num_threads=1), workdir=tmp_path, progress=False)
    assert result.registered.all(), result.dropped_warning()
    alignment = align_trajectory(result.poses_c2w, _true_poses(frames))
    extent = trajectory_extent(_true_poses(frames))
    assert alignment.ate_rmse < 0.02 * extent, (alignment.ate_rmse, extent)
    # Frames 5 degrees apart. One thread (SfmOptions.num_threads) repeats the run exactly: with every core COLMAP's
    # mapper registers in a different order run to run, and once in many runs frame 0 did not register.
    assert relative_rotation_errors_deg(result.poses_c2w, _true_poses(frames)).max() < 3.0
    np.testing.assert_allclose(result.K, np.broadcast_to(frames[0].K, result.K.shape))  # given K is held fixed
    assert len(result.points) > 100 and result.points.errors.mean() < 2.0
    assert set(result.timings) == {"extraction", "matching", "mapping"}


def test_small_images_are_upsampled_for_sift_and_the_model_is_in_their_pixels(frames, tmp_path):
    images = [f.rgb for f in frames]
    native = run_sfm(images, frames[0].K, SfmOptions(num_threads=1, sfm_min_size=0), workdir=tmp_path / "native",
                     progress=False)
    result = run_sfm(images, frames[0].K, SfmOptions(num_threads=1), workdir=tmp_path / "up", progress=False,
                     model_dir=tmp_path / "model")
    assert Image.open(tmp_path / "up" / "images" / result.names[0]).size == (400, 300)  # what SIFT saw: 2x
    assert result.registered.all(), result.dropped_warning()
    assert len(result.points) > 1.5 * len(native.points)  # finer keypoints: more of them
    truth = _true_poses(frames)
    assert align_trajectory(result.poses_c2w, truth).ate_rmse <= align_trajectory(native.poses_c2w, truth).ate_rmse
    # Everything that leaves run_sfm is in the input images' pixels: K, keypoints, errors, the written model.
    np.testing.assert_allclose(result.K, np.broadcast_to(frames[0].K, result.K.shape))
    uv = np.concatenate([obs[0] for obs in result.points.observations])
    assert uv.min() >= -0.5 and uv[:, 0].max() < 199.5 and uv[:, 1].max() < 149.5
    assert result.points.errors.mean() < 1.0
    for image in registered_images(read_model(tmp_path / "model")).values():
        assert image.size == (200, 150)
        np.testing.assert_allclose(image.K, frames[0].K, atol=1e-9)
    w2c = np.linalg.inv(result.poses_c2w[3])  # a point reprojects onto its keypoint at the input resolution
    keypoints, index = result.points.observations[3]
    cam = result.points.points[index] @ w2c[:3, :3].T + w2c[:3, 3]
    projected = cam @ frames[3].K.T
    assert np.median(np.linalg.norm(projected[:, :2] / projected[:, 2:] - keypoints, axis=1)) < 0.5


def test_a_second_mapping_pass_registers_the_images_the_first_left_out(frames, tmp_path):
    # With every core the mapper's order varies and an image can stay out (frame 0 once did); run_sfm then maps
    # again from the partial model. Here the first pass is made to leave frame 0 out.
    from opennerf_core.sfm.features import extract_features, match_features, prepare_images
    from opennerf_core.sfm.mapping import (
        largest_model,
        mapping_options,
        mapping_pass,
        register_remaining,
        sfm_result,
    )

    options = SfmOptions(num_threads=1)
    prepared = prepare_images([f.rgb for f in frames], tmp_path, None)
    database = tmp_path / "database.db"
    extract_features(prepared, database, frames[0].K, options, False)
    match_features(prepared, database, options, tmp_path, False)
    pipeline = mapping_options(options, fixed=True, max_error=options.error_threshold_px(200))
    pipeline.image_names = prepared.names[1:]
    partial = largest_model(mapping_pass(database, prepared.image_dir, tmp_path / "first", pipeline))
    assert partial.num_reg_images() == N_FRAMES - 1
    pipeline.image_names = []
    completed = register_remaining(partial, database, prepared.image_dir, tmp_path, pipeline)
    result = sfm_result(completed, prepared.names, "exhaustive", {})
    assert result.registered.all(), result.dropped_warning()
    alignment = align_trajectory(result.poses_c2w, _true_poses(frames))
    assert alignment.ate_rmse < 0.02 * trajectory_extent(_true_poses(frames))


def test_shared_camera_is_estimated_without_intrinsics(frames, tmp_path):
    result = run_sfm([f.rgb for f in frames], None, SfmOptions(num_threads=1), workdir=tmp_path, progress=False)
    assert result.registered.all(), result.dropped_warning()
    alignment = align_trajectory(result.poses_c2w, _true_poses(frames))
    assert alignment.ate_rmse < 0.03 * trajectory_extent(_true_poses(frames))
    # A 55-degree arc of 200x150 images constrains the focal length weakly (bench/bench_sfm.py measures it): only
    # check that it was refined from COLMAP's initial 1.2 x 200 px towards the true 173 px.
    assert abs(result.K[0, 0, 0] - frames[0].K[0, 0]) < abs(240.0 - frames[0].K[0, 0])
    np.testing.assert_allclose(result.K[0, :2, 2], frames[0].K[:2, 2])  # the principal point stays at the centre


def test_triangulated_points_lie_on_the_scene_surface(frames, tmp_path):
    keyframes = frames[::2]
    Ks = np.stack([f.K for f in keyframes])
    poses = _true_poses(keyframes)
    tri = triangulate_with_poses([f.rgb for f in keyframes], Ks, poses, SfmOptions(sfm_min_size=0), workdir=tmp_path)
    assert len(tri) > 40 and len(tri.observations) == len(keyframes)
    scene = build_scene(0)
    distance = np.min([np.abs(signed_distance(scene, gid, tri.points)) for gid in scene.labels.objects], axis=0)
    assert np.median(distance) < 0.02, np.median(distance)  # metres, at 1.1-1.9 m from the cameras
    assert np.mean(distance < 0.05) > 0.8
    # Against the rendered depth: the sparse depth maps agree where a point lands.
    maps = sparse_depth_maps(tri, Ks, poses, [(f.width, f.height) for f in keyframes])
    rel = []
    for (depth, weight), frame in zip(maps, keyframes, strict=True):
        ok = np.isfinite(depth) & (frame.depth > 0)
        assert np.all(weight[ok] > 0) and np.all(weight[~np.isfinite(depth)] == 0)
        rel.append(np.abs(depth[ok] - frame.depth[ok]) / frame.depth[ok])
    rel = np.concatenate(rel)
    assert len(rel) > 40 and np.median(rel) < 0.05


def _write_folder(frames, root, depth=True):
    (root / "images").mkdir(parents=True)
    if depth:
        (root / "depth").mkdir()
    for i, f in enumerate(frames):
        Image.fromarray(f.rgb).save(root / "images" / f"img_{i:03d}.png")
        if depth:
            Image.fromarray(np.round(f.depth * 1000).astype(np.uint16)).save(root / "depth" / f"img_{i:03d}.png")
    return root


def test_poses_command_on_an_image_folder_writes_tum_and_model_in_metric_scale(frames, tmp_path, capsys):
    folder = _write_folder(frames, tmp_path / "scene")
    out = tmp_path / "out"
    assert main(["poses", str(folder), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "registered 12 of 12 frames" in printed and "metric scale from sensor depth" in printed
    stamps, poses = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(stamps, np.arange(N_FRAMES))  # image folders: the position in sorted order
    alignment = align_trajectory(poses, _true_poses(frames))
    # Metric already: the depth scale. The model's points then agree with the sensor depth to 1% (median ratio),
    # but on a 55-degree arc of 12 small views the model's camera path is itself 3-10% longer or shorter relative
    # to its points (measured over runs: SfM's depth/baseline ambiguity at a narrow baseline; one full-suite run under
    # load gave 14.8 %, pycolmap's threaded mapping varying), so the path is metric to 20%; the points' scale is
    # checked to 2% below.
    assert abs(alignment.scale - 1.0) < 0.2
    from opennerf_core.sfm.points import points_of_reconstruction
    from opennerf_core.sfm.scale import scale_from_depth

    names = [f"img_{i:03d}.png" for i in range(N_FRAMES)]
    metric = points_of_reconstruction(read_model(out / "colmap"), names)
    residual, _ = scale_from_depth(metric, poses, [f.depth for f in frames])
    assert abs(residual - 1.0) < 0.02, residual  # the written model's points are in metres
    assert alignment.ate_rmse < 0.02 * trajectory_extent(_true_poses(frames))
    model = registered_images(read_model(out / "colmap"))
    assert sorted(model) == [f"img_{i:03d}.png" for i in range(N_FRAMES)]
    np.testing.assert_allclose(model["img_003.png"].pose_c2w, poses[3], atol=1e-6)
    np.testing.assert_allclose(model["img_003.png"].K[:2, 2], frames[0].K[:2, 2])  # shared camera, centred

    # --poses colmap:DIR reuses the model; replay then refuses the folder on the simulated backend (no annotations).
    code = main(["replay", str(folder), "--poses", f"colmap:{out}", "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "error:" in err and str(folder) in err


def test_bag_without_poses_or_camera_info_gets_poses_from_images(frames, tmp_path, capsys):
    bag = tmp_path / "rgb_only.mcap"
    with McapBag(bag) as b:
        for i, f in enumerate(frames):
            b.image("/camera/image_raw", 1_000_000_000 + i * 100_000_000, f.rgb)
    out = tmp_path / "out"
    # One thread: multi-threaded COLMAP sometimes leaves a frame of these 12 small images unregistered.
    assert main(["poses", str(bag), "--out", str(out), "--quiet", "--sfm-threads", "1"]) == 0
    printed = capsys.readouterr().out
    assert "registered 12 of 12 frames" in printed and "scale is arbitrary" in printed
    stamps, poses = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(stamps, 1.0 + 0.1 * np.arange(N_FRAMES), atol=1e-6)  # the images' header stamps
    alignment = align_trajectory(poses, _true_poses(frames))
    assert alignment.ate_rmse < 0.02 * trajectory_extent(_true_poses(frames))


def test_failures_are_named_cli_errors(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["poses", str(tmp_path / "empty"), "--out", str(tmp_path / "o1")]) == 2
    assert "no images" in capsys.readouterr().err
    noise = tmp_path / "noise"
    noise.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):  # unrelated noise images: nothing can register
        Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(noise / f"{i}.png")
    assert main(["poses", str(noise), "--out", str(tmp_path / "o2"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "structure from motion" in err and str(noise) in err
    assert main(["poses", str(noise), "--out", str(tmp_path / "o3"), "--max-frames", "2", "--quiet"]) == 2
    assert "at least 3" in capsys.readouterr().err
    assert main(["replay", str(noise), "--out", str(tmp_path / "o4"), "--quiet"]) == 2
    assert "without poses or intrinsics; run with --poses colmap" in capsys.readouterr().err
    assert main(["replay", str(noise), "--poses", "slam", "--out", str(tmp_path / "o5")]) == 2
    assert "expected topic, colmap or colmap:DIR" in capsys.readouterr().err
    assert main(["replay", str(noise), "--poses", f"colmap:{tmp_path / 'nothing'}", "--out", str(tmp_path)]) == 2
    assert "no COLMAP model" in capsys.readouterr().err
    with pytest.raises(TooFewRegisteredError):
        run_sfm([np.zeros((64, 64, 3), np.uint8)] * 3, None, progress=False)


def test_a_folded_model_is_found_and_mapped_again_without_the_fold(frames, tmp_path):
    """A fold (a block of views registered ~180 degrees off through repeated texture seen from the other side, as
    the demo's orbit gave in one of two runs) shows as consecutive frames that jump in rotation; run_sfm then maps
    again with other seeds and, later, without the folded frames' loop-closure pairs (``unfolded``)."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    from opennerf_core.sfm.features import extract_features, match_features, prepare_images
    from opennerf_core.sfm.mapping import (
        drop_loop_pairs,
        fold_jumps,
        folded_frames,
        largest_model,
        mapping_options,
        mapping_pass,
        sfm_result,
        unfolded,
    )

    truth = _true_poses(frames)
    everyone = np.ones(N_FRAMES, bool)
    assert fold_jumps(truth, everyone, 60.0) == []  # 5 degrees between frames
    folded = truth.copy()
    turn = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    folded[5:8, :3, :3] = turn @ folded[5:8, :3, :3]
    assert fold_jumps(folded, everyone, 60.0) == [4, 7]
    some = everyone.copy()
    some[6] = False  # an unregistered frame is skipped, not a jump
    assert fold_jumps(folded, some, 60.0) == [4, 7] and fold_jumps(folded, everyone, 0.0) == []

    options = SfmOptions(num_threads=1, matching="exhaustive")
    prepared = prepare_images([f.rgb for f in frames], tmp_path, None)
    database = tmp_path / "database.db"
    extract_features(prepared, database, frames[0].K, options, False)
    match_features(prepared, database, options, tmp_path, False)
    pipeline = mapping_options(options, fixed=True, max_error=options.error_threshold_px(200))
    good = sfm_result(largest_model(mapping_pass(database, prepared.image_dir, tmp_path / "m", pipeline)),
                      prepared.names, "sequential", {})
    assert good.registered.all()
    bad = dataclasses.replace(good, poses_c2w=folded, folds=fold_jumps(folded, everyone, 60.0))
    assert folded_frames(bad) == {5, 6, 7}

    with pycolmap.Database.open(database) as db:
        before = len(db.read_two_view_geometries()[0])
    far = {(i, j) for i in range(N_FRAMES) for j in range(i + 4, N_FRAMES) if {i, j} & {5, 6, 7}}
    dropped = drop_loop_pairs(database, prepared.names, {5, 6, 7}, 3)
    with pycolmap.Database.open(database) as db:
        position = {im.image_id: int(im.name.split("_")[1].split(".")[0]) for im in db.read_all_images()}
        left = {tuple(sorted((position[p // 2147483647], position[p % 2147483647])))
                for p in db.read_two_view_geometries()[0]}
    assert 0 < dropped <= len(far) and len(left) == before - dropped and not (left & far)

    options.fold_retries = 2
    again = unfolded(bad, options, database, prepared, tmp_path, pipeline)
    assert again.folds == [] and again.mapping_attempts == 2 and again.registered.all()
    assert again.fold_warning() == "" and "folded" in bad.fold_warning()
    alignment = align_trajectory(again.poses_c2w, truth)
    assert alignment.ate_rmse < 0.02 * trajectory_extent(truth)
