"""Tiny rosbag2 MCAP writers for tests: real CDR messages with ros2msg schemas, written by mcap_ros2.

``McapBag(path)`` is a context manager with one method per message type the pipeline reads; ``write_bag_dir``
adds a ``metadata.yaml`` so several files form one (split) rosbag2 directory. ``camera_pose(t)`` is a known
constant-velocity screw motion, which slerp + lerp interpolate exactly.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap_ros2.writer import Writer

import msg_adapters
from msg_adapters import schemas
from opennerf_core.transforms import make_transform


def _real_data() -> Path:
    if os.environ.get("OPENNERF_REAL_DATA"):
        return Path(os.environ["OPENNERF_REAL_DATA"])
    candidates = [Path(__file__).resolve().parents[2] / "shared/data/real", Path("/work/shared/data/real")]
    return next((c for c in candidates if c.is_dir()), candidates[0])


REAL_DATA = _real_data()
"""The real recordings (see its SOURCES.md): $OPENNERF_REAL_DATA, else ``shared/data/real`` beside the repository,
else the workplace's /work/shared/data/real (a clone elsewhere, as CI may make)."""
REAL_ROSBAG2 = REAL_DATA / "rosbag2"
"""The rosbag2 recordings (cdr_test_mcap, cdr_test_sqlite3, talker_mcap)."""
needs_real_rosbag2 = pytest.mark.skipif(
    not REAL_ROSBAG2.is_dir(), reason=f"the real rosbag2 recordings are not at {REAL_ROSBAG2} (set OPENNERF_REAL_DATA)"
)
"""Marks a test that reads :data:`REAL_ROSBAG2`: skipped, naming the path, where it is absent."""

OPTICAL_FRAME = "camera_optical_frame"
K_TEST = np.array([[50.0, 0.0, 15.5], [0.0, 50.0, 11.5], [0.0, 0.0, 1.0]])
"""Intrinsics of the 32x24 test images."""
W_TEST, H_TEST = 32, 24


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_pose(t_s: float) -> np.ndarray:
    """[4, 4] known pose at time t (seconds): rotation about z at 0.5 rad/s, translation at (0.3, -0.2, 0.1) m/s."""
    return make_transform(rot_z(0.5 * t_s), np.array([1.0, 2.0, 0.5]) + t_s * np.array([0.3, -0.2, 0.1]))


def pattern_image(index: int, width: int = W_TEST, height: int = H_TEST) -> np.ndarray:
    """[H, W, 3] uint8 image whose pixels encode ``index`` (so tests can tell frames apart)."""
    img = np.zeros((height, width, 3), dtype=np.uint8)
    img[..., 0] = index * 10 % 256
    img[..., 1] = np.arange(width, dtype=np.uint8)[None, :] * 4
    img[..., 2] = np.arange(height, dtype=np.uint8)[:, None] * 4
    return img


