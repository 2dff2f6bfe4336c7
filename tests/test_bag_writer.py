"""The demo bag, read back by readers that are not the project's own: ``rosbags`` (decodes every message with
the bag's own schemas) and ``mcap``'s reader (rosbag2 record layout)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from PIL import Image
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation, Slerp

from opennerf_core.scenes import SceneConfig, generate_frames
from opennerf_core.types import SceneLabels
from ros2_opennerf.bag_writer import LINK_T_OPTICAL, restamp, tf_samples_around, write_scene_bag

CONFIG = SceneConfig(num_frames=6, width=64, height=48)


def scene_frames(config: SceneConfig = CONFIG):
    frames, labels = generate_frames(config)
    return list(frames), labels


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    frames, labels = scene_frames()
    path = tmp_path_factory.mktemp("bag") / "scene.mcap"
    summary = write_scene_bag(path, frames, labels, progress=False)
    return path, summary, frames, labels


def read_all(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log time, decoded message)] through rosbags' reader and its typestore."""
    out: dict[str, list] = {}
    with AnyReader([path]) as reader:
        for conn, stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append((stamp, reader.deserialize(raw, conn.msgtype)))
    return out


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def matrix(translation, rotation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([rotation.x, rotation.y, rotation.z, rotation.w]).as_matrix()
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


def image_array(msg) -> np.ndarray:
    dtype, channels = {"rgb8": (np.uint8, 3), "32FC1": (np.float32, 1), "16UC1": (np.uint16, 1)}[msg.encoding]
    assert msg.is_bigendian == 0
    assert msg.step == msg.width * channels * np.dtype(dtype).itemsize
    arr = np.frombuffer(bytes(msg.data), dtype=np.dtype(dtype).newbyteorder("<")).reshape(msg.height, msg.width, -1)
    return arr[..., 0] if channels == 1 else arr


def test_every_topic_decodes_with_expected_counts(written):
    path, summary, frames, _ = written
    msgs = read_all(path)
    n = len(frames)
    expected = {
        "/camera/image_raw": n,
        "/camera/camera_info": n,
        "/camera/depth": n,
        "/camera/pose": n,
        "/opennerf/gt/objects": n,
        "/opennerf/gt/parts": n,
        "/opennerf/gt/labels": 1,
        "/tf": 3 * n - 1,
        "/tf_static": 1,
    }
    assert {t: len(m) for t, m in msgs.items()} == expected
    assert summary.message_counts == expected and summary.num_frames == n
    for topic, entries in msgs.items():
        times = [t for t, _ in entries]
        assert times == sorted(times), topic
        if topic not in ("/tf", "/tf_static", "/opennerf/gt/labels"):
            assert [stamp_ns(m.header) for _, m in entries] == [f.stamp_ns for f in frames]


def test_images_equal_the_frames(written):
    path, _, frames, labels = written
    msgs = read_all(path)
    for i, frame in enumerate(frames):
        rgb = msgs["/camera/image_raw"][i][1]
        assert rgb.encoding == "rgb8" and rgb.header.frame_id == "camera_optical_frame"
        np.testing.assert_array_equal(image_array(rgb), frame.rgb)
        np.testing.assert_array_equal(image_array(msgs["/camera/depth"][i][1]), frame.depth)
        np.testing.assert_array_equal(image_array(msgs["/opennerf/gt/objects"][i][1]), frame.gt_objects)
        np.testing.assert_array_equal(image_array(msgs["/opennerf/gt/parts"][i][1]), frame.gt_parts)
        info = msgs["/camera/camera_info"][i][1]
        assert (info.width, info.height, info.distortion_model) == (64, 48, "plumb_bob")
        np.testing.assert_allclose(np.asarray(info.k).reshape(3, 3), frame.K)
        assert not np.any(np.asarray(info.d))
    text = msgs["/opennerf/gt/labels"][0][1].data
    parsed = SceneLabels.from_json(text)
    assert parsed.objects == labels.objects and parsed.parts == labels.parts


def test_tf_chain_at_image_stamps_equals_camera_pose(written):
    path, _, frames, _ = written
    msgs = read_all(path)
    (static,) = [m for _, m in msgs["/tf_static"]]
    (link_optical,) = static.transforms
    assert (link_optical.header.frame_id, link_optical.child_frame_id) == ("camera_link", "camera_optical_frame")
    T_link_optical = matrix(link_optical.transform.translation, link_optical.transform.rotation)
    np.testing.assert_allclose(T_link_optical, LINK_T_OPTICAL, atol=1e-12)

    tf_stamps, tf_poses = [], []
    for _, msg in msgs["/tf"]:
        (t,) = msg.transforms
        assert (t.header.frame_id, t.child_frame_id) == ("world", "camera_link")
        tf_stamps.append(stamp_ns(t.header))
        tf_poses.append(matrix(t.transform.translation, t.transform.rotation))
    tf_stamps = np.asarray(tf_stamps)
    image_stamps = [f.stamp_ns for f in frames]
    assert not set(tf_stamps.tolist()) & set(image_stamps), "no /tf sample may sit on an image stamp"
    assert tf_stamps[0] < image_stamps[0] and tf_stamps[-1] > image_stamps[-1]

    for (_, pose_msg), frame in zip(msgs["/camera/pose"], frames):
        assert pose_msg.header.frame_id == "world"
        T_pose = matrix(pose_msg.pose.position, pose_msg.pose.orientation)
        np.testing.assert_allclose(T_pose, frame.pose_c2w, atol=1e-9)
        # tf2-style lookup: lerp the translation and slerp the rotation between the bracketing samples.
        k = int(np.searchsorted(tf_stamps, frame.stamp_ns))
        t0, t1 = tf_stamps[k - 1], tf_stamps[k]
        alpha = (frame.stamp_ns - t0) / (t1 - t0)
        rots = Rotation.from_matrix(np.stack([tf_poses[k - 1][:3, :3], tf_poses[k][:3, :3]]))
        T_world_link = np.eye(4)
        T_world_link[:3, :3] = Slerp([0.0, 1.0], rots)([alpha]).as_matrix()[0]
        T_world_link[:3, 3] = (1 - alpha) * tf_poses[k - 1][:3, 3] + alpha * tf_poses[k][:3, 3]
        np.testing.assert_allclose(T_world_link @ T_link_optical, T_pose, atol=1e-9)
        # The bracketing samples are genuinely different poses (interpolation is exercised, not skipped).
        assert np.linalg.norm(tf_poses[k][:3, 3] - tf_poses[k - 1][:3, 3]) > 1e-3


def test_rosbag2_mcap_layout(written):
    path, _, _, _ = written
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "ros2"
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {s.name for s in summary.schemas.values()} >= {"sensor_msgs/msg/Image", "tf2_msgs/msg/TFMessage"}
    tf_schema = next(s for s in summary.schemas.values() if s.name == "tf2_msgs/msg/TFMessage").data.decode()
    assert "MSG: geometry_msgs/TransformStamped" in tf_schema and "MSG: std_msgs/Header" in tf_schema
    channels = {c.topic: c for c in summary.channels.values()}
    assert {c.message_encoding for c in channels.values()} == {"cdr"}
    static_qos = yaml.safe_load(channels["/tf_static"].metadata["offered_qos_profiles"])
    assert static_qos[0]["durability"] == "transient_local" and static_qos[0]["reliability"] == "reliable"
    assert yaml.safe_load(channels["/tf"].metadata["offered_qos_profiles"])[0]["durability"] == "volatile"
    info = yaml.safe_load(metadata["rosbag2"]["serialized_metadata"])
    assert info["storage_identifier"] == "mcap" and info["relative_file_paths"] == ["scene.mcap"]
    assert info["message_count"] == sum(summary.statistics.channel_message_counts.values())
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert counts["/tf"] == 17


def test_directory_bag_with_compressed_images_and_labels_repeat(tmp_path):
    config = SceneConfig(num_frames=21, width=48, height=32)
    frames, labels = scene_frames(config)
    out = tmp_path / "demo_bag"
    summary = write_scene_bag(out, frames, labels, compressed=True, progress=False)
    assert summary.mcap_path == out / "demo_bag_0.mcap"
    assert sorted(p.name for p in out.iterdir()) == ["demo_bag_0.mcap", "metadata.yaml"]
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["relative_file_paths"] == ["demo_bag_0.mcap"]
    assert "&id" not in (out / "metadata.yaml").read_text()  # no YAML anchors
    msgs = read_all(out)
    assert "/camera/image_raw" not in msgs
    compressed = msgs["/camera/image_raw/compressed"]
    assert len(compressed) == 21 and compressed[0][1].format == "jpeg"
    decoded = np.asarray(Image.open(io.BytesIO(bytes(compressed[5][1].data))).convert("RGB"))
    assert np.abs(decoded.astype(int) - frames[5].rgb.astype(int)).mean() < 12
    # Labels at the start and again 20 frames later, for readers that join mid-bag.
    label_stamps = [t for t, _ in msgs["/opennerf/gt/labels"]]
    assert len(label_stamps) == 2 and label_stamps[1] == frames[20].stamp_ns
    assert json.loads(msgs["/opennerf/gt/labels"][1][1].data) == json.loads(labels.to_json())
    # Writing again replaces the bag directory; a non-bag directory is refused.
    write_scene_bag(out, frames[:3], labels, progress=False)
    assert len(read_all(out)["/camera/image_raw"]) == 3
    other = tmp_path / "not_a_bag"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="not a rosbag2 directory"):
        write_scene_bag(other, frames[:3], labels, progress=False)
    assert (other / "notes.txt").read_text() == "keep me"


