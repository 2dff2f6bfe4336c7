"""`opennerf replay` writes OUT/trajectory.tum for every frame it used, and `--poses colmap` trains on a bag that
has no poses (structure from motion first)."""

from __future__ import annotations

import numpy as np
import pytest

from opennerf_core.scenes import SceneConfig, generate_frames
from opennerf_core.sfm import align_trajectory, read_tum, trajectory_extent
from ros2_opennerf.cli import main
from tests.helpers_bags import McapBag

pytest.importorskip("pycolmap")


def _write_bag(path, frames, labels, poses: bool):
    """Images, camera_info and the annotation topics; /camera/pose only when ``poses``."""
    with McapBag(path) as bag:
        bag.string("/opennerf/gt/labels", frames[0].stamp_ns, labels.to_json())
        for f in frames:
            bag.camera_info("/camera/camera_info", f.stamp_ns, K=f.K, width=f.width, height=f.height)
            bag.image("/camera/image_raw", f.stamp_ns, f.rgb)
            bag.ids("/opennerf/gt/objects", f.stamp_ns, f.gt_objects)
            bag.ids("/opennerf/gt/parts", f.stamp_ns, f.gt_parts)
            if poses:
                bag.pose_stamped("/camera/pose", f.stamp_ns, f.pose_c2w)


@pytest.fixture(scope="module")
def scene_frames():
    """12 frames 5 degrees apart at 200x150 (structure from motion needs the resolution)."""
    frames_iter, labels = generate_frames(SceneConfig(num_frames=72))
    return [f for f, _ in zip(frames_iter, range(12), strict=False)], labels


def test_replay_writes_the_trajectory_of_training_and_held_out_frames(tmp_path, capsys):
    frames_iter, labels = generate_frames(SceneConfig(num_frames=72, width=64, height=48))  # small: no SfM here
    frames = [f for f, _ in zip(frames_iter, range(8), strict=False)]
    _write_bag(tmp_path / "posed.mcap", frames[:8], labels, poses=True)
    out = tmp_path / "run"
    code = main(["replay", str(tmp_path / "posed.mcap"), "--iters", "1", "--holdout-every", "4", "--query", "mug",
                 "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    stamps, poses = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(stamps, [f.stamp_ns * 1e-9 for f in frames[:8]], atol=1e-6)  # frames 0 and 4 held out
    np.testing.assert_allclose(poses, np.stack([f.pose_c2w for f in frames[:8]]), atol=1e-6)


def test_replay_with_poses_colmap_trains_on_a_bag_without_poses(scene_frames, tmp_path, capsys):
    frames, labels = scene_frames
    _write_bag(tmp_path / "unposed.mcap", frames, labels, poses=False)
    out = tmp_path / "run"
    code = main(["replay", str(tmp_path / "unposed.mcap"), "--poses", "colmap", "--iters", "1", "--holdout-every",
                 "12", "--query", "mug", "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "12 of 12 frames registered" in captured.out and "scale is arbitrary" in captured.out
    _, poses = read_tum(out / "trajectory.tum")
    truth = np.stack([f.pose_c2w for f in frames])
    assert align_trajectory(poses, truth).ate_rmse < 0.03 * trajectory_extent(truth)
    assert (out / "colmap" / "images.bin").is_file()
    # Without poses and without --poses colmap the bag is refused, naming what is missing.
    assert main(["replay", str(tmp_path / "unposed.mcap"), "--out", str(tmp_path / "r2"), "--quiet"]) == 2
    assert "no pose" in capsys.readouterr().err
