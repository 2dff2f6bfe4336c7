"""The live node in process: real rclpy publishers feed a generated scene, real service clients query it.

One node is trained once for the module (24 frames of 160x120, 300 steps at a small field resolution); the tests then
query it, feed it every kind of bad input, refuse bad parameters, and restart a second node from its checkpoint.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import threading
import time

import numpy as np
import pytest

from tests.helpers_ros import ScenePublisher, Spinner, StatusListener, call, init_ros, wait_for

DOMAIN_ID = 70
"""This module's ROS domain."""

import rclpy  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from opennerf_core.scenes import (  # noqa: E402
    SceneConfig,
    build_scene,
    generate_frames,
    object_contains,
    scene_summary,
)
from ros2_opennerf.node import PARAMETERS, NodeConfigError, OpenNerfNode, parameter_defaults  # noqa: E402

STEPS = 300
QUERIED = {"mug": 3, "bowl": 5, "soccer ball": 6, "book": 7, "traffic cone": 8}
"""Query text -> ground-truth object id of the demo scene (seed 0)."""
MARGIN = 0.02
"""Metres: a returned point within this of the object's surface counts as on it."""


def node_parameters(**extra) -> list[Parameter]:
    # min_keyframes 24: training starts once every frame is a keyframe, so the field does not depend on how the
    # frames' arrival interleaves with training steps (the same field on a busy CI machine as on a quiet one).
    # worker_nice 0: on a CPU shared with other work, niced workers get almost none of it (the default, 10, is
    # tested on a node of its own below); keyframe_queue_size 64: none of the 24 frames is dropped on a slow CPU.
    values = dict(min_keyframes=24, keyframe_queue_size=64, max_train_steps=STEPS, ready_steps=STEPS,
                  field_resolution=64, embed_resolution=64, rays_per_step=1024, torch_threads=1, worker_nice=0)
    values.update(extra)
    return [Parameter(k, value=v) for k, v in values.items()]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    init_ros(DOMAIN_ID)
    spinner = Spinner()
    tmp = tmp_path_factory.mktemp("node")
    node = spinner.add(OpenNerfNode(parameter_overrides=node_parameters(
        checkpoint_path=str(tmp / "checkpoint.safetensors"), max_image_pixels=200 * 200)))
    harness = spinner.add(rclpy.create_node("harness"))
    status = StatusListener(harness, "/opennerf/status")
    pub = ScenePublisher(harness)
    from opennerf_interfaces.srv import Query

    client = harness.create_client(Query, "/opennerf/query")
    frames, labels = generate_frames(SceneConfig(num_frames=24, width=160, height=120))
    frames = list(frames)
    wait_for(lambda: node._image_sub is not None and node._pose_sub is not None, 20.0, what="topic discovery")
    pub.publish_labels(labels)
    for f in frames:
        pub.publish_frame(f)
        time.sleep(0.08)
    # One more pose 1.5 s later: the newest stamp then passes max_wait_s, so the last images are decided.
    pub.publish_pose(frames[-1].pose_c2w, frames[-1].stamp_ns + 1_500_000_000)

    # A query while training runs: answered from a snapshot, and training goes on.
    during = wait_for(lambda: status.latest if status.latest and 0 < status.latest["training_steps"] else None,
                      900.0, what="training to start")
    query_during = call(client, Query.Request(text="mug"), timeout=300.0)
    wait_for(lambda: status.latest and status.latest["ready"], 1800.0, what="ready on ~/status")
    yield dict(node=node, harness=harness, spinner=spinner, status=status, pub=pub, client=client, frames=frames,
               labels=labels, scene=build_scene(0), tmp=tmp, during=during, query_during=query_during)
    spinner.shutdown()
    node.shutdown()
    rclpy.try_shutdown()


def request(text: str, **fields):
    from opennerf_interfaces.srv import Query

    req = Query.Request(text=text)
    for k, v in fields.items():
        setattr(req, k, v)
    return req