def test_failed_write_leaves_nothing_behind(tmp_path):
    frames, labels = scene_frames(SceneConfig(num_frames=3, width=32, height=24))

    def broken():
        yield frames[0]
        yield frames[1]
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_scene_bag(tmp_path / "x.mcap", broken(), labels, progress=False)
    with pytest.raises(ValueError, match="no frames"):
        write_scene_bag(tmp_path / "y.mcap", [], labels, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_restamping_and_stamp_checks():
    frames, _ = scene_frames(SceneConfig(num_frames=3, width=32, height=24))
    stamps = [f.stamp_ns for f in restamp(frames, 4.0)]
    assert stamps == [frames[0].stamp_ns + k * 250_000_000 for k in range(3)]
    same = [frames[0], frames[0]]
    with pytest.raises(ValueError, match="not after the previous frame"):
        list(restamp(same, None))


def test_tf_pair_is_symmetric_about_the_frame_pose():
    rng = np.random.default_rng(1)
    poses = []
    for _ in range(3):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
        T[:3, 3] = rng.normal(size=3)
        poses.append(T)
    (before, after), mid = tf_samples_around((0, poses[0]), (100, poses[1]), (260, poses[2]), 100)
    assert (before[0], after[0], mid[0]) == (75, 125, 180)  # h = min gap // 4; mid halfway to next
    rots = Rotation.from_matrix(np.stack([before[1][:3, :3], after[1][:3, :3]]))
    np.testing.assert_allclose(Slerp([0, 1], rots)([0.5]).as_matrix()[0], poses[1][:3, :3], atol=1e-12)
    np.testing.assert_allclose(0.5 * (before[1][:3, 3] + after[1][:3, 3]), poses[1][:3, 3], atol=1e-12)


def test_make_scene_command(tmp_path, capsys):
    from ros2_opennerf.cli import main

    out = tmp_path / "cli.mcap"
    assert main(["make-scene", str(out), "--frames", "3", "--size", "48x32", "--seed", "2", "--quiet"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert len(read_all(out)["/camera/image_raw"]) == 3
    assert main(["make-scene", str(out), "--frames", "1"]) == 2
    assert "--frames 1: must be >= 2" in capsys.readouterr().err
    assert main(["make-scene", str(out), "--size", "20x10"]) == 2
    assert "at least 32x24" in capsys.readouterr().err
    assert main(["make-scene", str(out), "--size", "big"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err


def test_cdr_payloads_deserialize_with_rclpy(written, monkeypatch):
    # The ROS 2 middleware's own CDR deserializer (no node is started) reads the payloads `ros2 bag play` would
    # republish byte for byte.
    for key, value in (
        ("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"),
        ("ROS_LOCALHOST_ONLY", "1"),
        ("ROS_DOMAIN_ID", "31"),
    ):
        monkeypatch.setenv(key, value)
    serialization = pytest.importorskip("rclpy.serialization")
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo
    from sensor_msgs.msg import Image as ImageMsg
    from std_msgs.msg import String

    path, _, frames, labels = written
    types = {
        "/camera/image_raw": ImageMsg,
        "/camera/depth": ImageMsg,
        "/camera/camera_info": CameraInfo,
        "/camera/pose": PoseStamped,
        "/opennerf/gt/labels": String,
    }
    decoded: dict[str, list] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(types)):
            msg = serialization.deserialize_message(message.data, types[channel.topic])
            decoded.setdefault(channel.topic, []).append(msg)
    image = decoded["/camera/image_raw"][2]
    np.testing.assert_array_equal(np.asarray(image.data, dtype=np.uint8).reshape(48, 64, 3), frames[2].rgb)
    depth = decoded["/camera/depth"][2]
    np.testing.assert_array_equal(np.frombuffer(bytes(depth.data), "<f4").reshape(48, 64), frames[2].depth)
    pose = decoded["/camera/pose"][2].pose
    np.testing.assert_allclose(matrix(pose.position, pose.orientation), frames[2].pose_c2w, atol=1e-9)
    assert decoded["/camera/camera_info"][0].distortion_model == "plumb_bob"
    assert SceneLabels.from_json(decoded["/opennerf/gt/labels"][0].data).objects == labels.objects


@pytest.mark.parametrize(
    ("flags", "absent", "added"),
    [
        (["--no-depth"], {"/camera/depth"}, {"/opennerf/gt/depth"}),
        (["--no-poses"], {"/camera/pose", "/tf", "/tf_static"}, set()),
        (["--no-depth", "--no-poses"], {"/camera/depth", "/camera/pose", "/tf", "/tf_static"}, {"/opennerf/gt/depth"}),
    ],
    ids=["no-depth", "no-poses", "neither"],
)
def test_make_scene_leaves_out_depth_or_poses(tmp_path, capsys, flags, absent, added):
    from ros2_opennerf.bags import open_bag
    from ros2_opennerf.cli import main

    out = tmp_path / "scene.mcap"
    assert main(["make-scene", str(out), "--frames", "3", "--size", "48x32", "--quiet", *flags]) == 0
    printed = capsys.readouterr().out
    everything = {"/camera/image_raw", "/camera/camera_info", "/camera/depth", "/camera/pose", "/tf", "/tf_static",
                  "/opennerf/gt/objects", "/opennerf/gt/parts", "/opennerf/gt/labels"}
    with open_bag(out) as bag:  # the project's own reader
        topics = {t.name: t.count for t in bag.topics()}
        read_back = {m.topic for m in bag.messages()}
    everything |= added  # without the depth camera, the annotations carry the ground-truth depth
    assert set(topics) == read_back == everything - absent
    assert topics["/camera/image_raw"] == 3 and topics["/opennerf/gt/labels"] == 1
    assert all(topic not in printed for topic in absent)  # the summary lists what was written
    # rosbags reads the same topics, and the rest of the bag is unchanged: images equal the rendered frames.
    msgs = read_all(out)
    assert set(msgs) == everything - absent
    frames, _ = scene_frames(SceneConfig(num_frames=3, width=48, height=32))
    np.testing.assert_array_equal(image_array(msgs["/camera/image_raw"][1][1]), frames[1].rgb)


def test_a_bag_without_depth_gives_the_simulator_its_ground_truth_depth_and_the_field_none(tmp_path):
    """``make-scene --no-depth``: the frames read back carry no depth (the field trains without it) but the
    annotation's ground-truth depth, with which the simulated backend fails as it does with a depth camera
    (viewing angle and occlusion), so the runs with and without depth are simulated alike."""
    import dataclasses

    from opennerf_core.backends.minilm import shared_minilm_encoder
    from opennerf_core.backends.simulated import SimulatedConfig
    from opennerf_core.backends.simulated.world import SimWorld
    from ros2_opennerf.bag_frames import BagFrameSource
    from ros2_opennerf.cli import main

    config = SceneConfig(num_frames=3, width=64, height=48)
    with_depth, without = tmp_path / "with.mcap", tmp_path / "without.mcap"
    assert main(["make-scene", str(with_depth), "--frames", "3", "--size", "64x48", "--quiet"]) == 0
    assert main(["make-scene", str(without), "--frames", "3", "--size", "64x48", "--quiet", "--no-depth"]) == 0
    read = {name: list(BagFrameSource(path)) for name, path in (("with", with_depth), ("without", without))}
    rendered, labels = scene_frames(config)
    for a, b, truth in zip(read["with"], read["without"], rendered, strict=True):
        assert b.depth is None and a.gt_depth is None
        np.testing.assert_array_equal(b.gt_depth, np.nan_to_num(truth.depth, nan=0.0))
        np.testing.assert_array_equal(a.depth, b.gt_depth)
    world = SimWorld(SimulatedConfig(seed=3), shared_minilm_encoder())
    world.set_labels(labels)
    frame = read["with"][1]
    infos = {name: world.info(f[1]) for name, f in read.items()}
    assert infos["with"].q_angle and infos["with"].q_angle == infos["without"].q_angle
    assert infos["with"].occluders == infos["without"].occluders
    bare = world.info(dataclasses.replace(frame, depth=None))  # no 3D at all: no angle effects
    assert bare.q_angle == {}
    # A bag with depth replayed without it (`replay --depth-topic '' --gt-depth-topic /camera/depth`).
    from ros2_opennerf.bag_topics import TopicConfig

    moved = list(BagFrameSource(with_depth, TopicConfig(depth_topic=None, gt_depth_topic="/camera/depth")))
    assert all(f.depth is None for f in moved)
    np.testing.assert_array_equal(moved[1].gt_depth, frame.depth)
