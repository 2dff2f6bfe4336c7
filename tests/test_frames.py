"""Posed frames from image / camera_info / pose / tf / depth / annotation streams, fed directly and from bags."""

from __future__ import annotations

import json

import numpy as np
import pytest

import msg_adapters
from msg_adapters import CameraModel, StampedTransform
from opennerf_core.transforms import make_transform
from ros2_opennerf.bags import BagError, TopicInfo
from ros2_opennerf.frames import BagFrameSource, FrameAssembler, TopicConfig, resolve_topics
from tests.helpers_bags import (
    H_TEST,
    K_TEST,
    OPTICAL_FRAME,
    REAL_ROSBAG2,
    W_TEST,
    McapBag,
    camera_pose,
    needs_real_rosbag2,
    pattern_image,
    rot_z,
    write_posed_bag,
)

REAL = REAL_ROSBAG2
MS = 1_000_000
CAMERA = CameraModel(K=K_TEST, width=W_TEST, height=H_TEST)


def assert_pose(T, expected, atol=1e-6):
    # 1e-6: transforms.slerp falls back to normalised lerp for nearly parallel quaternions.
    np.testing.assert_allclose(T, expected, atol=atol)


# ----- FrameAssembler fed directly ---------------------------------------------------------------------------------


def test_pose_within_slop_and_interpolated_between_stamps():
    a = FrameAssembler(slop_ns=20 * MS)
    a.add_camera_info(0, CAMERA)
    for i in range(3):
        a.add_image(i * 100 * MS, pattern_image(i), OPTICAL_FRAME)
    # The first image has only a later pose (nearest within slop), the second is bracketed (interpolated), the last
    # has only an earlier one (nearest, once no later pose can come).
    for t in (5 * MS, 105 * MS, 195 * MS):
        a.add_pose(t, camera_pose(t * 1e-9))
    frames = a.poll()
    assert [f.index for f in frames] == [0, 1]  # the last image waits: a later pose could still bracket it
    assert_pose(frames[0].pose_c2w, camera_pose(0.005))
    assert_pose(frames[1].pose_c2w, camera_pose(0.100))  # the screw motion interpolates exactly
    np.testing.assert_array_equal(frames[1].rgb, pattern_image(1))
    np.testing.assert_array_equal(frames[1].K, K_TEST)
    (last,) = a.flush()
    assert_pose(last.pose_c2w, camera_pose(0.195))  # nearest, 5 ms off, within slop
    s = a.stats()
    assert (s.received["image"], s.emitted, dict(s.dropped), s.pending) == (3, 3, {}, 0)


def test_images_that_cannot_be_matched_are_dropped_with_a_reason():
    a = FrameAssembler(slop_ns=10 * MS)
    a.add_image(0, pattern_image(0), OPTICAL_FRAME)  # before the first pose, beyond slop
    a.add_camera_info(0, CAMERA)
    for t in (100 * MS, 200 * MS):
        a.add_pose(t, camera_pose(t * 1e-9))
    a.add_image(150 * MS, pattern_image(1), OPTICAL_FRAME)
    a.add_image(400 * MS, pattern_image(2), OPTICAL_FRAME)  # after the last pose
    frames = a.poll()
    assert [f.stamp_ns for f in frames] == [150 * MS]
    assert_pose(frames[0].pose_c2w, camera_pose(0.150))
    assert a.flush() == []
    assert dict(a.stats().dropped) == {
        "no pose: image older than the pose buffer": 1,
        "no pose: image newer than the last pose": 1,
    }
    drops = a.pop_drops()
    assert len(drops) == 2 and "first pose at 100000000 ns" in drops[0]
    assert a.pop_drops() == []