def best_view(frames, oid: int):
    """The frame in which object ``oid`` covers the most pixels."""
    return max(frames, key=lambda f: int(np.count_nonzero(f.gt_objects == oid)))


def view_fields(frame) -> dict:
    import msg_adapters

    return dict(render_image=True, camera=msg_adapters.intrinsics_to_camera_info(frame.K, frame.width, frame.height),
                view_pose=msg_adapters.matrix_to_pose(frame.pose_c2w))


def test_status_reports_progress_and_query_during_training(world):
    s = world["status"].latest
    assert s["ready"] and s["training_steps"] == STEPS
    assert s["frames_received"] == 24 and s["keyframes"] == 24  # every frame moved > 5 cm
    assert s["objects_tracked"] >= 8 and math.isfinite(s["loss"])
    assert world["query_during"].success, world["query_during"].message
    assert world["during"]["training_steps"] < STEPS  # that query ran while training was under way


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are a Linux feature")
def test_worker_threads_run_nicer_than_the_executor(world):
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    nice = OpenNerfNode("opennerf_nice", parameter_overrides=node_parameters(
        worker_nice=10, image_topic="/nice/image", camera_info_topic="/nice/camera_info", pose_topic="/nice/pose",
        depth_topic="", gt_objects_topic="", gt_parts_topic="", labels_topic=""))
    try:
        expected = {"opennerf-2d": min(19, base + 10), "opennerf-train": min(19, base + 10)}

        def workers():
            found = {w.name: os.getpriority(os.PRIO_PROCESS, w.native_id) for w in nice._workers}
            return found if found == expected else None

        wait_for(workers, 10.0, what="the workers' nice values")
        assert {w.name: os.getpriority(os.PRIO_PROCESS, w.native_id) for w in world["node"]._workers} == {
            "opennerf-2d": base, "opennerf-train": base}  # worker_nice 0
    finally:
        nice.shutdown()
        nice.destroy_node()


def test_sensor_subscriptions_follow_the_publishers_reliability(world):
    """sensor_reliability auto: the test's publishers are reliable, so the node subscribes reliably (best-effort
    delivery of large images over DDS drops many of them); a best-effort camera would get best effort."""
    from rclpy.qos import ReliabilityPolicy

    for topic in ("/camera/image_raw", "/camera/depth", "/camera/camera_info", "/opennerf/gt/objects"):
        subs = [i for i in world["harness"].get_subscriptions_info_by_topic(topic) if i.node_name == "opennerf"]
        assert subs and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in subs), topic


