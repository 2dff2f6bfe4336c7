"""The node as a process: SIGTERM (and SIGINT) stop it cleanly and, with ``checkpoint_on_exit``, save a checkpoint;
a node restarted with ``load_checkpoint`` answers at once and goes on training with new keyframes."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers_ros import ScenePublisher, Spinner, StatusListener, call, init_ros, wait_for

DOMAIN_ID = 74
"""This module's ROS domain."""

import rclpy  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from opennerf_core.scenes import SceneConfig, generate_frames  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(min_keyframes=6, keyframe_queue_size=64, ready_steps=10, field_resolution=32, embed_resolution=32,
             rays_per_step=256, torch_threads=1, worker_nice=0, status_period_s=0.2)
"""A node that trains in seconds."""


@pytest.fixture(scope="module")
def ros():
    init_ros(DOMAIN_ID)
    spinner = Spinner()
    harness = spinner.add(rclpy.create_node("exit_harness"))
    frames, labels = generate_frames(SceneConfig(num_frames=12, width=80, height=60))
    yield dict(spinner=spinner, harness=harness, frames=list(frames), labels=labels)
    spinner.shutdown()
    rclpy.try_shutdown()


def feed(pub: ScenePublisher, frames, labels, offset_ns: int = 0) -> None:
    pub.publish_labels(labels)
    for f in frames:
        pub.publish_frame(dataclasses.replace(f, stamp_ns=f.stamp_ns + offset_ns))
        time.sleep(0.05)
    pub.publish_pose(frames[-1].pose_c2w, frames[-1].stamp_ns + offset_ns + 1_500_000_000)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_saves_the_checkpoint_and_a_restarted_node_answers_and_trains_on(ros, tmp_path, signum):
    from opennerf_interfaces.srv import Query
    from ros2_opennerf.node import OpenNerfNode

    harness, frames, labels = ros["harness"], ros["frames"], ros["labels"]
    ckpt = tmp_path / "checkpoint.safetensors"
    name = f"exit_{signum.name.lower()}"
    cmd = [sys.executable, "-m", "ros2_opennerf.node", "--ros-args", "-r", f"__node:={name}"]
    for k, v in {**SMALL, "checkpoint_on_exit": True, "checkpoint_path": str(ckpt)}.items():
        cmd += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=os.environ.copy(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        status = StatusListener(harness, f"/{name}/status")
        pub = ScenePublisher(harness)
        wait_for(lambda: pub.image.get_subscription_count() and pub.pose.get_subscription_count(), 300.0,
                 what="the node's subscriptions")
        feed(pub, frames, labels)
        wait_for(lambda: status.latest and status.latest["training_steps"] >= 10, 300.0, what="training steps")
        proc.send_signal(signum)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out[-3000:]
    assert "checkpoint saved to" in out and "Traceback" not in out, out[-3000:]
    assert ckpt.exists()

    # Restarted from it: ready and answering at once, then training on new keyframes.
    restored = ros["spinner"].add(OpenNerfNode(f"{name}_restored", parameter_overrides=[
        Parameter(k, value=v) for k, v in {**SMALL, "load_checkpoint": str(ckpt), "min_keyframes": 4}.items()]))
    try:
        assert restored.ready
        loaded = restored.engine.step_count
        assert loaded >= 10
        client = harness.create_client(Query, f"/{name}_restored/query")
        res = call(client, Query.Request(text="mug"), timeout=60.0)
        # Answered (a field of a few steps may not find the mug: found is then false, with an empty box).
        assert res.success, res.message
        assert res.found or (res.num_points == 0 and res.box_size.x == 0.0)
        # A new publisher: messages sent before it has matched the restored node's subscriptions are lost.
        again = ScenePublisher(harness)
        wait_for(lambda: all(pub.get_subscription_count() for pub in (again.image, again.pose, again.objects)), 60.0,
                 what="the restored node's subscriptions")
        feed(again, frames[::2], labels, offset_ns=100_000_000_000)
        try:
            wait_for(lambda: len(restored.engine.store) >= 4, 240.0, what="new keyframes")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; the restored node's status: {restored.status()}") from None
        wait_for(lambda: restored.engine.step_count > loaded + 5, 240.0, what="training to go on")
        assert call(client, Query.Request(text="bowl"), timeout=60.0).success
    finally:
        restored.shutdown()
        ros["spinner"].executor.remove_node(restored)
        restored.destroy_node()