def test_invalid_inputs_are_rejected_without_raising():
    a = FrameAssembler(slop_ns=10 * MS)
    nan_pose = camera_pose(0.0)
    nan_pose[0, 3] = np.nan
    assert "invalid pose" in a.add_pose(0, nan_pose)
    assert "invalid pose" in a.add_pose(0, np.diag([2.0, 1.0, 1.0, 1.0]))  # scaled: not rigid
    assert "invalid image" in a.add_image(0, np.zeros((4, 4), dtype=np.uint8))
    assert "invalid transform" in a.add_transform(StampedTransform("a", "a", 0, np.eye(4), False))
    assert "invalid annotation" in a.add_annotation("things", 0, np.zeros((2, 2), np.uint16))
    a.add_camera_info(0, CAMERA)
    a.add_pose(0, camera_pose(0.0))
    a.add_image(0, pattern_image(0, width=W_TEST + 1), OPTICAL_FRAME)  # size differs from camera_info
    a.add_image(10 * MS, pattern_image(1), OPTICAL_FRAME)
    a.add_depth(10 * MS, np.ones((H_TEST - 1, W_TEST), np.float32))  # depth size differs
    assert a.flush() == []
    dropped = a.stats().dropped
    assert dropped["image size differs from camera_info"] == 1
    assert dropped["depth size differs from the image"] == 1
    assert dropped["invalid pose"] == 2


def test_no_camera_info_and_full_queue():
    a = FrameAssembler(slop_ns=10 * MS, max_pending=2)
    a.add_pose(0, camera_pose(0.0))
    for i in range(3):
        a.add_image(i, pattern_image(i), OPTICAL_FRAME)
    assert a.stats().dropped == {"no camera_info": 1}  # the queue overflowed: the oldest was decided
    assert a.poll() == []
    assert a.flush() == []
    assert dict(a.stats().dropped) == {"no camera_info": 3}
    # An overflowing image that can be matched is emitted by the next poll, in order.
    a = FrameAssembler(slop_ns=10 * MS, max_pending=1)
    a.add_camera_info(0, CAMERA)
    a.add_pose(0, camera_pose(0.0))
    a.add_image(1 * MS, pattern_image(0), OPTICAL_FRAME)  # waits: a later pose could bracket it
    a.add_image(2 * MS, pattern_image(1), OPTICAL_FRAME)
    assert [(f.index, f.stamp_ns) for f in a.poll()] == [(0, 1 * MS)]
    assert [(f.index, f.stamp_ns) for f in a.flush()] == [(1, 2 * MS)]


def test_depth_and_annotations_matched_by_stamp_within_slop():
    a = FrameAssembler(slop_ns=10 * MS)
    a.add_camera_info(0, CAMERA)
    ids = np.arange(H_TEST * W_TEST, dtype=np.uint16).reshape(H_TEST, W_TEST)
    for i in range(2):
        t = i * 100 * MS
        a.add_pose(t, camera_pose(t * 1e-9))
        a.add_image(t, pattern_image(i), OPTICAL_FRAME)
        a.add_depth(t + 3 * MS, np.full((H_TEST, W_TEST), 1000 + i, np.uint16))  # millimetres
        a.add_annotation("objects", t - 2 * MS, ids + i)
    a.add_annotation("parts", 0, ids)  # only for the first image
    frames = a.flush()
    assert len(frames) == 2
    assert frames[0].depth.dtype == np.float32 and np.allclose(frames[1].depth, 1.001)
    np.testing.assert_array_equal(frames[1].gt_objects, ids + 1)
    np.testing.assert_array_equal(frames[0].gt_parts, ids)
    assert frames[1].gt_parts is None  # nothing within slop


def test_depth_streaming_tells_a_lost_depth_image_from_a_stream_that_stopped():
    a = FrameAssembler(slop_ns=10 * MS)
    assert not a.depth_streaming(0, 1000 * MS)  # no depth ever
    a.add_depth(500 * MS, np.ones((H_TEST, W_TEST), np.float32))
    assert a.depth_streaming(0, 1000 * MS)  # a later depth image: this one's was lost
    assert a.depth_streaming(1400 * MS, 1000 * MS)
    assert not a.depth_streaming(1600 * MS, 1000 * MS)  # the stream stopped a second before
    a.flush()  # pruning the matched samples does not forget the stream
    a.add_depth(-5000 * MS, np.ones((H_TEST, W_TEST), np.float32))  # an old one does not move it back
    assert a.depth_streaming(1400 * MS, 1000 * MS)