def test_queries_segment_the_right_objects(world):
    import msg_adapters

    node, scene, frames = world["node"], world["scene"], world["frames"]
    cloud = node.engine.snapshot().points
    centres = {oid: info.centre for oid, info in scene_summary(scene).items()}
    report, peaks = {}, {}
    for text, oid in QUERIED.items():
        frame = best_view(frames, oid)
        res = call(world["client"], request(text, **view_fields(frame)))
        assert res.success, res.message
        pts = msg_adapters.pointcloud2_to_arrays(res.cloud)["xyz"].astype(np.float64)
        assert res.num_points == len(pts) > 0 and res.cloud.header.frame_id == "world"
        precision = float(object_contains(scene, oid, pts, margin=MARGIN).mean())
        on_object = {tuple(p) for p in cloud[object_contains(scene, oid, cloud, margin=0.005)].astype(np.float32)}
        returned = {tuple(p) for p in pts.astype(np.float32)}
        recall = len(on_object & returned) / max(len(on_object), 1)
        report[text] = (round(precision, 3), round(recall, 3))
        # The box contains the object's centre.
        R = msg_adapters.pose_to_matrix(res.box_pose)
        local = R[:3, :3].T @ (centres[oid] - R[:3, 3])
        half = np.array([res.box_size.x, res.box_size.y, res.box_size.z]) / 2
        assert np.all(np.abs(local) <= half + MARGIN), (text, local, half)
        # The relevancy image peaks on the object.
        rel = msg_adapters.image_to_numpy(res.relevancy)
        assert res.relevancy.encoding == "32FC1" and rel.shape == (frame.height, frame.width)
        # Within 2 pixels: the hottest point may lie on the object's outline, in a pixel whose centre ray just misses
        # the object, and its 3x3 splat footprint reaches one pixel further.
        v, u = np.unravel_index(int(np.nanargmax(rel)), rel.shape)
        near = frame.gt_objects[max(v - 2, 0): v + 3, max(u - 2, 0): u + 3]
        peaks[text] = bool(oid in near)
        assert res.overlay.encoding == "rgb8" and res.overlay.width == frame.width
    print("precision, recall per query:", report, "relevancy image peaks on the object:", peaks)
    # With the simulator's modality gap and SAM's failures (its defaults since issue 11) one of the five may peak
    # beside its object (the mug's on the table next to it).
    assert sum(peaks.values()) >= len(peaks) - 1, peaks
    # With the simulator's modality gap and SAM's failures (its defaults since issue 11) the 300-step field of this
    # module segments four of the five well (precision >= 0.98, recall 0.73-0.88 measured); the mug, small and
    # beside the table, may take table points (precision 0.31 measured). Issue 11's benchmarks track the quality.
    good = [t for t, (precision, recall) in report.items() if precision >= 0.8 and recall >= 0.5]
    assert len(good) >= len(report) - 1, report


def test_results_are_published_latched(world):
    from sensor_msgs.msg import PointCloud2

    import msg_adapters
    from ros2_opennerf.node import _latched

    got = []
    late = world["harness"].create_subscription(PointCloud2, "/opennerf/segmented_cloud", got.append, _latched())
    res = call(world["client"], request("bowl"))
    wait_for(lambda: got, 10.0, what="the latched cloud")
    arrays = msg_adapters.pointcloud2_to_arrays(got[-1])
    assert {f.name for f in got[-1].fields} >= {"x", "y", "z", "rgb", "relevancy"}
    assert len(arrays["xyz"]) == res.num_points
    world["harness"].destroy_subscription(late)


