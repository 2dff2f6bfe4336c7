"""ros2msg schema texts: format, and CDR round trips through mcap_ros2 against rclpy's own serializer."""

from __future__ import annotations

import io

import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from mcap_ros2.reader import read_ros2_messages
from mcap_ros2.writer import Writer

from msg_adapters.errors import UnknownMessageTypeError
from msg_adapters.schemas import SEPARATOR, msg_dependencies, ros2msg_schema, share_directories

HEADER = {"stamp": {"sec": 3, "nanosec": 5}, "frame_id": "cam"}
POSE = {"position": {"x": 1.0, "y": -2.0, "z": 0.5}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.6, "w": 0.8}}
TRANSFORM = {"translation": {"x": 1.0, "y": 2.0, "z": 3.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}

MESSAGES = {
    "sensor_msgs/msg/Image": {
        "header": HEADER, "height": 1, "width": 2, "encoding": "rgb8", "is_bigendian": 0, "step": 6,
        "data": bytes(range(6)),
    },
    "sensor_msgs/msg/CompressedImage": {"header": HEADER, "format": "jpeg", "data": b"\xff\xd8abc"},
    "sensor_msgs/msg/CameraInfo": {
        "header": HEADER, "height": 4, "width": 5, "distortion_model": "plumb_bob", "d": [0.1, 0.2, 0.0, 0.0, 0.3],
        "k": [float(i) for i in range(9)], "r": [1.0, 0, 0, 0, 1, 0, 0, 0, 1], "p": [float(i) for i in range(12)],
        "binning_x": 1, "binning_y": 2,
        "roi": {"x_offset": 1, "y_offset": 2, "height": 3, "width": 4, "do_rectify": True},
    },
    "geometry_msgs/msg/PoseStamped": {"header": HEADER, "pose": POSE},
    "nav_msgs/msg/Odometry": {
        "header": HEADER, "child_frame_id": "base",
        "pose": {"pose": POSE, "covariance": [float(i) for i in range(36)]},
        "twist": {"twist": {"linear": {"x": 1.0}, "angular": {"z": 2.0}}, "covariance": [0.5] * 36},
    },
    "tf2_msgs/msg/TFMessage": {
        "transforms": [
            {"header": HEADER, "child_frame_id": "a", "transform": TRANSFORM},
            {"header": HEADER, "child_frame_id": "b", "transform": TRANSFORM},
        ]
    },
    "std_msgs/msg/String": {"data": "hello"},
    "sensor_msgs/msg/PointCloud2": {
        "header": HEADER, "height": 1, "width": 1,
        "fields": [{"name": "x", "offset": 0, "datatype": 7, "count": 1}],
        "is_bigendian": False, "point_step": 4, "row_step": 4, "data": b"\x00\x00\x80\x3f", "is_dense": True,
    },
}  # fmt: skip


def _as_plain(value):
    """Decoded mcap message -> nested dicts/lists, for comparing with the dict that was written."""
    if hasattr(value, "__slots__"):
        return {name: _as_plain(getattr(value, name)) for name in value.__slots__}
    if isinstance(value, list | tuple):
        return [_as_plain(v) for v in value]
    return value


def _contains(expected, actual) -> bool:
    """Every key/value of ``expected`` appears in ``actual`` (floats compared exactly: CDR keeps them)."""
    if isinstance(expected, dict):
        return all(k in actual and _contains(v, actual[k]) for k, v in expected.items())
    if isinstance(expected, list):
        return len(expected) == len(actual) and all(_contains(e, a) for e, a in zip(expected, actual))
    return expected == actual


def test_schema_format_matches_rosbag2_layout():
    text = ros2msg_schema("sensor_msgs/msg/Image")
    installed = (share_directories()[-1] / "sensor_msgs" / "msg" / "Image.msg").read_text()
    assert text.startswith(installed)
    sections = text.split(f"\n{SEPARATOR}\n")
    assert [s.splitlines()[0] for s in sections[1:]] == ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    assert ros2msg_schema("sensor_msgs/Image") == text


def test_each_dependency_appears_once_depth_first():
    text = ros2msg_schema("nav_msgs/msg/Odometry")
    names = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert len(names) == len(set(names))
    assert names[:5] == [
        "std_msgs/Header",
        "builtin_interfaces/Time",
        "geometry_msgs/PoseWithCovariance",
        "geometry_msgs/Pose",
        "geometry_msgs/Point",
    ]


def test_dependencies_skip_constants_and_resolve_same_package():
    text = "uint8 A=1\nuint8 B = 2\nPoint p # comment\nstd_msgs/Header h\nfloat64[3] v\nstring<=5 s\nPoint[] q\n"
    assert msg_dependencies("geometry_msgs", text) == ["geometry_msgs/Point", "std_msgs/Header"]


def test_unknown_and_malformed_types():
    with pytest.raises(UnknownMessageTypeError, match="no_such_msgs/msg/Thing"):
        ros2msg_schema("no_such_msgs/msg/Thing")
    with pytest.raises(ValueError, match="expected 'pkg/msg/Name'"):
        ros2msg_schema("Image")


def test_builtin_tf_message_is_available():
    text = ros2msg_schema("tf2_msgs/msg/TFMessage")
    assert text.startswith("geometry_msgs/TransformStamped[] transforms")
    assert "MSG: geometry_msgs/TransformStamped" in text and "MSG: geometry_msgs/Quaternion" in text


def test_mcap_file_round_trip_of_every_type():
    buf = io.BytesIO()
    with Writer(buf) as writer:
        for i, (type_name, message) in enumerate(MESSAGES.items()):
            schema = writer.register_msgdef(type_name, ros2msg_schema(type_name))
            writer.write_message(f"/topic{i}", schema, message, log_time=i)
    buf.seek(0)
    decoded = {m.schema.name: _as_plain(m.ros_msg) for m in read_ros2_messages(buf)}
    assert set(decoded) == set(MESSAGES)
    for type_name, message in MESSAGES.items():
        assert _contains(message, decoded[type_name]), type_name


def _rclpy_plain(value):
    """rclpy message -> nested dicts/lists of Python values."""
    if hasattr(value, "get_fields_and_field_types"):
        return {name: _rclpy_plain(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if isinstance(value, bytes):
        return value
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_rclpy_plain(v) for v in value]
    return value


@pytest.mark.parametrize("type_name", [t for t in MESSAGES if not t.startswith("tf2_msgs")])
def test_schema_decodes_rclpy_cdr(type_name):
    """rclpy's own CDR bytes decode with our schema to the same values: the schema is the real layout."""
    import importlib

    from rclpy.serialization import serialize_message

    pkg, _, name = type_name.split("/")
    cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
    msg = cls()
    if hasattr(msg, "header"):
        msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec = "cam", 7, 9
    if hasattr(msg, "data"):
        msg.data = bytes(range(10)) if type_name.endswith("Image") or "Cloud" in type_name else "hi"
    if type_name.endswith("CameraInfo"):
        msg.k = [float(i) for i in range(9)]
        msg.d = [0.5, 0.25]
        msg.roi.width = 11
    if type_name.endswith("Odometry"):
        msg.child_frame_id = "base"
        msg.pose.covariance[35] = 4.0
        msg.twist.twist.angular.z = 2.0
    reference = serialize_message(msg)
    schema = ros2msg_schema(type_name)
    decoded = _as_plain(generate_dynamic(type_name, schema)[type_name](reference))
    expected = _rclpy_plain(msg)
    if "data" in expected and isinstance(decoded.get("data"), bytes):
        expected["data"] = bytes(expected["data"])
    assert decoded == expected
    # Padding bytes are unspecified in CDR, so compare lengths, not bytes, of our own encoding.
    assert len(serialize_dynamic(type_name, schema)[type_name](decoded)) == len(reference)