def test_depth_unmatched_counts_stamps_since_the_last_frame_with_depth():
    a = FrameAssembler(slop_ns=10 * MS)
    a.add_camera_info(0, CAMERA)
    assert a.depth_unmatched_ns(5000 * MS) == 0  # no depth stream: nothing is waited for
    a.add_depth(1000 * MS, np.ones((H_TEST, W_TEST), np.float32))
    assert a.depth_unmatched_ns(3000 * MS) == 2000 * MS  # since the first depth image, no frame matched yet
    a.add_pose(2000 * MS, camera_pose(2.0))
    a.add_depth(2000 * MS, np.ones((H_TEST, W_TEST), np.float32))
    a.add_image(2000 * MS, pattern_image(0), OPTICAL_FRAME)
    (frame,) = a.flush()
    assert frame.depth is not None
    assert a.depth_unmatched_ns(4500 * MS) == 2500 * MS  # since that frame
    a.add_pose(5000 * MS, camera_pose(5.0))
    a.add_image(5000 * MS, pattern_image(1), OPTICAL_FRAME)  # no depth near it: it does not move the count
    (frame,) = a.flush()
    assert frame.depth is None and a.depth_unmatched_ns(6000 * MS) == 4000 * MS


def test_distorted_camera_is_undistorted():
    D = np.array([-0.2, 0.05, 0.001, -0.001, 0.0])
    model = CameraModel(K=K_TEST, width=W_TEST, height=H_TEST, distortion_model="plumb_bob", D=D)
    a = FrameAssembler()
    a.add_camera_info(0, model)
    a.add_pose(0, camera_pose(0.0))
    a.add_image(0, pattern_image(3), OPTICAL_FRAME)
    ids = np.arange(H_TEST * W_TEST, dtype=np.uint16).reshape(H_TEST, W_TEST)
    a.add_annotation("objects", 0, ids)
    (frame,) = a.flush()
    expected, K = msg_adapters.undistort_image(pattern_image(3), model)
    np.testing.assert_array_equal(frame.rgb, expected)
    np.testing.assert_array_equal(frame.K, K)
    assert not np.array_equal(frame.rgb, pattern_image(3))
    # Ids are resampled with nearest: every value is one of the input ids (or 0 outside).
    assert set(np.unique(frame.gt_objects)) <= set(ids.ravel().tolist()) | {0}
    np.testing.assert_array_equal(frame.gt_objects, msg_adapters.undistort_image(ids, model, "nearest")[0])


def test_pose_from_tf_chained_through_static_and_interpolated():
    T_base_cam = make_transform(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), [0.1, 0.0, 0.2])
    a = FrameAssembler(slop_ns=10 * MS)
    a.add_camera_info(0, CAMERA)
    a.add_transform(StampedTransform("base_link", OPTICAL_FRAME, 0, T_base_cam, True))
    for t in (0, 200 * MS, 400 * MS, 900 * MS):
        a.add_transform(StampedTransform("world", "base_link", t, camera_pose(t * 1e-9), False))
    a.add_image(50 * MS, pattern_image(0), OPTICAL_FRAME)
    (frame,) = a.poll()
    assert_pose(frame.pose_c2w, camera_pose(0.05) @ T_base_cam)
    assert a.tf_root(OPTICAL_FRAME) == "world"
    fixed = FrameAssembler(fixed_frame="base_link")
    fixed.add_camera_info(0, CAMERA)
    fixed.add_transform(StampedTransform("base_link", OPTICAL_FRAME, 0, T_base_cam, True))
    fixed.add_image(5, pattern_image(0), OPTICAL_FRAME)
    (frame,) = fixed.poll()
    assert_pose(frame.pose_c2w, T_base_cam)


# ----- resolve_topics ---------------------------------------------------------------------------------------------


def T(name: str, type_name: str) -> TopicInfo:
    return TopicInfo(name, type_name, 3, "cdr")


