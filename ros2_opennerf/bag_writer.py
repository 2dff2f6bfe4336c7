"""Write posed frames (the demo scene) as a rosbag2 MCAP that ``ros2 bag``, Foxglove and ``rosbags`` open.

The file follows what rosbag2's MCAP storage plugin writes: profile ``ros2``, ``ros2msg`` schemas (full text with
dependencies, from :func:`msg_adapters.schemas.ros2msg_schema`), ``cdr`` channels whose metadata carries the
publisher's ``offered_qos_profiles`` (YAML), and a ``rosbag2`` metadata record holding the bag's metadata YAML.
A path ending in ``.mcap`` gets one file; any other path becomes a rosbag2 directory
(``<path>/metadata.yaml`` + ``<path>/<name>_0.mcap``). Both are written atomically (temporary name, then rename).

Topics (``/camera/...`` images are stamped with the frame's stamp and ``frame_id = camera_optical_frame``):

==============================  ==============================  ==================================================
topic                           type                            content
==============================  ==============================  ==================================================
/camera/image_raw               sensor_msgs/msg/Image           rgb8 (or ``.../compressed``, CompressedImage jpeg)
/camera/camera_info             sensor_msgs/msg/CameraInfo      plumb_bob, zero distortion
/camera/depth                   sensor_msgs/msg/Image           32FC1 metres, 0 = invalid (not with depth=False)
/camera/pose                    geometry_msgs/msg/PoseStamped   world <- optical frame pose, frame_id "world"
/tf                             tf2_msgs/msg/TFMessage          world -> camera_link, 3 samples per frame interval
/tf_static                      tf2_msgs/msg/TFMessage          camera_link -> camera_optical_frame (latched)
/opennerf/gt/objects, /parts    sensor_msgs/msg/Image           16UC1 ids, same stamps as the RGB image
/opennerf/gt/depth              sensor_msgs/msg/Image           32FC1 metres, only with depth=False (see below)
/opennerf/gt/labels             std_msgs/msg/String             SceneLabels JSON at the start and every 20 frames
==============================  ==============================  ==================================================

``poses=False`` leaves out /camera/pose, /tf and /tf_static (a bag whose poses must come from the images).
``depth=False`` leaves out /camera/depth and writes the frames' ground-truth depth as the annotation
/opennerf/gt/depth instead: the simulated backend's viewing-angle and occlusion effects need the scene's 3D, and
real models fail on occluded objects whether or not the robot has a depth camera. Nothing but the simulated backend
reads it; the field trains without depth.

/tf samples are never at image stamps: each frame gets a pair at ``stamp -/+ h`` (``h`` = a quarter of the
shorter neighbouring gap) built symmetrically around the frame's pose, plus one midway between frames. A reader
that interpolates like tf2 (lerp translation, slerp rotation) therefore reproduces ``/camera/pose`` exactly at
image stamps while really interpolating.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from scipy.spatial.transform import Rotation

from msg_adapters import (
    intrinsics_to_camera_info_dict,
    matrix_to_pose_dict,
    matrix_to_transform_stamped_dict,
    numpy_to_compressed_dict,
    numpy_to_image_dict,
)
from msg_adapters.poses import header_dict
from msg_adapters.schemas import ros2msg_schema
from opennerf_core.transforms import interpolate_pose, invert_transform
from opennerf_core.types import Frame, SceneLabels

WORLD_FRAME = "world"
"""Fixed frame of /tf and /camera/pose."""
BODY_FRAME = "camera_link"
"""REP 103 camera body frame (x forward, y left, z up) moved by /tf."""
OPTICAL_FRAME = "camera_optical_frame"
"""REP 103 optical frame (x right, y down, z forward) of the images."""

LINK_T_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""[4, 4] camera_link <- camera_optical_frame: the standard optical rotation (quaternion -0.5, 0.5, -0.5, 0.5)."""

LABELS_EVERY = 20
"""Frames between repetitions of /opennerf/gt/labels (for readers that start mid-bag)."""

