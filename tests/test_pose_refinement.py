"""Pose refinement: the SO3xR3 correction against scipy, a held-out view's pose aligned back to the field, keyframe
poses learnt with the field and baked into the keyframes, and when replay turns it on."""

import argparse
import dataclasses

import numpy as np
import pytest
import torch
from conftest import make_fast_backend, tiny_field_config
from scipy.spatial.transform import Rotation

from opennerf_core.engine import Engine, EngineConfig
from opennerf_core.evaluation import aligned_frame
from opennerf_core.geometry import backproject_depth
from opennerf_core.pose_refinement import PoseAdam, PoseRefinementConfig, corrected, correction_matrix
from opennerf_core.scenes import SceneConfig, generate_frames
from ros2_opennerf.commands.replay_sources import refine_poses

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def scene():
    frames, labels = generate_frames(SceneConfig(num_frames=16, width=80, height=60))
    return list(frames), labels


def perturb(c2w: np.ndarray, delta) -> np.ndarray:
    return c2w @ correction_matrix(torch.tensor(np.asarray([delta], np.float64)))[0].numpy()


def pixel_error(frame, c2w: np.ndarray) -> float:
    """Mean image distance (pixels) between the frame's surface points seen through ``c2w`` and through its true
    pose."""
    pts = backproject_depth(frame.depth, frame.K, frame.pose_c2w, stride=2)[0]

    def project(pose):
        w2c = np.linalg.inv(pose)
        uvw = (pts @ w2c[:3, :3].T + w2c[:3, 3]) @ np.asarray(frame.K).T
        return uvw[:, :2] / uvw[:, 2:]

    return float(np.linalg.norm(project(c2w) - project(frame.pose_c2w), axis=1).mean())


def make_engine(labels, **trainer) -> Engine:
    from opennerf_core.training import TrainerConfig

    config = EngineConfig(field=tiny_field_config(), trainer=TrainerConfig(rays_per_step=1024, **trainer),
                          device="cpu")
    engine = Engine(config, backend=make_fast_backend(labels))
    engine.set_labels(labels)
    return engine


def test_correction_is_a_rotation_vector_and_a_translation_in_the_camera_frame():
    rng = np.random.default_rng(3)
    delta = np.concatenate([rng.normal(0, 0.3, (5, 3)), rng.normal(0, 1.0, (5, 3))], axis=1)
    got = correction_matrix(torch.tensor(delta)).numpy()
    np.testing.assert_allclose(got[:, :3, :3], Rotation.from_rotvec(delta[:, :3]).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(got[:, :3, 3], delta[:, 3:])
    np.testing.assert_allclose(got[:, 3], np.tile([0, 0, 0, 1.0], (5, 1)))
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    out = corrected(torch.tensor(c2w)[None], torch.tensor(delta[:1]))[0].numpy()
    np.testing.assert_allclose(out[:3, 3], c2w[:3, 3] + c2w[:3, :3] @ delta[0, 3:])  # moved in the camera's axes
    assert torch.equal(correction_matrix(torch.zeros(2, 6)), torch.eye(4).expand(2, 4, 4))


def test_pose_adam_descends_and_leaves_frames_without_rays_alone():
    state = torch.zeros(3, 4, 6)
    target = torch.tensor([0.01, -0.02, 0.005, 0.03, 0.0, -0.01])
    opt = PoseAdam(PoseRefinementConfig(lr_rotation=1e-3, lr_translation=1e-3))
    for _ in range(200):
        grad = 2 * (state[:, 0] - target)
        grad[2] = 0.0  # frame 2 had no ray in these steps
        opt.step(state, grad)
    torch.testing.assert_close(state[:2, 0], target.expand(2, 6), atol=2e-3, rtol=0)
    assert torch.equal(state[2], torch.zeros(4, 6))
    assert state[0, 3, 0] == 200  # its step count


@pytest.fixture(scope="module")
def trained(scene):
    frames, labels = scene
    engine = make_engine(labels)
    for f in frames[1:]:
        engine.add_keyframe(f)
    engine.train(100)
    return engine


@pytest.mark.parametrize("with_depth", [True, False])
def test_a_held_out_view_is_aligned_back_to_the_field(scene, trained, with_depth):
    view = scene[0][0]
    bad = dataclasses.replace(view, pose_c2w=perturb(view.pose_c2w, [0.02, -0.015, 0.01, 0.03, -0.02, 0.01]),
                              depth=view.depth if with_depth else None)
    before = pixel_error(view, bad.pose_c2w)
    assert before > 2.0
    aligned, info = aligned_frame(trained, bad)
    after = pixel_error(view, aligned.pose_c2w)
    assert after < 0.5 * before, (before, after, info)
    assert info["loss_after"] < info["loss_before"]
    assert aligned.depth is bad.depth and aligned.rgb is bad.rgb  # only the pose changes


def test_keyframe_poses_are_learnt_with_the_field_and_baked(scene):
    frames, labels = scene
    rng = np.random.default_rng(0)
    engine = make_engine(labels, refine_poses=True, pose=PoseRefinementConfig(start_step=30, every=2))
    truth = {}
    for f in frames[1:]:
        delta = np.concatenate([rng.normal(0, 0.01, 3), rng.normal(0, 0.02, 3)])
        truth[f.index] = f
        engine.add_keyframe(dataclasses.replace(f, pose_c2w=perturb(f.pose_c2w, delta)))

    def mean_error():
        return np.mean([pixel_error(truth[kf.frame.index], kf.frame.pose_c2w) for kf in engine.store.keyframes])

    before = mean_error()
    engine.train(200)
    after = mean_error()
    assert after < 0.8 * before, (before, after)
    data = engine.store.stacked()
    assert torch.count_nonzero(data["pose"][:, 0]) == 0  # baked: the corrections are in the poses now
    assert torch.all(data["pose"][:, 3, 0] > 0)  # every keyframe took steps
    stored = data["c2w"].numpy()
    np.testing.assert_allclose(stored, np.stack([kf.frame.pose_c2w for kf in engine.store.keyframes]), atol=1e-6)
    kept = engine.store.keyframes[4].frame.pose_c2w.copy()
    engine.remove_keyframe(2)  # the Adam state moves with its keyframe
    np.testing.assert_allclose(engine.store.stacked()["c2w"][3].numpy(), kept, atol=1e-6)


def test_without_refine_poses_the_keyframes_keep_their_poses(scene, trained):
    frames = scene[0]
    for kf, f in zip(trained.store.keyframes, frames[1:]):
        np.testing.assert_array_equal(kf.frame.pose_c2w, f.pose_c2w)
    assert torch.count_nonzero(trained.store.stacked()["pose"]) == 0


@pytest.mark.parametrize(("flag", "estimated", "expected"), [
    ("auto", True, True), ("auto", False, False), ("on", False, True), ("off", True, False)])
def test_replay_refines_estimated_poses_by_default(flag, estimated, expected):
    source = argparse.Namespace(estimated_poses=estimated)
    assert refine_poses(argparse.Namespace(refine_poses=flag), source) is expected