def test_resolve_topics_fallbacks_and_errors():
    cam = [T("/camera/camera_info", "sensor_msgs/msg/CameraInfo")]
    r = resolve_topics([T("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage"), *cam,
                        T("/tf", "tf2_msgs/msg/TFMessage"), T("/tf_static", "tf2_msgs/msg/TFMessage")])
    assert (r.image, r.pose, r.tf) == ("/camera/image_raw/compressed", None, ["/tf", "/tf_static"])
    assert r.roles()["/tf_static"] == "tf" and r.fixed_frame is None
    image, odom = T("/camera/image_raw", "sensor_msgs/msg/Image"), T("/camera/pose", "nav_msgs/msg/Odometry")
    r = resolve_topics([image, *cam, odom])
    assert (r.pose, r.pose_type, r.depth) == ("/camera/pose", "nav_msgs/msg/Odometry", None)
    with pytest.raises(BagError, match=r"pose topic /camera/pose has type std_msgs/msg/String; expected "
                                       r"geometry_msgs/msg/PoseStamped or nav_msgs/msg/Odometry") as err:
        resolve_topics([image, *cam, T("/camera/pose", "std_msgs/msg/String")])
    assert "/camera/camera_info (sensor_msgs/msg/CameraInfo, 3 messages)" in str(err.value)
    with pytest.raises(BagError, match="no pose: the bag has neither /camera/pose"):
        resolve_topics([image, *cam])
    with pytest.raises(BagError, match="no camera_info"):
        resolve_topics([image])
    with pytest.raises(BagError, match="image topic /camera/image_raw is not in the bag; image topics there: /cam/rgb"):
        resolve_topics([T("/cam/rgb", "sensor_msgs/msg/Image")])
    with pytest.raises(BagError, match="depth topic /camera/depth has type sensor_msgs/msg/CompressedImage"):
        resolve_topics([image, *cam, odom, T("/camera/depth", "sensor_msgs/msg/CompressedImage")])


def test_resolve_topics_explicit_topics_must_be_in_the_bag():
    image, cam = T("/camera/image_raw", "sensor_msgs/msg/Image"), T("/camera/camera_info", "sensor_msgs/msg/CameraInfo")
    tf, odom = T("/tf", "tf2_msgs/msg/TFMessage"), T("/odom", "nav_msgs/msg/Odometry")
    bag = [image, cam, tf, odom]
    # The default pose topic falls back to /tf and the default depth topic is optional ...
    r = resolve_topics(bag)
    assert (r.pose, r.tf, r.depth) == (None, ["/tf"], None)
    # ... a topic named on purpose (other than the default, or marked explicit) must be there.
    with pytest.raises(BagError, match=r"pose topic /camera/odom is not in the bag; pose topics there "
                                       r"\(PoseStamped or Odometry\): /odom \(choose one with --pose-topic") as err:
        resolve_topics(bag, TopicConfig(pose_topic="/camera/odom"))
    assert "The bag has:\n  /camera/image_raw (sensor_msgs/msg/Image, 3 messages)" in str(err.value)
    assert "/tf (tf2_msgs/msg/TFMessage, 3 messages)" in str(err.value)
    with pytest.raises(BagError, match="pose topic /camera/pose is not in the bag"):
        resolve_topics(bag, TopicConfig(explicit=frozenset({"pose_topic"})))
    with pytest.raises(BagError, match=r"depth topic /cam/depth is not in the bag; depth topics there \(Image\): "
                                       r"/camera/image_raw \(choose one with --depth-topic, or --depth-topic") as err:
        resolve_topics(bag, TopicConfig(depth_topic="/cam/depth"))
    assert "/odom (nav_msgs/msg/Odometry, 3 messages)" in str(err.value)
    with pytest.raises(BagError, match="depth topic /camera/depth is not in the bag"):
        resolve_topics(bag, TopicConfig(explicit=frozenset({"depth_topic"})))
    with pytest.raises(BagError, match="camera_info topic /cam/info is not in the bag; camera_info topics there "
                                       r"\(CameraInfo\): /camera/camera_info"):
        resolve_topics(bag, TopicConfig(camera_info_topic="/cam/info"))
    # Present but of another type: the type error, whether explicit or not.
    with pytest.raises(BagError, match="pose topic /tf has type tf2_msgs/msg/TFMessage; expected"):
        resolve_topics(bag, TopicConfig(pose_topic="/tf"))
    with pytest.raises(BagError, match="depth topic /odom has type nav_msgs/msg/Odometry; expected"):
        resolve_topics(bag, TopicConfig(depth_topic="/odom"))
    # Explicit and present: used; none asked for (None / ""): no depth, poses from /tf.
    r = resolve_topics([*bag, T("/cam/depth", "sensor_msgs/msg/Image")],
                       TopicConfig(pose_topic="/odom", depth_topic="/cam/depth"))
    assert (r.pose, r.pose_type, r.depth) == ("/odom", "nav_msgs/msg/Odometry", "/cam/depth")
    r = resolve_topics(bag, TopicConfig(pose_topic="", depth_topic=None, explicit=frozenset({"pose_topic"})))
    assert (r.pose, r.tf, r.depth) == (None, ["/tf"], None)