class McapBag:
    """Write one .mcap file: ``with McapBag(path) as bag: bag.image(...); bag.pose_stamped(...)``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in __exit__
        self._writer = Writer(self._stream)
        self._schemas: dict[str, object] = {}
        self.counts: dict[str, tuple[str, int]] = {}
        """topic -> (type, messages written), for metadata.yaml."""

    def write(self, topic: str, type_name: str, message: dict, log_time_ns: int) -> None:
        schema = self._schemas.get(type_name)
        if schema is None:
            schema = self._writer.register_msgdef(type_name, schemas.ros2msg_schema(type_name))
            self._schemas[type_name] = schema
        self._writer.write_message(topic, schema, message, log_time=int(log_time_ns), publish_time=int(log_time_ns))
        prev = self.counts.get(topic, (type_name, 0))
        self.counts[topic] = (type_name, prev[1] + 1)

    def image(self, topic: str, stamp_ns: int, rgb: np.ndarray, frame_id: str = OPTICAL_FRAME,
              log_ns: int | None = None, encoding: str = "rgb8") -> None:
        msg = msg_adapters.numpy_to_image_dict(rgb, encoding, stamp_ns, frame_id)
        self.write(topic, "sensor_msgs/msg/Image", msg, stamp_ns if log_ns is None else log_ns)

    def compressed(self, topic: str, stamp_ns: int, rgb: np.ndarray, fmt: str = "png",
                   frame_id: str = OPTICAL_FRAME) -> None:
        msg = msg_adapters.numpy_to_compressed_dict(rgb, fmt, stamp_ns, frame_id)
        self.write(topic, "sensor_msgs/msg/CompressedImage", msg, stamp_ns)

    def camera_info(self, topic: str, stamp_ns: int, K: np.ndarray = K_TEST, width: int = W_TEST,
                    height: int = H_TEST, D: np.ndarray | None = None, frame_id: str = OPTICAL_FRAME) -> None:
        msg = msg_adapters.intrinsics_to_camera_info_dict(K, width, height, D, frame_id, stamp_ns)
        self.write(topic, "sensor_msgs/msg/CameraInfo", msg, stamp_ns)

    def pose_stamped(self, topic: str, stamp_ns: int, T: np.ndarray, frame_id: str = "world",
                     log_ns: int | None = None) -> None:
        msg = {"header": msg_adapters.header_dict(stamp_ns, frame_id), "pose": msg_adapters.matrix_to_pose_dict(T)}
        self.write(topic, "geometry_msgs/msg/PoseStamped", msg, stamp_ns if log_ns is None else log_ns)

    def odometry(self, topic: str, stamp_ns: int, T: np.ndarray, frame_id: str = "odom",
                 child: str = OPTICAL_FRAME) -> None:
        zero = {"x": 0.0, "y": 0.0, "z": 0.0}
        msg = {
            "header": msg_adapters.header_dict(stamp_ns, frame_id),
            "child_frame_id": child,
            "pose": {"pose": msg_adapters.matrix_to_pose_dict(T), "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": zero, "angular": zero}, "covariance": [0.0] * 36},
        }
        self.write(topic, "nav_msgs/msg/Odometry", msg, stamp_ns)

    def tf(self, stamp_ns: int, edges: list[tuple[np.ndarray, str, str]], static: bool = False) -> None:
        """``edges``: (parent_T_child, parent, child) at ``stamp_ns``, on /tf or /tf_static."""
        transforms = [msg_adapters.matrix_to_transform_stamped_dict(T, p, c, stamp_ns) for T, p, c in edges]
        topic = "/tf_static" if static else "/tf"
        self.write(topic, "tf2_msgs/msg/TFMessage", {"transforms": transforms}, stamp_ns)

    def ids(self, topic: str, stamp_ns: int, ids: np.ndarray, frame_id: str = OPTICAL_FRAME) -> None:
        self.image(topic, stamp_ns, ids.astype(np.uint16), frame_id, encoding="16UC1")

    def depth_mm(self, topic: str, stamp_ns: int, depth_m: np.ndarray, frame_id: str = OPTICAL_FRAME) -> None:
        self.image(topic, stamp_ns, np.round(depth_m * 1000).astype(np.uint16), frame_id, encoding="16UC1")

    def string(self, topic: str, stamp_ns: int, text: str) -> None:
        self.write(topic, "std_msgs/msg/String", {"data": text}, stamp_ns)

    def __enter__(self) -> McapBag:
        return self

    def __exit__(self, *exc: object) -> None:
        self._writer.finish()
        self._stream.close()


def write_metadata(directory: Path, files: list[McapBag], storage: str = "mcap") -> Path:
    """A rosbag2 metadata.yaml (version 9) listing ``files`` in the given order, with summed topic counts."""
    topics: dict[str, list] = {}
    for f in files:
        for name, (type_name, n) in f.counts.items():
            topics.setdefault(name, [type_name, 0])[1] += n
    info = {
        "version": 9,
        "storage_identifier": storage,
        "relative_file_paths": [f.path.name for f in files],
        "message_count": sum(n for _, n in topics.values()),
        "compression_format": "",
        "compression_mode": "",
        "topics_with_message_count": [
            {"topic_metadata": {"name": k, "type": t, "serialization_format": "cdr"}, "message_count": n}
            for k, (t, n) in topics.items()
        ],
    }
    path = directory / "metadata.yaml"
    path.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}), encoding="utf-8")
    return path


def write_posed_bag(path: Path, n: int = 6, period_ns: int = 100_000_000, t0_ns: int = 1_000_000_000,
                    pose_offset_ns: int = 0, with_pose: bool = True) -> list[int]:
    """A bag of ``n`` images + camera_info + PoseStamped of :func:`camera_pose`; returns the image stamps."""
    stamps = [t0_ns + i * period_ns for i in range(n)]
    with McapBag(path) as bag:
        for i, s in enumerate(stamps):
            bag.camera_info("/camera/camera_info", s)
            bag.image("/camera/image_raw", s, pattern_image(i))
            if with_pose:
                ps = s + pose_offset_ns
                bag.pose_stamped("/camera/pose", ps, camera_pose(ps * 1e-9))
    return stamps