ROS_DISTRO = "kilted"
"""Distribution named in the bag metadata."""

TOPICS = {
    "image": ("/camera/image_raw", "sensor_msgs/msg/Image"),
    "compressed": ("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
    "camera_info": ("/camera/camera_info", "sensor_msgs/msg/CameraInfo"),
    "depth": ("/camera/depth", "sensor_msgs/msg/Image"),
    "pose": ("/camera/pose", "geometry_msgs/msg/PoseStamped"),
    "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
    "tf_static": ("/tf_static", "tf2_msgs/msg/TFMessage"),
    "objects": ("/opennerf/gt/objects", "sensor_msgs/msg/Image"),
    "parts": ("/opennerf/gt/parts", "sensor_msgs/msg/Image"),
    "gt_depth": ("/opennerf/gt/depth", "sensor_msgs/msg/Image"),
    "labels": ("/opennerf/gt/labels", "std_msgs/msg/String"),
}
"""key -> (topic, type) of every channel the writer can create."""

_LATCHED = {"tf_static", "labels"}
"""Channels offered with transient-local durability (late joiners need them), like tf2's static broadcaster."""


def qos_profile_yaml(transient_local: bool) -> str:
    """``offered_qos_profiles`` text as rosbag2 (Jazzy and later) writes it: one reliable keep-last publisher."""
    infinite = {"sec": 2147483647, "nsec": 4294967295}
    profile = {
        "history": "keep_last",
        "depth": 1 if transient_local else 10,
        "reliability": "reliable",
        "durability": "transient_local" if transient_local else "volatile",
        "deadline": dict(infinite),
        "lifespan": dict(infinite),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(infinite),
        "avoid_ros_namespace_conventions": False,
    }
    return yaml.safe_dump([profile], sort_keys=False).strip()


@dataclass
class BagSummary:
    """What :func:`write_scene_bag` wrote."""

    path: Path
    """The .mcap file or the rosbag2 directory."""
    mcap_path: Path
    """The MCAP file itself (inside the directory for a directory bag)."""
    num_frames: int
    start_ns: int
    end_ns: int
    message_counts: dict[str, int] = field(default_factory=dict)
    """topic -> number of messages."""

    @property
    def message_count(self) -> int:
        return sum(self.message_counts.values())


# --------------------------------------------------------------------------------------------------------------------
# /tf samples around the frames
# --------------------------------------------------------------------------------------------------------------------


def _tangent(
    prev: tuple[int, np.ndarray] | None, cur: tuple[int, np.ndarray], nxt: tuple[int, np.ndarray] | None
) -> tuple[np.ndarray, np.ndarray]:
    """Body angular velocity [3] (rad/ns, in cur's frame) and world linear velocity [3] (m/ns) at ``cur``,
    by central (or one-sided at the ends) differences of (stamp_ns, pose [4, 4]) neighbours."""
    a = prev if prev is not None else cur
    b = nxt if nxt is not None else cur
    dt = b[0] - a[0]
    if dt <= 0:
        return np.zeros(3), np.zeros(3)
    omega = Rotation.from_matrix(a[1][:3, :3].T @ b[1][:3, :3]).as_rotvec() / dt
    # Expressed in a's frame; rotate into cur's frame (the difference is second order, but keep it consistent).
    omega = cur[1][:3, :3].T @ a[1][:3, :3] @ omega
    return omega, (b[1][:3, 3] - a[1][:3, 3]) / dt


def _offset_pose(T: np.ndarray, omega: np.ndarray, velocity: np.ndarray, dt_ns: int) -> np.ndarray:
    """``T`` [4, 4] moved by ``dt_ns`` along a constant body angular velocity and world velocity."""
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(omega * dt_ns).as_matrix()
    out[:3, 3] = T[:3, 3] + velocity * dt_ns
    return out


def tf_samples_around(
    prev: tuple[int, np.ndarray] | None,
    cur: tuple[int, np.ndarray],
    nxt: tuple[int, np.ndarray] | None,
    default_gap_ns: int,
) -> tuple[list[tuple[int, np.ndarray]], tuple[int, np.ndarray] | None]:
    """The /tf samples (stamp_ns, world_T_optical) of one frame: a pair symmetric about ``cur`` (before, after)
    and, when there is a next frame, the sample midway to it.

    Because ``T(t - h) = T R(-w h)`` and ``T(t + h) = T R(w h)`` (and translations ``p -/+ v h``), both slerp and
    normalised lerp between the pair at the midpoint give ``T`` exactly.
    """
    gaps = [g for g in (cur[0] - prev[0] if prev else None, nxt[0] - cur[0] if nxt else None) if g]
    h = max(1, (min(gaps) if gaps else default_gap_ns) // 4)
    omega, velocity = _tangent(prev, cur, nxt)
    pair = [
        (cur[0] - h, _offset_pose(cur[1], omega, velocity, -h)),
        (cur[0] + h, _offset_pose(cur[1], omega, velocity, h)),
    ]
    mid = None
    if nxt is not None and nxt[0] - cur[0] > 2 * h:
        t_mid = cur[0] + (nxt[0] - cur[0]) // 2
        mid = (t_mid, interpolate_pose(cur[1], nxt[1], (t_mid - cur[0]) / (nxt[0] - cur[0])))
    return pair, mid


def _with_neighbours(frames: Iterable[Frame]) -> Iterator[tuple[Frame | None, Frame, Frame | None]]:
    """(previous, current, next) over a stream, keeping only three frames alive."""
    prev: Frame | None = None
    cur: Frame | None = None
    for frame in frames:
        if cur is not None:
            yield prev, cur, frame
        prev, cur = cur, frame
    if cur is not None:
        yield prev, cur, None


def restamp(frames: Iterable[Frame], rate_hz: float | None) -> Iterator[Frame]:
    """Frames with strictly increasing stamps: ``first + i / rate_hz``, or their own stamps when ``rate_hz`` is
    None (then they must already increase; ValueError names the first frame that does not)."""
    first: int | None = None
    last: int | None = None
    for i, frame in enumerate(frames):
        if rate_hz is not None:
            first = frame.stamp_ns if first is None else first
            frame = replace(frame, stamp_ns=int(first + round(i * 1e9 / rate_hz)))
        if last is not None and frame.stamp_ns <= last:
            raise ValueError(
                f"frame {frame.index}: stamp_ns {frame.stamp_ns} is not after the previous frame's {last}; "
                "frames must have increasing stamps (or pass rate_hz to re-stamp them)"
            )
        last = frame.stamp_ns
        yield frame


# --------------------------------------------------------------------------------------------------------------------
# MCAP writing
# --------------------------------------------------------------------------------------------------------------------


def _compression() -> CompressionType:
    """Chunk compression every rosbag2/Foxglove reader handles: zstd when its Python module is installed, else lz4."""
    try:
        import zstandard  # noqa: F401

        return CompressionType.ZSTD
    except ImportError:
        pass
    try:
        import lz4.frame  # noqa: F401

        return CompressionType.LZ4
    except ImportError:
        return CompressionType.NONE


class _Rosbag2McapWriter:
    """Channels and CDR encoders on top of mcap's Writer, with rosbag2's channel metadata."""

    topics: dict[str, tuple[str, str]] = TOPICS
    """key -> (topic, type) of the channels this writer can create (a subclass writes other topics)."""
    latched: frozenset[str] | set[str] = _LATCHED
    """Keys offered with transient-local durability."""

    def __init__(self, stream: IO[bytes]) -> None:
        # mcap_ros2's public Writer cannot attach channel metadata (offered_qos_profiles), so this drives mcap's
        # Writer directly and uses the encoder factory that mcap_ros2's Writer itself uses.
        from mcap_ros2._dynamic import serialize_dynamic

        self._serialize_dynamic = serialize_dynamic
        self._writer = McapWriter(stream, chunk_size=4 * 1024 * 1024, compression=_compression())
        self._writer.start(profile=Profile.ROS2, library="ros2_opennerf.bag_writer (rosbag2-compatible)")
        self._schemas: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.types: dict[str, str] = {}
        self.qos: dict[str, str] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None

    def _channel(self, key: str) -> int:
        topic, type_name = self.topics[key]
        if topic in self._channels:
            return self._channels[topic]
        if type_name not in self._schemas:
            text = ros2msg_schema(type_name)
            self._schemas[type_name] = self._writer.register_schema(type_name, SchemaEncoding.ROS2, text.encode())
            self._encoders[type_name] = self._serialize_dynamic(type_name, text)[type_name]
        qos = qos_profile_yaml(key in self.latched)
        self._channels[topic] = self._writer.register_channel(
            topic=topic,
            message_encoding=MessageEncoding.CDR,
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": qos},
        )
        self.types[topic], self.qos[topic], self.counts[topic], self._sequence[topic] = type_name, qos, 0, 0
        return self._channels[topic]

    def write(self, key: str, message: dict, log_time_ns: int) -> None:
        channel = self._channel(key)
        topic, type_name = self.topics[key]
        data = self._encoders[type_name](message)
        self._sequence[topic] += 1
        self._writer.add_message(
            channel, log_time=log_time_ns, data=data, publish_time=log_time_ns, sequence=self._sequence[topic]
        )
        self.counts[topic] += 1
        self.start_ns = log_time_ns if self.start_ns is None else min(self.start_ns, log_time_ns)
        self.end_ns = log_time_ns if self.end_ns is None else max(self.end_ns, log_time_ns)

    def finish(self, file_name: str) -> dict:
        info = bag_metadata(file_name, self.types, self.qos, self.counts, self.start_ns or 0, self.end_ns or 0)
        serialized = yaml.safe_dump(info["rosbag2_bagfile_information"], sort_keys=False)
        self._writer.add_metadata("rosbag2", {"serialized_metadata": serialized, "ROS_DISTRO": ROS_DISTRO})
        self._writer.finish()
        return info


def bag_metadata(
    file_name: str, types: dict[str, str], qos: dict[str, str], counts: dict[str, int], start_ns: int, end_ns: int
) -> dict:
    """rosbag2 ``metadata.yaml`` content (version 9) for one MCAP file."""
    total = int(sum(counts.values()))

    # Fresh dicts each time: shared objects would make PyYAML write anchors/aliases, which rosbag2 does not.
    def duration() -> dict:
        return {"nanoseconds": int(end_ns - start_ns)}

    def starting() -> dict:
        return {"nanoseconds_since_epoch": int(start_ns)}

    return {
        "rosbag2_bagfile_information": {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": duration(),
            "starting_time": starting(),
            "message_count": total,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic,
                        "type": types[topic],
                        "serialization_format": "cdr",
                        "offered_qos_profiles": yaml.safe_load(qos[topic]),
                        "type_description_hash": "",
                    },
                    "message_count": int(counts[topic]),
                }
                for topic in types
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [file_name],
            "files": [{"path": file_name, "starting_time": starting(), "duration": duration(), "message_count": total}],
            "custom_data": {"generator": "ros2_opennerf make-scene"},
            "ros_distro": ROS_DISTRO,
        }
    }