# ----- BagFrameSource on generated and real bags -------------------------------------------------------------------


def test_bag_pose_stamped_matched_with_slop(tmp_path):
    stamps = write_posed_bag(tmp_path / "posed.mcap", n=5, pose_offset_ns=7 * MS)
    source = BagFrameSource(tmp_path / "posed.mcap")
    frames = list(source)
    assert [f.stamp_ns for f in frames] == stamps
    assert [f.index for f in frames] == list(range(5))
    assert_pose(frames[0].pose_c2w, camera_pose((stamps[0] + 7 * MS) * 1e-9))  # nearest, within 20 ms slop
    for f in frames[1:]:
        assert_pose(f.pose_c2w, camera_pose(f.stamp_ns * 1e-9))  # interpolated
    np.testing.assert_array_equal(frames[3].rgb, pattern_image(3))
    assert source.stats.emitted == 5 and not source.stats.dropped


def test_bag_odometry_compressed_images_depth_annotations_and_labels(tmp_path):
    labels = {"objects": {"1": "mug"}, "parts": {"2": {"name": "handle", "object": 1}}}
    depth = np.linspace(0.5, 3.0, H_TEST * W_TEST).reshape(H_TEST, W_TEST)
    ids = (np.arange(H_TEST * W_TEST) % 3).reshape(H_TEST, W_TEST)
    with McapBag(tmp_path / "odom.mcap") as bag:
        bag.string("/opennerf/gt/labels", 1, json.dumps(labels))
        for i in range(3):
            t = 10**9 + i * 50 * MS
            bag.camera_info("/camera/camera_info", t)
            bag.compressed("/camera/image_raw/compressed", t, pattern_image(i), fmt="png")
            bag.odometry("/camera/pose", t, camera_pose(t * 1e-9))
            bag.depth_mm("/camera/depth", t, depth)
            bag.ids("/opennerf/gt/objects", t, ids)
    source = BagFrameSource(tmp_path / "odom.mcap")
    assert source.topics.image == "/camera/image_raw/compressed"
    frames = list(source)
    assert len(frames) == 3
    np.testing.assert_array_equal(frames[2].rgb, pattern_image(2))  # png is lossless
    assert_pose(frames[2].pose_c2w, camera_pose(frames[2].stamp_ns * 1e-9))
    np.testing.assert_allclose(frames[1].depth, np.round(depth * 1000) / 1000, atol=1e-6)
    np.testing.assert_array_equal(frames[0].gt_objects, ids)
    assert frames[0].gt_parts is None
    assert source.labels.objects == {1: "mug"} and source.labels.parts == {2: ("handle", 1)}


def test_bag_tf_chain_with_static_transform_interpolated(tmp_path):
    T_base_cam = make_transform(rot_z(0.3) @ np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), [0.05, 0.0, 0.3])
    image_stamps = [10**9 + k * 33 * MS for k in range(4)]
    with McapBag(tmp_path / "tf.mcap") as bag:
        bag.tf(0, [(T_base_cam, "base_link", OPTICAL_FRAME)], static=True)
        tf_stamps = [10**9 - 40 * MS + k * 100 * MS for k in range(3)]  # 10 Hz, never on an image stamp
        events = [(s, "tf") for s in tf_stamps] + [(s, "img") for s in image_stamps]
        for s, kind in sorted(events):
            if kind == "tf":
                bag.tf(s, [(camera_pose(s * 1e-9), "world", "base_link")])
            else:
                bag.camera_info("/camera/camera_info", s)
                bag.image("/camera/image_raw", s, pattern_image(0))
    source = BagFrameSource(tmp_path / "tf.mcap")
    assert source.topics.pose is None and source.topics.tf == ["/tf", "/tf_static"]
    frames = list(source)
    assert [f.stamp_ns for f in frames] == image_stamps
    for f in frames:
        assert_pose(f.pose_c2w, camera_pose(f.stamp_ns * 1e-9) @ T_base_cam)