def test_bad_inputs_warn_and_node_keeps_answering(world):
    from geometry_msgs.msg import PoseStamped

    import msg_adapters

    node, pub, frames = world["node"], world["pub"], world["frames"]
    keyframes_before = len(node.engine.store)
    first, last = frames[0], frames[-1]
    base = last.stamp_ns + 5_000_000_000
    S = 1_000_000_000
    n_warn = len(node.warnings)

    # Unsupported encoding.
    bad = msg_adapters.numpy_to_image(last.rgb, "rgb8", base, "camera_optical_frame")
    bad.encoding = "yuv422_yuy2"
    pub.image.publish(bad)
    # NaN pose, zero quaternion, pose in another frame.
    nan_pose = np.array(last.pose_c2w)
    nan_pose[0, 3] = np.nan
    msg = PoseStamped()
    msg_adapters.poses.fill_header(msg.header, base, "world")
    msg.pose.position.x = float("nan")
    pub.pose.publish(msg)
    zero_q = PoseStamped()
    msg_adapters.poses.fill_header(zero_q.header, base, "world")
    zero_q.pose.orientation.w = 0.0
    pub.pose.publish(zero_q)
    pub.publish_pose(last.pose_c2w, base, frame_id="map")
    # An image older than everything (out of order, far before the pose buffer).
    pub.publish_image(first.rgb, first.stamp_ns - 10 * S)
    # An image size change (with its own camera_info and pose).
    small = first.rgb[::2, ::2].copy()
    pub.publish_info(first.K * np.array([[0.5], [0.5], [1.0]]), 80, 60, base + S)
    pub.publish_pose(last.pose_c2w, base + S)
    pub.publish_image(small, base + S)
    # An image far from any pose (poses at base + 1 s and base + 3 s, max_pose_gap_s 0.5).
    pub.publish_info(first.K, 160, 120, base + 2 * S)
    pub.publish_image(first.rgb, base + int(1.9 * S))
    pub.publish_pose(last.pose_c2w, base + 3 * S)
    pub.publish_pose(last.pose_c2w, base + 5 * S)

    expected = {
        "yuv422_yuy2": "unsupported encoding",
        "is NaN or zero-norm": "zero quaternion",
        "expected fixed_frame 'world'": "pose frame",
        "older than the previous": "out-of-order image",
        "older than the pose buffer": "image before the pose buffer",
        "size 80x60": "image size change",
        "gap between poses too large": "image far from any pose",
    }

    def seen():
        text = "\n".join(list(node.warnings)[n_warn:])
        return all(k in text for k in expected) or None

    try:
        wait_for(seen, 20.0, what="a warning for every bad input")
    except AssertionError:
        text = "\n".join(list(node.warnings)[n_warn:])
        missing = [v for k, v in expected.items() if k not in text]
        raise AssertionError(f"no warning for {missing}; warnings:\n{text}") from None
    assert any("invalid pose" in w for w in node.warnings)  # the NaN position

    # Bad queries: a failed response naming the field.
    client = world["client"]
    from sensor_msgs.msg import CameraInfo

    for req, needle in (
        (request(""), "text is empty"),
        (request("x" * 1000), "at most 500"),
        (request("mug", level="banana"), "level"),
        (request("mug", threshold=float("nan")), "threshold"),
        (request("mug", camera=CameraInfo(width=160, height=120)), "camera.k"),
        (request("mug", negatives=[""]), "negatives"),
    ):
        res = call(client, req)
        assert not res.success and needle in res.message, (needle, res.message)
    zero = msg_adapters.matrix_to_pose(np.eye(4))
    zero.orientation.w = 0.0
    res = call(client, request("mug", camera=msg_adapters.intrinsics_to_camera_info(first.K, 160, 120),
                               view_pose=zero))
    assert not res.success and "view_pose" in res.message

    # Still answering, nothing lost.
    res = call(client, request("mug"))
    assert res.success and res.num_points > 0
    assert len(node.engine.store) >= keyframes_before
    pub.publish_info(first.K, 160, 120, base + 6 * S)  # leave the camera as it was