def _tf_dict(T_world_optical: np.ndarray, stamp_ns: int) -> dict:
    T = T_world_optical @ invert_transform(LINK_T_OPTICAL)
    return {"transforms": [matrix_to_transform_stamped_dict(T, WORLD_FRAME, BODY_FRAME, stamp_ns)]}


def _write_frame(writer: _Rosbag2McapWriter, frame: Frame, compressed: bool, depth: bool, poses: bool) -> None:
    """Every per-frame message at the frame's stamp (the order a camera driver would publish them); ``depth`` /
    ``poses`` False leave out the depth image / the pose."""
    t, fid = frame.stamp_ns, frame.frame_id or OPTICAL_FRAME
    if frame.rgb.ndim != 3 or frame.rgb.shape[2] != 3 or frame.rgb.dtype != np.uint8:
        raise ValueError(f"frame {frame.index}: rgb must be [H, W, 3] uint8, got {frame.rgb.shape} {frame.rgb.dtype}")
    h, w = frame.rgb.shape[:2]
    writer.write("camera_info", intrinsics_to_camera_info_dict(frame.K, w, h, frame_id=fid, stamp_ns=t), t)
    if compressed:
        writer.write("compressed", numpy_to_compressed_dict(frame.rgb, "jpeg", stamp_ns=t, frame_id=fid), t)
    else:
        writer.write("image", numpy_to_image_dict(frame.rgb, "rgb8", stamp_ns=t, frame_id=fid), t)
    if depth and frame.depth is not None:
        metres = np.nan_to_num(np.asarray(frame.depth, dtype=np.float32), nan=0.0)
        writer.write("depth", numpy_to_image_dict(metres, "32FC1", stamp_ns=t, frame_id=fid), t)
    for key, ids in (("objects", frame.gt_objects), ("parts", frame.gt_parts)):
        if ids is not None:
            writer.write(key, numpy_to_image_dict(np.asarray(ids, dtype=np.uint16), "16UC1", t, fid), t)
    truth = frame.gt_depth if frame.gt_depth is not None else frame.depth
    if not (depth and frame.depth is not None) and truth is not None and frame.gt_objects is not None:
        # no depth camera in the bag: the annotations carry the scene's 3D, for the simulated backend
        metres = np.nan_to_num(np.asarray(truth, dtype=np.float32), nan=0.0)
        writer.write("gt_depth", numpy_to_image_dict(metres, "32FC1", stamp_ns=t, frame_id=fid), t)
    if poses:
        pose = {"header": header_dict(t, WORLD_FRAME), "pose": matrix_to_pose_dict(frame.pose_c2w)}
        writer.write("pose", pose, t)