def test_bag_tf_without_path_to_fixed_frame_lists_frames(tmp_path):
    with McapBag(tmp_path / "tf.mcap") as bag:
        for k in range(3):
            s = 10**9 + k * 100 * MS
            bag.tf(s, [(camera_pose(0.0), "world", "base_link")])
            bag.camera_info("/camera/camera_info", s)
            bag.image("/camera/image_raw", s, pattern_image(0))
    source = BagFrameSource(tmp_path / "tf.mcap", TopicConfig(fixed_frame="map"))
    with pytest.raises(BagError) as err:
        list(source)
    text = str(err.value)
    assert "3 images on /camera/image_raw, 0 with a pose" in text
    assert "/tf has frames base_link, world" in text
    assert "no transform from 'map' to 'camera_optical_frame'" in text


def test_bag_images_without_pose_is_an_error(tmp_path):
    write_posed_bag(tmp_path / "nopose.mcap", n=3, with_pose=False)
    with McapBag(tmp_path / "late.mcap") as bag:  # a pose topic whose samples are all long after the images
        for i in range(3):
            bag.camera_info("/camera/camera_info", i * 10 * MS)
            bag.image("/camera/image_raw", i * 10 * MS, pattern_image(i))
        bag.pose_stamped("/camera/pose", 10**10, camera_pose(0.0))
    with pytest.raises(BagError, match="no pose: the bag has neither /camera/pose"):
        BagFrameSource(tmp_path / "nopose.mcap")
    with pytest.raises(BagError, match="3 images on /camera/image_raw, 0 with a pose.*image older than the pose"):
        list(BagFrameSource(tmp_path / "late.mcap"))


def test_bag_wrong_topic_type_names_it(tmp_path):
    with McapBag(tmp_path / "wrong.mcap") as bag:
        bag.string("/camera/image_raw", 0, "not an image")
        bag.camera_info("/camera/camera_info", 0)
    with pytest.raises(BagError, match=r"image topic /camera/image_raw has type std_msgs/msg/String; expected "
                                       r"sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage"):
        BagFrameSource(tmp_path / "wrong.mcap")


@needs_real_rosbag2
@pytest.mark.parametrize("name", ["cdr_test_mcap", "cdr_test_sqlite3", "talker_mcap"])
def test_real_bags_have_no_camera_data(name):
    with pytest.raises(BagError) as err:
        BagFrameSource(REAL / name)
    text = str(err.value)
    assert text.startswith("no camera data: this bag has no sensor_msgs/Image or CompressedImage topic")
    expected = {"cdr_test_mcap": ["/array_topic (test_msgs/msg/Arrays, 4 messages)"],
                "cdr_test_sqlite3": ["/test_topic (test_msgs/msg/BasicTypes, 3 messages)"],
                "talker_mcap": ["/topic (std_msgs/msg/String, 10 messages)", "/rosout (rcl_interfaces/msg/Log, 10"]}
    for line in expected[name]:
        assert line in text


def test_demo_scene_bag_reads_back_with_pose_topic_and_with_tf(tmp_path):
    bag_writer = pytest.importorskip("ros2_opennerf.bag_writer")
    from opennerf_core.types import Frame, SceneLabels

    frames = []
    for i in range(5):
        t = 10**9 + i * 100 * MS
        frames.append(Frame(index=i, stamp_ns=t, rgb=pattern_image(i), K=K_TEST, pose_c2w=camera_pose(t * 1e-9),
                            depth=np.full((H_TEST, W_TEST), 2.0, np.float32),
                            gt_objects=np.ones((H_TEST, W_TEST), np.uint16)))
    labels = SceneLabels(objects={1: "mug"})
    bag_writer.write_scene_bag(tmp_path / "demo", frames, labels, rate_hz=None, progress=False)
    for config in (TopicConfig(), TopicConfig(pose_topic=None)):
        source = BagFrameSource(tmp_path / "demo", config)
        out = list(source)
        assert [f.stamp_ns for f in out] == [f.stamp_ns for f in frames]
        for got, want in zip(out, frames):
            assert_pose(got.pose_c2w, want.pose_c2w)
            np.testing.assert_array_equal(got.rgb, want.rgb)
            np.testing.assert_allclose(got.depth, want.depth)
            np.testing.assert_array_equal(got.gt_objects, want.gt_objects)
        assert source.labels.objects == {1: "mug"}