def test_a_malformed_message_of_every_subscribed_kind_is_counted_and_the_node_answers(world):
    """One malformed message per subscribed topic: each is refused at the edge and counted under ``rejected`` by
    reason in ~/status; the node stays up and answers a query afterwards."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String

    import msg_adapters

    node, pub, status = world["node"], world["pub"], world["status"]
    stamp = world["frames"][-1].stamp_ns + 100_000_000_000
    before = dict(node.status()["rejected"])
    bad_encoding = msg_adapters.numpy_to_image(world["frames"][0].rgb, "rgb8", stamp, "camera_optical_frame")
    bad_encoding.encoding = "yuv422_yuy2"
    pub.image.publish(bad_encoding)
    too_large = Image(height=300, width=300, encoding="rgb8", step=900)  # no data needed: refused by its size
    too_large.header.stamp.sec = stamp // 1_000_000_000
    pub.image.publish(too_large)
    info = msg_adapters.intrinsics_to_camera_info(world["frames"][0].K, 160, 120, stamp_ns=stamp)
    info.k = [float("nan")] * 9
    pub.info.publish(info)
    info = CameraInfo(width=160, height=120, k=[0.0, 0, 80, 0, 0.0, 60, 0, 0, 1])  # an uncalibrated camera
    pub.info.publish(info)
    pose = PoseStamped()
    msg_adapters.poses.fill_header(pose.header, stamp, "world")
    pose.pose.position.x = float("inf")
    pub.pose.publish(pose)
    pub.labels.publish(String(data='{"parts": []}'))  # killed the node before it was checked
    depth = Image(height=120, width=160, encoding="rgb8", step=480, data=bytes(160 * 120 * 3))
    pub.depth.publish(depth)
    pub.objects.publish(Image(height=120, width=160, encoding="bgr8", step=480, data=bytes(160 * 120 * 3)))
    pub.parts.publish(Image(height=120, width=160, encoding="16UC1", step=320, data=bytes(100)))  # short data
    expected = {"image encoding": 1, "image too large": 1, "camera_info": 2, "invalid pose": 1, "labels": 1,
                "depth encoding": 1, "gt objects encoding": 1, "gt parts encoding": 1}

    def counted():
        latest = status.latest or {}
        rejected = latest.get("rejected", {})
        return all(rejected.get(k, 0) - before.get(k, 0) >= n for k, n in expected.items()) or None

    try:
        wait_for(counted, 30.0, what="every rejection on ~/status")
    except AssertionError:
        raise AssertionError(f"rejected before {before}, now {(status.latest or {}).get('rejected')}") from None
    assert "internal error" not in status.latest["rejected"]
    res = call(world["client"], request("mug"))
    assert res.success and res.num_points > 0, res.message
    assert node.context.ok()


def test_a_programming_error_in_a_callback_is_reported_once_per_site_and_counted(world):
    node = world["node"]
    before = node.status()["rejected"].get("internal error", 0)
    sites = len(node.error_sites)

    def broken(msg):
        return msg.no_such_field  # AttributeError: a bug, not a bad input

    callback = node.guarded("/test/topic", broken)
    for _ in range(3):
        callback(object())  # returns: nothing reaches the executor
    assert node.status()["rejected"]["internal error"] == before + 3
    assert len(node.error_sites) == sites + 1  # one traceback logged for the three
    site = next(s for s in node.error_sites if s[0] == "/test/topic")
    assert site[1] == "AttributeError" and site[2].endswith("test_node.py")


def test_a_query_whose_results_cannot_be_published_is_still_answered(world, monkeypatch):
    node = world["node"]
    before = node.status()["rejected"].get("internal error", 0)

    def broken(*args):
        raise RuntimeError("a publisher that fails")

    monkeypatch.setattr(node.visualization, "publish_answer", broken)
    res = call(world["client"], request("mug"))
    assert res.success and res.num_points > 0
    assert node.status()["rejected"]["internal error"] == before + 1
    assert any(s[0] == "~/query results" for s in node.error_sites)
    # The map cloud's timer is guarded like every other callback.
    assert node.visualization.timer.callback.__name__ == "guarded_refresh_map"


def test_bad_parameters_are_refused_with_a_reason(world):
    node = world["node"]
    results = node.set_parameters([Parameter("slop_s", value=-1.0)])
    assert not results[0].successful and "slop_s" in results[0].reason and "expected" in results[0].reason
    results = node.set_parameters([Parameter("query_mode", value="cosine")])
    assert not results[0].successful and "dot or pairwise" in results[0].reason
    results = node.set_parameters([Parameter("backend", value="onnx")])  # read-only after start
    assert not results[0].successful
    assert node.set_parameters([Parameter("keyframe_min_translation", value=0.1)])[0].successful
    assert node.selector.config.min_translation == 0.1
    # Through the real parameter service, too.
    from rcl_interfaces.msg import Parameter as ParamMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    cli = world["harness"].create_client(SetParameters, "/opennerf/set_parameters")
    req = SetParameters.Request(parameters=[ParamMsg(name="min_keyframes", value=ParameterValue(
        type=ParameterType.PARAMETER_INTEGER, integer_value=0))])
    res = call(cli, req)
    assert not res.results[0].successful and "min_keyframes" in res.results[0].reason
    # A bad value at start is refused with the reason, not a traceback deep in the engine.
    with pytest.raises(NodeConfigError, match="rays_per_step"):
        OpenNerfNode("opennerf_bad", parameter_overrides=[Parameter("rays_per_step", value=0)])


def test_config_yaml_lists_every_parameter_with_its_default():
    from pathlib import Path

    import yaml

    data = yaml.safe_load((Path(__file__).parents[1] / "config" / "opennerf.yaml").read_text())
    params = data["opennerf"]["ros__parameters"]
    assert params == parameter_defaults()
    assert all(p.description for p in PARAMETERS)


def test_checkpoint_restart_answers_the_same_at_once(world):
    from std_srvs.srv import Trigger

    import msg_adapters
    from opennerf_interfaces.srv import Query

    harness, spinner = world["harness"], world["spinner"]
    save = harness.create_client(Trigger, "/opennerf/save_checkpoint")
    res = call(save, Trigger.Request())
    assert res.success, res.message
    path = res.message
    # Beside it, the trajectory (TUM) of every keyframe: here all 24 frames, at their stamps and poses.
    from pathlib import Path

    from opennerf_core.sfm import read_tum

    stamps, poses = read_tum(Path(path).parent / "trajectory.tum")
    frames = {f.stamp_ns: f for f in world["frames"]}
    assert len(stamps) == 24
    for stamp, pose in zip(stamps, poses):
        frame = frames[min(frames, key=lambda s: abs(s * 1e-9 - stamp))]
        assert abs(frame.stamp_ns * 1e-9 - stamp) < 1e-6
        np.testing.assert_allclose(pose, frame.pose_c2w, atol=1e-5)
    before = call(world["client"], request("mug"))
    assert before.success

    # The restarted node listens elsewhere (and gets compressed images without camera_info: a bad input too).
    restored = spinner.add(OpenNerfNode("opennerf_restored", parameter_overrides=node_parameters(
        load_checkpoint=path, image_topic="/restored/image_raw", camera_info_topic="/restored/camera_info",
        pose_topic="/restored/pose", depth_topic="/restored/depth", gt_objects_topic="/restored/gt/objects",
        gt_parts_topic="/restored/gt/parts", gt_depth_topic="/restored/gt/depth", labels_topic="", min_keyframes=4,
        max_train_steps=0)))
    assert restored.ready
    loaded_step = restored.engine.step_count
    assert loaded_step == STEPS
    client = harness.create_client(Query, "/opennerf_restored/query")
    after = call(client, request("mug"))
    assert after.success and after.num_points == before.num_points
    a = msg_adapters.pointcloud2_to_arrays(before.cloud)
    b = msg_adapters.pointcloud2_to_arrays(after.cloud)
    np.testing.assert_allclose(a["xyz"], b["xyz"])
    np.testing.assert_allclose(a["relevancy"], b["relevancy"], rtol=1e-5, atol=1e-6)
    assert after.level_used == before.level_used

    # Missing camera_info on the restored node's topics: warned, and it keeps answering.
    pub = ScenePublisher(harness, prefix="/restored", gt_prefix="/restored/gt", compressed=True)
    frame = world["frames"][3]
    wait_for(lambda: restored._image_sub is not None and restored._pose_sub is not None, 20.0,
             what="compressed image discovery")
    for k in range(3):
        stamp = frame.stamp_ns + k * 700_000_000
        pub.publish_pose(frame.pose_c2w, stamp)
        pub.publish_image(frame.rgb, stamp)
    wait_for(lambda: any("no camera_info" in w for w in restored.warnings), 20.0, what="a no camera_info warning")
    assert restored._image_topic == "/restored/image_raw/compressed"
    assert call(client, request("mug")).success

    # New keyframes: the restored node goes on training with them (its step count continues from the checkpoint's).
    frames = world["frames"]
    base = frames[-1].stamp_ns + 200_000_000_000
    for k, f in enumerate(frames[::4]):
        pub.publish_frame(dataclasses.replace(f, stamp_ns=base + k * 100_000_000))
        time.sleep(0.1)
    pub.publish_pose(frames[-1].pose_c2w, base + 2_000_000_000)
    wait_for(lambda: len(restored.engine.store) >= 4, 240.0, what="new keyframes in the restored node")
    wait_for(lambda: restored.engine.step_count > loaded_step + 5, 240.0, what="training to go on")
    res = call(client, request("mug"))
    assert res.success and res.num_points > 0

    # A frame whose depth image was lost while the depth stream runs is no keyframe candidate (the next frame with
    # depth is): counted, not warned; frames with their depth never are.
    import msg_adapters
    from ros2_opennerf.node.ingest import DEPTH_UNMATCHED_NS

    f, depth_topic = frames[10], "/restored/depth"
    lost = base + 3_000_000_000

    def depth_at(stamp: int) -> None:
        pub.publish_pose(f.pose_c2w, stamp)
        pub.depth.publish(msg_adapters.numpy_to_image(f.depth.astype(np.float32), "32FC1", stamp))

    pub.publish_frame(dataclasses.replace(f, stamp_ns=lost, depth=None))
    depth_at(lost + 500_000_000)
    wait_for(lambda: restored.status()["keyframes_skipped_without_depth"] >= 1, 30.0,
             what="the frame without its depth skipped")
    assert restored.status()["keyframes_skipped_without_depth"] == 1
    assert all(kf.frame.depth is not None for kf in restored.engine.store.keyframes)
    assert not any(f"had a {depth_topic} image within slop_s" in w for w in restored.warnings)
    # Depth stamped 50 ms after each image (slop_s 20 ms): past DEPTH_UNMATCHED_NS of stamps since the last frame
    # matched to a depth image, frames go on without depth, with a warning.
    since = lost - restored.assembler.depth_unmatched_ns(lost)  # the last frame with depth
    stamps = [lost + 600_000_000 + k * 500_000_000 for k in range(12)]
    for stamp in stamps:
        pub.publish_frame(dataclasses.replace(f, stamp_ns=stamp, depth=None))
        depth_at(stamp + 50_000_000)
        time.sleep(0.05)
    wait_for(lambda: any(f"had a {depth_topic} image within slop_s" in w for w in restored.warnings) or None, 30.0,
             what="a warning that depth never matches")
    waited = sum(1 for stamp in stamps if stamp - since <= DEPTH_UNMATCHED_NS)
    assert 0 < waited < len(stamps)
    assert restored.status()["keyframes_skipped_without_depth"] == 1 + waited
    # Frames without their depth image brought the annotations' ground-truth depth (the simulated backend's 3D).
    wait_for(lambda: restored.assembler.stats().received["gt_depth"] >= len(stamps) + 1, 20.0,
             what="the ground-truth depth images received")
    restored.shutdown()


def test_malformed_compressed_images_tf_and_odometry_are_counted_and_the_node_answers(world):
    """The streams the world node does not subscribe: CompressedImage, Odometry and (where tf2_msgs is installed;
    not in this project's venv, where the node says so and takes poses from a topic) /tf and /tf_static. Each on a
    node restarted from the world's checkpoint, sent malformed messages of each kind: each counts them in ~/status
    by reason, logs no internal error, stays up and answers a query."""
    import importlib.util

    from geometry_msgs.msg import TransformStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CompressedImage
    from std_srvs.srv import Trigger

    import msg_adapters
    from opennerf_interfaces.srv import Query

    harness, spinner = world["harness"], world["spinner"]
    res = call(harness.create_client(Trigger, "/opennerf/save_checkpoint"), Trigger.Request())
    assert res.success, res.message
    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    stamp = world["frames"][-1].stamp_ns + 300_000_000_000
    with_tf = importlib.util.find_spec("tf2_msgs") is not None

    def restored(name: str, **topics):
        return spinner.add(OpenNerfNode(name, parameter_overrides=node_parameters(
            load_checkpoint=res.message, camera_info_topic=f"/{name}/camera_info", depth_topic="",
            gt_objects_topic="", gt_parts_topic="", labels_topic="", max_train_steps=0, max_image_pixels=200 * 200,
            **topics)))

    def answers_and_counts(node, expected: dict) -> None:
        def counted():
            rejected = node.status()["rejected"]
            return all(rejected.get(k, 0) >= n for k, n in expected.items()) or None

        try:
            wait_for(counted, 30.0, what=f"{node.get_name()}'s rejections")
        except AssertionError:
            raise AssertionError(f"{node.get_name()} rejected {node.status()['rejected']}, "
                                 f"expected {expected}") from None
        assert "internal error" not in node.status()["rejected"]
        answer = call(harness.create_client(Query, f"/{node.get_name()}/query"), request("mug"))
        assert answer.success and answer.num_points > 0, answer.message
        assert node.context.ok()

    # Compressed images; poses from TF where it can be subscribed.
    node = restored("opennerf_cmp", image_topic="/opennerf_cmp/image_raw",
                    pose_topic="" if with_tf else "/opennerf_cmp/pose")
    image = harness.create_publisher(CompressedImage, "/opennerf_cmp/image_raw/compressed", reliable)
    wait_for(lambda: node._image_sub is not None, 20.0, what="compressed image discovery")
    garbage = CompressedImage(format="jpeg", data=b"\xff\xd8 not a jpeg")
    msg_adapters.poses.fill_header(garbage.header, stamp, "camera_optical_frame")
    image.publish(garbage)
    bomb = msg_adapters.numpy_to_compressed(np.zeros((240, 240, 3), np.uint8), "png", stamp_ns=stamp,
                                            frame_id="camera_optical_frame")  # 57,600 pixels > max 40,000
    image.publish(bomb)
    expected = {"image encoding": 1, "image too large": 1}
    if with_tf:
        from tf2_msgs.msg import TFMessage

        def transform(x: float, qw: float) -> TransformStamped:
            t = TransformStamped()
            msg_adapters.poses.fill_header(t.header, stamp, "world")
            t.child_frame_id = "camera_optical_frame"
            t.transform.translation.x, t.transform.rotation.w = x, qw
            return t

        static = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
        harness.create_publisher(TFMessage, "/tf", reliable).publish(
            TFMessage(transforms=[transform(float("nan"), 1.0)]))
        harness.create_publisher(TFMessage, "/tf_static", static).publish(
            TFMessage(transforms=[transform(0.0, 0.0)]))  # a zero quaternion
        expected["invalid transform"] = 2
    answers_and_counts(node, expected)

    # Poses from Odometry.
    odo_node = restored("opennerf_odom", image_topic="/opennerf_odom/image_raw", pose_topic="/opennerf_odom/odom")
    odom = harness.create_publisher(Odometry, "/opennerf_odom/odom", reliable)
    wait_for(lambda: odo_node._pose_sub is not None, 20.0, what="odometry discovery")

    def odometry(frame: str, child: str, x: float = 0.0) -> Odometry:
        msg = Odometry()
        msg_adapters.poses.fill_header(msg.header, stamp, frame)
        msg.child_frame_id, msg.pose.pose.position.x, msg.pose.pose.orientation.w = child, x, 1.0
        return msg

    odom.publish(odometry("world", "camera_optical_frame", float("inf")))
    odom.publish(odometry("map", "camera_optical_frame"))  # not the fixed frame
    odom.publish(odometry("world", "base_link"))  # a child frame nothing maps to the camera
    answers_and_counts(odo_node, {"invalid pose": 1, "pose frame": 1, "odometry frame": 1})
    node.shutdown()
    odo_node.shutdown()