def _stamped(frame: Frame | None) -> tuple[int, np.ndarray] | None:
    return None if frame is None else (frame.stamp_ns, np.asarray(frame.pose_c2w, dtype=np.float64))


def _write_stream(
    writer: _Rosbag2McapWriter,
    frames: Iterable[Frame],
    labels: SceneLabels,
    compressed: bool,
    default_gap_ns: int,
    depth: bool = True,
    poses: bool = True,
) -> int:
    labels_msg = {"data": labels.to_json()}
    count = 0
    for prev, cur, nxt in _with_neighbours(frames):
        (before, after), mid = tf_samples_around(_stamped(prev), _stamped(cur), _stamped(nxt), default_gap_ns)
        if prev is None:
            if poses:
                static = {"transforms": [
                    matrix_to_transform_stamped_dict(LINK_T_OPTICAL, BODY_FRAME, OPTICAL_FRAME, before[0])
                ]}
                writer.write("tf_static", static, before[0])
            writer.write("labels", labels_msg, before[0])
        if poses:
            writer.write("tf", _tf_dict(before[1], before[0]), before[0])
        _write_frame(writer, cur, compressed, depth, poses)
        if count > 0 and count % LABELS_EVERY == 0:
            writer.write("labels", labels_msg, cur.stamp_ns)
        if poses:
            writer.write("tf", _tf_dict(after[1], after[0]), after[0])
            if mid is not None:
                writer.write("tf", _tf_dict(mid[1], mid[0]), mid[0])
        count += 1
    return count


