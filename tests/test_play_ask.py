"""`opennerf play` publishes a bag with its stamps (and the pose from /tf); `opennerf ask` prints and writes a query.

Both commands run as real subprocesses; the test's own rclpy node listens (play) or serves a Query (ask).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers_ros import Spinner, init_ros, wait_for

DOMAIN_ID = 76
"""This module's ROS domain."""

import rclpy  # noqa: E402

import msg_adapters  # noqa: E402
from opennerf_core.scenes import SceneConfig, generate_frames  # noqa: E402
from ros2_opennerf.bag_writer import write_scene_bag  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def opennerf(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", *argv], cwd=REPO, env=dict(os.environ),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def ros():
    init_ros(DOMAIN_ID)
    spinner = Spinner(num_threads=2)
    node = spinner.add(rclpy.create_node("play_ask_test"))
    yield node
    spinner.shutdown()
    rclpy.try_shutdown()


@pytest.fixture(scope="module")
def scene_bag(tmp_path_factory):
    frames, labels = generate_frames(SceneConfig(num_frames=5, width=48, height=36))
    frames = list(frames)
    path = tmp_path_factory.mktemp("bag") / "scene.mcap"
    write_scene_bag(path, frames, labels, progress=False)
    return path, frames, labels


def test_play_publishes_stamped_messages_and_pose_from_tf(ros, scene_bag):
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    path, frames, labels = scene_bag
    got: dict[str, list] = {"image": [], "pose": [], "tf_pose": [], "labels": []}
    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    subs = [
        ros.create_subscription(Image, "/camera/image_raw", got["image"].append, reliable),
        ros.create_subscription(PoseStamped, "/camera/pose", got["pose"].append, reliable),
        ros.create_subscription(PoseStamped, "/camera/pose_tf", got["tf_pose"].append, reliable),
        ros.create_subscription(String, "/opennerf/gt/labels", got["labels"].append, latched),
    ]
    # --wait 10: discovery between two fresh processes took over play's default 2 s here once in a few runs (Fast
    # DDS announces again only seconds later when its first announcements are missed); nothing arrived at all.
    proc = opennerf("play", str(path), "--rate", "4", "--pose-from-tf", "world", "--pose-topic", "/camera/pose_tf",
                    "--wait", "10")
    assert proc.returncode == 0, proc.stderr
    assert "/tf (tf2_msgs/msg/TFMessage is not installed here)" in proc.stdout  # said, not silently dropped
    try:
        wait_for(lambda: len(got["image"]) == 5 and len(got["tf_pose"]) == 5, 10.0, what="all images and poses")
    except AssertionError as exc:
        counts = {k: len(v) for k, v in got.items()}
        raise AssertionError(f"{exc}: received {counts}; play printed {proc.stdout!r}") from None
    stamps = [msg_adapters.stamp_to_ns(m.header.stamp) for m in got["image"]]
    assert stamps == [f.stamp_ns for f in frames]
    np.testing.assert_array_equal(msg_adapters.image_to_rgb(got["image"][2]), frames[2].rgb)
    assert got["labels"] and json.loads(got["labels"][0].data)["objects"]
    # The pose chained and interpolated from /tf + /tf_static equals the recorded optical-frame pose.
    for tf_msg, pose_msg, frame in zip(got["tf_pose"], got["pose"], frames, strict=True):
        assert tf_msg.header.frame_id == "world"
        assert msg_adapters.stamp_to_ns(tf_msg.header.stamp) == frame.stamp_ns
        np.testing.assert_allclose(msg_adapters.pose_stamped_to_matrix(tf_msg), frame.pose_c2w, atol=1e-6)
        np.testing.assert_allclose(msg_adapters.pose_stamped_to_matrix(pose_msg), frame.pose_c2w, atol=1e-9)
    for s in subs:
        ros.destroy_subscription(s)


def test_play_loop_shifts_the_stamps_of_each_pass(ros, scene_bag):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    path, frames, _ = scene_bag
    got = []
    sub = ros.create_subscription(Image, "/camera/image_raw", got.append,
                                  QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    proc = opennerf("play", str(path), "--rate", "4", "--loop", "3", "--topics", "/camera/image_raw", "--wait", "10")
    assert proc.returncode == 0, proc.stderr
    try:
        wait_for(lambda: len(got) == 15, 10.0, what="three passes of images")
    except AssertionError as exc:
        stamps = [msg_adapters.stamp_to_ns(m.header.stamp) for m in got]
        raise AssertionError(f"{exc}: received {len(got)}, stamps {stamps}; play printed {proc.stdout!r}") from None
    stamps = [msg_adapters.stamp_to_ns(m.header.stamp) for m in got]
    first = [f.stamp_ns for f in frames]
    period = stamps[5] - stamps[0]
    assert stamps[:5] == first and all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert stamps[5:10] == [s + period for s in first] and stamps[10:] == [s + 2 * period for s in first]
    np.testing.assert_array_equal(msg_adapters.image_to_rgb(got[7]), frames[2].rgb)  # pixels unchanged
    ros.destroy_subscription(sub)
    proc = opennerf("play", str(path), "--loop", "-1")
    assert proc.returncode == 2 and "--loop -1" in proc.stderr


def test_play_refuses_bad_arguments(scene_bag):
    proc = opennerf("play", str(scene_bag[0]), "--rate", "0")
    assert proc.returncode == 2 and "--rate 0" in proc.stderr
    proc = opennerf("play", str(scene_bag[0]), "--pose-from-tf", "nowhere")
    assert proc.returncode == 2 and "nowhere" in proc.stderr


def fake_query_service(node, name: str):
    """A Query service that answers 'mug' with a known cloud and image, and refuses anything else."""
    from geometry_msgs.msg import Point

    from opennerf_interfaces.srv import Query

    xyz = np.array([[0.1, 0.2, 0.8], [0.12, 0.2, 0.8], [0.1, 0.22, 0.85]], np.float32)

    def answer(request, response):
        if request.text != "mug":
            response.success, response.message = False, f"no {request.text!r} here"
            return response
        response.success, response.message = True, "3 points"
        response.cloud = msg_adapters.pointcloud2_from_arrays(xyz, np.full((3, 3), 200, np.uint8),
                                                              np.array([0.9, 0.8, 0.7], np.float32), "world")
        response.num_points = 3
        response.centroid.x, response.centroid.y, response.centroid.z = (float(v) for v in xyz.mean(0))
        response.box_size.x = 0.05
        response.max_relevancy, response.level_used = 0.9, "object"
        response.found, response.score = True, 0.71
        response.candidate_centroids = [Point(x=1.0, y=2.0, z=0.5)]
        response.candidate_scores = [0.42]
        if request.render_image:
            rel = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
            response.relevancy = msg_adapters.numpy_to_image(rel, "32FC1")
            response.overlay = msg_adapters.numpy_to_image(np.zeros((3, 4, 3), np.uint8), "rgb8")
        return response

    return node.create_service(Query, name, answer), xyz


def test_ask_prints_json_and_writes_outputs(ros, tmp_path):
    from opennerf_core.outputs import read_ply

    service, xyz = fake_query_service(ros, "/fake/query")
    proc = opennerf("ask", "mug", "--service", "/fake/query", "--out", str(tmp_path), "--timeout", "20")
    assert proc.returncode == 0, proc.stderr
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(line) == {"success", "message", "found", "score", "num_points", "centroid", "box_pose", "box_size",
                         "max_relevancy", "level_used", "candidates"}
    assert line["success"] and line["num_points"] == 3 and line["level_used"] == "object"
    assert line["found"] is True and line["score"] == pytest.approx(0.71)
    assert line["candidates"] == [{"centroid": [1.0, 2.0, 0.5], "score": pytest.approx(0.42)}]
    np.testing.assert_allclose(line["centroid"], xyz.mean(0), atol=1e-6)
    cloud = read_ply(tmp_path / "cloud.ply")
    np.testing.assert_allclose(cloud["xyz"], xyz, atol=1e-6)
    assert (tmp_path / "relevancy.png").is_file() and (tmp_path / "overlay.png").is_file()

    refused = opennerf("ask", "spoon", "--service", "/fake/query", "--timeout", "20")
    assert refused.returncode == 1 and json.loads(refused.stdout)["message"] == "no 'spoon' here"
    ros.destroy_service(service)


def test_ask_without_a_service_fails_clearly():
    proc = opennerf("ask", "mug", "--service", "/nobody/query", "--timeout", "1")
    assert proc.returncode == 2 and "/nobody/query not available" in proc.stderr


def test_play_skips_a_message_the_middleware_refuses(capsys):
    """A reliable writer whose history stays full on an overloaded machine raises "cannot publish data": playback
    counts it, warns once per topic and goes on (the soak's player died of it at minute 19)."""
    from rclpy._rclpy_pybind11 import RCLError

    from ros2_opennerf.commands.play import publish

    class Refusing:
        def __init__(self):
            self.calls = 0

        def publish(self, msg):
            self.calls += 1
            if self.calls % 2:
                raise RCLError("Failed to publish: cannot publish data")

    pub, failed = Refusing(), {}
    sent = [publish(pub, object(), "/camera/image_raw", failed, quiet=False) for _ in range(4)]
    assert sent == [False, True, False, True] and failed == {"/camera/image_raw": 2}
    assert capsys.readouterr().err.count("cannot publish data") == 1