def _progress(frames: Iterable[Frame], enabled: bool, total: int | None) -> Iterable[Frame]:
    if not enabled:
        return frames
    from tqdm import tqdm

    return tqdm(frames, total=total, unit="frame", desc="writing bag", leave=False)


def write_scene_bag(
    path: str | os.PathLike,
    frames: Iterable[Frame],
    labels: SceneLabels,
    compressed: bool = False,
    rate_hz: float | None = 10.0,
    progress: bool = True,
    total: int | None = None,
    depth: bool = True,
    poses: bool = True,
) -> BagSummary:
    """Write ``frames`` (with their depth and ground-truth ids, when present) and ``labels`` as a rosbag2 bag.

    ``path`` ending in ``.mcap`` -> one MCAP file; otherwise a rosbag2 directory ``path/`` with ``metadata.yaml``
    and ``<name>_0.mcap`` (an existing directory is replaced only if it is empty or a rosbag2 bag).
    ``rate_hz`` re-stamps frame i at ``first stamp + i / rate_hz`` (None keeps the frames' own increasing stamps).
    ``compressed`` writes the RGB as JPEG on ``/camera/image_raw/compressed`` instead of raw rgb8.
    ``total`` (frame count) only sizes the progress bar. ``depth=False`` leaves out ``/camera/depth`` (an RGB-only
    bag; annotated frames' depth goes to ``/opennerf/gt/depth``, for the simulated backend only); ``poses=False``
    leaves out ``/camera/pose``, ``/tf`` and ``/tf_static`` (poses must then come from the images, e.g. structure
    from motion). Raises ValueError for unusable input (no frames,
    non-increasing stamps, wrong image types).
    """
    if rate_hz is not None and not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0 (or None to keep the frames' stamps), got {rate_hz}")
    target = Path(path)
    is_file = target.suffix == ".mcap"
    if not is_file and target.exists() and not _replaceable_bag_dir(target):
        raise ValueError(f"{target}: exists and is not a rosbag2 directory; choose another path or a .mcap name")
    target.parent.mkdir(parents=True, exist_ok=True)
    default_gap_ns = int(round(1e9 / (rate_hz or 10.0)))
    stream = _progress(restamp(frames, rate_hz), progress, total)

    # Everything goes to a temporary sibling first so a crash or Ctrl-C never leaves a half-written bag behind.
    if is_file:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        tmp_file, tmp_dir = Path(tmp_name), None
        mcap_name = target.name
    else:
        tmp_dir = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
        os.chmod(tmp_dir, 0o755)  # mkdtemp makes it private; a bag directory should be as readable as a file
        mcap_name = f"{target.name}_0.mcap"
        tmp_file = tmp_dir / mcap_name
        fd = os.open(tmp_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        with os.fdopen(fd, "wb") as out:
            writer = _Rosbag2McapWriter(out)
            num_frames = _write_stream(writer, stream, labels, compressed, default_gap_ns, depth, poses)
            if num_frames == 0:
                raise ValueError("write_scene_bag: no frames to write")
            info = writer.finish(mcap_name)
        if is_file:
            os.chmod(tmp_file, 0o644)
            os.replace(tmp_file, target)
            mcap_path = target
        else:
            (tmp_dir / "metadata.yaml").write_text(yaml.safe_dump(info, sort_keys=False), encoding="utf-8")
            _swap_in_directory(tmp_dir, target)
            mcap_path = target / mcap_name
    except BaseException:
        if tmp_dir is not None:
            shutil.rmtree(tmp_dir, ignore_errors=True)
        else:
            tmp_file.unlink(missing_ok=True)
        raise
    return BagSummary(target, mcap_path, num_frames, writer.start_ns or 0, writer.end_ns or 0, dict(writer.counts))


def _replaceable_bag_dir(path: Path) -> bool:
    return path.is_dir() and (not any(path.iterdir()) or (path / "metadata.yaml").is_file())


def _swap_in_directory(new: Path, target: Path) -> None:
    """Rename ``new`` to ``target``, replacing an existing bag directory (old one moved aside, then removed)."""
    if not target.exists():
        os.replace(new, target)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
    os.replace(target, old / target.name)
    os.replace(new, target)
    shutil.rmtree(old, ignore_errors=True)
