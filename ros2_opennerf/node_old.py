"""``opennerf_node``: live posed images -> keyframes -> 2D stage and training in workers -> the Query service.

A thin node over the engine: callbacks convert messages to numpy (``msg_adapters``), feed the one stamp-matching code
path (:class:`ros2_opennerf.frames.FrameAssembler`, shared with the bag replay), select keyframes
(:mod:`ros2_opennerf.keyframes`) and enqueue them. Two worker threads do the work: the 2D stage
(``Engine.add_keyframe``) and training (``Engine.train_step``, once ``min_keyframes`` keyframes are in). The Query
service answers from ``Engine.snapshot()`` (a copy made under the engine lock in milliseconds), in its own callback
group of a multi-threaded executor, so a query never waits for the 2D stage and pauses training only for the copy.

Topics (node name ``opennerf``): subscribes ``image_topic`` (Image, or CompressedImage found from the graph or set by
``image_transport``), ``camera_info_topic``, ``pose_topic`` (PoseStamped or Odometry), ``depth_topic`` and the
ground-truth streams of the simulated backend (``labels_topic``, transient local; ``gt_objects_topic``,
``gt_parts_topic``). Publishes ``~/segmented_cloud`` (PointCloud2 x, y, z, rgb, relevancy; transient local),
``~/relevancy`` (32FC1), ``~/overlay`` (rgb8) of the last query and ``~/status`` (std_msgs/String JSON) every
``status_period_s``. Services: ``~/query`` (opennerf_interfaces/srv/Query), ``~/save_checkpoint`` (std_srvs/Trigger).
Parameters: :data:`PARAMETERS` (defaults also in ``config/opennerf.yaml``).
"""

from __future__ import annotations

import json
import math
import os
import queue
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger

import msg_adapters
from opennerf_core.types import Frame, SceneLabels
from ros2_opennerf.frames import FrameAssembler
from ros2_opennerf.keyframes import (
    BufferConfig,
    KeyframeBuffer,
    KeyframeSelector,
    SelectionConfig,
    keyframe_nbytes,
)

NODE_NAME = "opennerf"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
ID_ENCODINGS = ("16UC1", "mono16", "mono8", "8UC1", "32SC1")


# ----- parameters: declared in one place --------------------------------------------------------------------------


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: default (its type too), description, whether it may change at run time, and its check."""

    name: str
    default: Any
    description: str
    dynamic: bool = False
    """True: may be set while running (applied at once); False: read-only after start."""
    check: Callable[[Any], bool] | None = None
    expected: str = ""
    """What a valid value is, for the refusal reason."""


def _nonneg(v: float) -> bool:
    return math.isfinite(v) and v >= 0


def _positive(v: float) -> bool:
    return math.isfinite(v) and v > 0


def _topic(v: str) -> bool:
    return v == "" or (v.startswith("/") and " " not in v)


PARAMETERS: tuple[ParamSpec, ...] = (
    # topics
    ParamSpec("image_topic", "/camera/image_raw", "Colour image topic (sensor_msgs/Image or CompressedImage).",
              check=lambda v: v.startswith("/"), expected="an absolute topic name"),
    ParamSpec("image_transport", "auto", "auto (Image, else <image_topic>/compressed, from the graph), raw or "
              "compressed.", check=lambda v: v in ("auto", "raw", "compressed"), expected="auto, raw or compressed"),
    ParamSpec("camera_info_topic", "/camera/camera_info", "sensor_msgs/CameraInfo of the image.",
              check=lambda v: v.startswith("/"), expected="an absolute topic name"),
    ParamSpec("pose_topic", "/camera/pose", "Pose of the camera optical frame in fixed_frame (PoseStamped or "
              "Odometry); empty: TF (/tf, /tf_static) when tf2 messages are importable.",
              check=_topic, expected="an absolute topic name or empty"),
    ParamSpec("pose_type", "auto", "auto (from the graph), PoseStamped or Odometry.",
              check=lambda v: v in ("auto", "PoseStamped", "Odometry"), expected="auto, PoseStamped or Odometry"),
    ParamSpec("depth_topic", "/camera/depth", "Optional depth Image (16UC1 mm or 32FC1 m) aligned with the image; "
              "empty: none.", check=_topic, expected="an absolute topic name or empty"),
    ParamSpec("fixed_frame", "world", "Frame of the poses and of every output (clouds, boxes).",
              check=lambda v: bool(v.strip("/")), expected="a non-empty frame id"),
    ParamSpec("labels_topic", "/opennerf/gt/labels", "std_msgs/String SceneLabels JSON (simulated backend).",
              check=_topic, expected="an absolute topic name or empty"),
    ParamSpec("gt_objects_topic", "/opennerf/gt/objects", "16UC1 object-id images (simulated backend).",
              check=_topic, expected="an absolute topic name or empty"),
    ParamSpec("gt_parts_topic", "/opennerf/gt/parts", "16UC1 part-id images (simulated backend).",
              check=_topic, expected="an absolute topic name or empty"),
    ParamSpec("sensor_queue_depth", 10, "History depth of the sensor-data QoS subscriptions.",
              check=lambda v: 1 <= v <= 1000, expected="an integer in [1, 1000]"),
    ParamSpec("sensor_reliability", "auto", "Reliability of the image, depth, camera_info and annotation "
              "subscriptions: best_effort (sensor data), reliable, or auto (reliable where every publisher of the "
              "topic offers it, else best effort; decided when the topic first has a publisher). Over DDS, "
              "best-effort delivery of 1 MB images drops many of them.",
              check=lambda v: v in ("auto", "best_effort", "reliable"), expected="auto, best_effort or reliable"),
    # stamp matching
    ParamSpec("slop_s", 0.02, "Largest stamp difference (s) between an image and the samples matched to it.",
              dynamic=True, check=lambda v: _nonneg(v) and v <= 10, expected="a value in [0, 10] seconds"),
    ParamSpec("max_pose_gap_s", 0.5, "Largest gap (s) between two pose samples that is interpolated.",
              dynamic=True, check=lambda v: _nonneg(v) and v <= 60, expected="a value in [0, 60] seconds"),
    ParamSpec("max_wait_s", 1.0, "An image is matched with what there is once stamps this much newer arrived (s).",
              dynamic=True, check=lambda v: _nonneg(v) and v <= 60, expected="a value in [0, 60] seconds"),
    ParamSpec("max_pending_images", 32, "Images waiting for a match at most (the oldest is decided first).",
              check=lambda v: 1 <= v <= 10000, expected="an integer in [1, 10000]"),
    # keyframes
    ParamSpec("keyframe_min_translation", 0.05, "Metres moved since the last keyframe that make a keyframe.",
              dynamic=True, check=_nonneg, expected="a finite value >= 0"),
    ParamSpec("keyframe_min_rotation_deg", 5.0, "Degrees turned since the last keyframe that make a keyframe.",
              dynamic=True, check=_nonneg, expected="a finite value >= 0"),
    ParamSpec("keyframe_min_interval_s", 0.0, "No keyframe sooner than this after the last one (s).",
              dynamic=True, check=_nonneg, expected="a finite value >= 0"),
    ParamSpec("keyframe_max_interval_s", 0.0, "A keyframe after this long without one, even without motion (s; "
              "0 = never by time alone).", dynamic=True, check=_nonneg, expected="a finite value >= 0"),
    ParamSpec("max_keyframes", 300, "Keyframes kept at most; at the cap the most redundant one is dropped.",
              dynamic=True, check=lambda v: 2 <= v <= 100000, expected="an integer in [2, 100000]"),
    ParamSpec("max_keyframe_memory_mb", 2048.0, "Memory of the keyframes' arrays kept at most (MiB); at the cap the "
              "most redundant keyframe is dropped.", dynamic=True, check=_positive, expected="a finite value > 0"),
    ParamSpec("keyframe_queue_size", 16, "Keyframes waiting for the 2D stage at most (the oldest is dropped).",
              check=lambda v: 1 <= v <= 10000, expected="an integer in [1, 10000]"),
    # training
    ParamSpec("min_keyframes", 8, "Keyframes needed before training starts (the field is bounded by them).",
              dynamic=True, check=lambda v: v >= 1, expected="an integer >= 1"),
    ParamSpec("training_enabled", True, "Train while keyframes are available.", dynamic=True),
    ParamSpec("max_train_steps", 0, "Stop training after this many steps in total (0 = never stop).",
              dynamic=True, check=lambda v: v >= 0, expected="an integer >= 0"),
    ParamSpec("ready_steps", 100, "Training steps after which ~/status reports ready (a loaded checkpoint is "
              "ready at once).", dynamic=True, check=lambda v: v >= 0, expected="an integer >= 0"),
    # engine
    ParamSpec("backend", "simulated", "2D backend: simulated (driven by the gt streams) or onnx (real models).",
              check=lambda v: v in ("simulated", "onnx"), expected="simulated or onnx"),
    ParamSpec("models_dir", "", "Models directory of the onnx backend (see `opennerf models`)."),
    ParamSpec("onnx_tracker", "geometric", "Tracker of the onnx backend: geometric (poses + depth) or propagation "
              "(video segmentation; needs tracker_readout.onnx).",
              check=lambda v: v in ("geometric", "propagation"), expected="geometric or propagation"),
    ParamSpec("device", "auto", "Torch device: auto, cpu or cuda[:N].",
              check=lambda v: v in ("auto", "cpu") or v.startswith("cuda"), expected="auto, cpu or cuda[:N]"),
    ParamSpec("seed", 0, "Seed of ray sampling and the simulated backend.", check=lambda v: v >= 0,
              expected="an integer >= 0"),
    ParamSpec("field_resolution", 128, "Voxels along the scene box's longest side (density, colour).",
              check=lambda v: 8 <= v <= 1024, expected="an integer in [8, 1024]"),
    ParamSpec("embed_resolution", 128, "Voxels along the longest side of the finest embedding grid (coarser levels: "
              "1/2 and 1/4 of it).",
              check=lambda v: 8 <= v <= 1024, expected="an integer in [8, 1024]"),
    ParamSpec("rays_per_step", 4096, "Rays per training step.", check=lambda v: 16 <= v <= 1 << 20,
              expected="an integer in [16, 1048576]"),
    ParamSpec("train_max_width", 320, "Keyframes wider than this are downscaled for the 2D stage and training.",
              check=lambda v: 16 <= v <= 8192, expected="an integer in [16, 8192]"),
    ParamSpec("python_switch_interval_ms", 0.5, "sys.setswitchinterval of the node's process (ms; 0 keeps Python's "
              "5 ms): short turns let callbacks and queries in between the training thread's Python work.",
              check=lambda v: 0 <= v <= 100, expected="a number of milliseconds in [0, 100]"),
    ParamSpec("worker_nice", 10, "Niceness added to the 2D-stage and training threads (Linux; 0: none): callbacks "
              "and queries get the CPU first while those work.",
              check=lambda v: 0 <= v <= 19, expected="an integer in [0, 19]"),
    ParamSpec("torch_threads", 0, "Torch intra-op threads (0 = torch's default).", check=lambda v: 0 <= v <= 256,
              expected="an integer in [0, 256]"),
    # queries
    ParamSpec("query_relative_threshold", 0.5, "Default segmentation threshold: median + r * (max - median) of "
              "the relevancy (used when a request's threshold <= 0).", dynamic=True,
              check=lambda v: 0 <= v <= 1, expected="a value in [0, 1]"),
    ParamSpec("query_mode", "dot", "Relevancy: dot (the paper's) or pairwise (LERF-style against negatives).",
              dynamic=True, check=lambda v: v in ("dot", "pairwise"), expected="dot or pairwise"),
    ParamSpec("part_min_pixels", 100, "The part-level rule's N: points of the part level above the object level's "
              "maximum that select the part level.", dynamic=True, check=lambda v: v >= 1,
              expected="an integer >= 1"),
    ParamSpec("snapshot_max_age_steps", 25, "A query reuses the last snapshot while training advanced fewer steps.",
              dynamic=True, check=lambda v: v >= 0, expected="an integer >= 0"),
    ParamSpec("publish_results", True, "Publish each query's cloud, relevancy and overlay on ~/ topics.",
              dynamic=True),
    # checkpoints, status, logging
    ParamSpec("checkpoint_path", "opennerf_checkpoint.pt", "Where ~/save_checkpoint writes (atomically).",
              dynamic=True, check=lambda v: bool(v.strip()), expected="a non-empty file path"),
    ParamSpec("load_checkpoint", "", "Checkpoint loaded at start (the node answers queries at once); empty: none.",
              check=lambda v: v == "" or Path(os.path.expanduser(v)).is_file(), expected="an existing file or empty"),
    ParamSpec("status_period_s", 1.0, "Period of ~/status (s).", check=lambda v: 0.01 <= v <= 3600,
              expected="a value in [0.01, 3600] seconds"),
    ParamSpec("warn_throttle_s", 5.0, "The same warning is logged at most once per this many seconds.",
              dynamic=True, check=_nonneg, expected="a finite value >= 0"),
)
SPECS = {p.name: p for p in PARAMETERS}


def pyramid(finest: int) -> tuple[int, ...]:
    """Resolutions of a multi-resolution grid whose finest level is ``finest`` (1/4, 1/2, 1)."""
    return tuple(sorted({max(8, finest // 4), max(8, finest // 2), int(finest)}))


def parameter_defaults() -> dict[str, Any]:
    """name -> default of every parameter (what config/opennerf.yaml lists)."""
    return {p.name: p.default for p in PARAMETERS}


def validate_parameter(name: str, value: Any) -> str | None:
    """The refusal reason for ``name = value``, or None when it is valid."""
    spec = SPECS.get(name)
    if spec is None:
        return None  # parameters of rclpy itself (use_sim_time, ...)
    expected_type = type(spec.default)
    if expected_type is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, expected_type) or (expected_type is int and isinstance(value, bool)):
        return f"{name} = {value!r}: expected a {expected_type.__name__}"
    if spec.check is not None and not spec.check(value):
        return f"{name} = {value!r}: expected {spec.expected}"
    return None


class NodeConfigError(ValueError):
    """A configuration the node cannot start with (one line, names the parameter)."""


# ----- small helpers ----------------------------------------------------------------------------------------------


def _latched(depth: int = 1) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)


def _sensor(depth: int) -> QoSProfile:
    # Best effort accepts reliable and best-effort publishers alike (cameras use either).
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)


def _stamp_ns(msg: Any) -> int:
    return msg_adapters.stamp_to_ns(msg.header.stamp)


class QueryRejected(ValueError):
    """A request the node refuses; the message names the field and what was expected."""


def view_from_request(camera: Any, view_pose: Any) -> tuple[np.ndarray, np.ndarray, int, int] | None:
    """(K [3, 3], c2w [4, 4], width, height) from a request's camera and pose; None for an empty camera."""
    if int(camera.width) == 0:
        return None
    w, h = int(camera.width), int(camera.height)
    if h <= 0 or w * h > 4096 * 4096:
        raise QueryRejected(f"camera: size {w}x{h}: expected width and height in 1..4096 (width 0 = latest view)")
    K = np.asarray(camera.k, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise QueryRejected(f"camera.k: fx = {K[0, 0]}, fy = {K[1, 1]}: expected finite focal lengths > 0")
    try:
        c2w = msg_adapters.pose_to_matrix(view_pose)
    except ValueError as exc:
        raise QueryRejected(f"view_pose: {exc}; expected a finite unit quaternion") from None
    if not np.all(np.isfinite(c2w)):
        raise QueryRejected("view_pose: position is not finite")
    return K, c2w, w, h


# ----- the node ---------------------------------------------------------------------------------------------------


class OpenNerfNode(Node):
    """The live Open-NeRF node (see the module docstring)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.warnings: deque[str] = deque(maxlen=500)
        """Every warning raised (throttling applies to the log only), newest last."""
        self.warning_counts: Counter = Counter()
        self._warned_at: dict[str, float] = {}
        self._declare_parameters()
        p = self._params = {name: self.get_parameter(name).value for name in SPECS}

        if p["python_switch_interval_ms"] > 0:
            # Measured with bench/bench_node.py on 2 cores while training: image callback p99 108-222 ms -> 10 ms,
            # query p99 (one view) 125-185 ms -> 52 ms.
            sys.setswitchinterval(p["python_switch_interval_ms"] / 1000.0)
        if p["torch_threads"]:
            import torch

            torch.set_num_threads(int(p["torch_threads"]))
        self.fixed_frame = p["fixed_frame"].lstrip("/")
        self.engine, self.loaded_from_checkpoint = self._make_engine()
        # Heavy things load now (like a lifecycle node's on_configure), not in the first callback or query.
        _ = self.engine.backend
        self.engine.text_embedding("object")

        self.assembler = FrameAssembler(
            slop_ns=int(p["slop_s"] * 1e9), max_pending=p["max_pending_images"], fixed_frame=self.fixed_frame,
            max_pose_gap_ns=int(p["max_pose_gap_s"] * 1e9), max_wait_ns=int(p["max_wait_s"] * 1e9),
            expected_streams=self._expected_streams(),
        )
        self._assembler_lock = threading.Lock()
        self.selector = KeyframeSelector(self._selection_config())
        self.buffer = KeyframeBuffer(BufferConfig(p["max_keyframes"], p["max_keyframe_memory_mb"]))
        self._keyframes: queue.Queue[Frame] = queue.Queue(maxsize=p["keyframe_queue_size"])
        self._pending_labels: SceneLabels | None = None
        self._labels_lock = threading.Lock()
        self._keyframe_shape: tuple[int, int] | None = None  # (H, W) of the first keyframe: all must share it
        self._newest_stamp: int | None = None
        self._last_stamp: dict[str, int] = {}
        self.counters: Counter = Counter()
        """frames_received, frames_assembled, keyframes_selected, keyframes_skipped, queries, ..."""
        self.callback_seconds: deque[float] = deque(maxlen=10000)
        """Wall time of each image callback (for the benchmark)."""
        self.keyframe_seconds: deque[float] = deque(maxlen=10000)
        """Wall time of each keyframe's 2D stage."""
        self.query_seconds: deque[tuple[float, float]] = deque(maxlen=10000)
        """(answer, whole callback) wall time of each query: the engine's answer, and with the response filled and
        published (for the benchmark)."""
        self._stop = threading.Event()

        self._ingest_group = MutuallyExclusiveCallbackGroup()
        # Poses (and TF) get their own group: they are tiny and an image waits for its pose, so they must not queue
        # behind the conversion of large images when the CPU is busy (the assembler has its own lock).
        self._pose_group = MutuallyExclusiveCallbackGroup()
        self._query_group = MutuallyExclusiveCallbackGroup()
        self._status_group = MutuallyExclusiveCallbackGroup()
        self._save_group = MutuallyExclusiveCallbackGroup()
        self.cloud_pub = self.create_publisher(PointCloud2, "~/segmented_cloud", _latched())
        self.relevancy_pub = self.create_publisher(Image, "~/relevancy", _latched())
        self.overlay_pub = self.create_publisher(Image, "~/overlay", _latched())
        self.status_pub = self.create_publisher(String, "~/status", 10)
        self.create_service(self._query_type(), "~/query", self._on_query, callback_group=self._query_group)
        self.create_service(Trigger, "~/save_checkpoint", self._on_save, callback_group=self._save_group)
        self._subscribe_fixed_topics()
        self._image_sub = self._pose_sub = None
        self._discovery_timer = self.create_timer(0.25, self._discover, callback_group=self._ingest_group)
        self.create_timer(p["status_period_s"], self.publish_status, callback_group=self._status_group)
        self._apply_on_set = True

        self._workers = [
            threading.Thread(target=self._keyframe_worker, name="opennerf-2d", daemon=True),
            threading.Thread(target=self._training_worker, name="opennerf-train", daemon=True),
        ]
        for w in self._workers:
            w.start()
        state = "loaded " + p["load_checkpoint"] if self.loaded_from_checkpoint else "a new field"
        self.get_logger().info(f"ready to ingest {p['image_topic']}: {p['backend']} backend, {state}, "
                               f"training after {p['min_keyframes']} keyframes")

    # --- parameters ---
    def _declare_parameters(self) -> None:
        # One callback checks every set, on declaration (bad values from a YAML or the command line) and later.
        self._apply_on_set = False
        self.add_on_set_parameters_callback(self._on_set_parameters)
        try:
            for spec in PARAMETERS:
                descriptor = ParameterDescriptor(description=spec.description, read_only=not spec.dynamic)
                if spec.expected:
                    descriptor.additional_constraints = f"expected {spec.expected}"
                self.declare_parameter(spec.name, spec.default, descriptor)
        except (rclpy.exceptions.InvalidParameterValueException,
                rclpy.exceptions.InvalidParameterTypeException) as exc:
            raise NodeConfigError(f"parameter refused: {exc}") from None

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        """Refuse an invalid value with the reason; apply dynamic ones at once (rclpy refuses read-only ones)."""
        for param in params:
            reason = validate_parameter(param.name, param.value)
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
        if not self._apply_on_set:
            return SetParametersResult(successful=True)
        values = {**self._params, **{q.name: q.value for q in params if q.name in SPECS}}
        try:
            SelectionConfig(values["keyframe_min_translation"], values["keyframe_min_rotation_deg"],
                            values["keyframe_min_interval_s"], values["keyframe_max_interval_s"]).validate()
            BufferConfig(values["max_keyframes"], values["max_keyframe_memory_mb"]).validate()
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._params = values
        self._apply_dynamic()
        return SetParametersResult(successful=True)

    def _apply_dynamic(self) -> None:
        p = self._params
        with self._assembler_lock:
            self.assembler.slop_ns = int(p["slop_s"] * 1e9)
            self.assembler.max_pose_gap_ns = int(p["max_pose_gap_s"] * 1e9)
            self.assembler.max_wait_ns = int(p["max_wait_s"] * 1e9)
            self.selector.config = self._selection_config()
        self.buffer.config = BufferConfig(p["max_keyframes"], p["max_keyframe_memory_mb"])
        qc = self.engine.config.query
        qc.relative_threshold, qc.mode, qc.part_min_pixels = (
            p["query_relative_threshold"], p["query_mode"], p["part_min_pixels"])

    def _expected_streams(self) -> tuple[str, ...]:
        """Optional streams an image waits for (up to max_wait_s) even before their first message."""
        p = self._params
        streams = ["depth"] if p["depth_topic"] else []
        if p["backend"] == "simulated":
            streams += [k for k, name in (("objects", "gt_objects_topic"), ("parts", "gt_parts_topic")) if p[name]]
        return tuple(streams)

    def _selection_config(self) -> SelectionConfig:
        p = self._params
        return SelectionConfig(p["keyframe_min_translation"], p["keyframe_min_rotation_deg"],
                               p["keyframe_min_interval_s"], p["keyframe_max_interval_s"])

    def _make_engine(self):
        from opennerf_core.engine import Engine, EngineConfig
        from opennerf_core.field import FieldConfig
        from opennerf_core.query import QueryConfig
        from opennerf_core.training import TrainerConfig

        p = self._params
        query = {"relative_threshold": p["query_relative_threshold"], "mode": p["query_mode"],
                 "part_min_pixels": p["part_min_pixels"]}
        options = {"models_dir": p["models_dir"], "tracker": p["onnx_tracker"]} if p["backend"] == "onnx" else {}
        if p["load_checkpoint"]:
            path = os.path.expanduser(p["load_checkpoint"])
            try:
                engine = Engine.load_checkpoint(path, {"device": p["device"], "query": query})
            except (ValueError, FileNotFoundError) as exc:
                raise NodeConfigError(f"load_checkpoint: {exc}") from None
            return engine, True
        config = EngineConfig(
            backend=p["backend"], backend_options=options, device=p["device"], seed=p["seed"],
            field=FieldConfig(resolution=p["field_resolution"], color_levels=pyramid(p["field_resolution"]),
                              embed_levels=pyramid(p["embed_resolution"])),
            trainer=TrainerConfig(rays_per_step=p["rays_per_step"]), query=QueryConfig(**query),
            train_max_width=p["train_max_width"],
            # The training thread refreshes the query snapshot, so a query never waits for a training step.
            snapshot_every=max(1, int(p["snapshot_max_age_steps"]) // 2),
        )
        try:
            return Engine(config), False
        except ValueError as exc:
            raise NodeConfigError(f"engine: {exc}") from None

    @staticmethod
    def _query_type():
        from opennerf_interfaces.srv import Query

        return Query

    # --- warnings ---
    def warn(self, key: str, message: str) -> None:
        """A warning naming the input and what was expected; logged at most once per ``warn_throttle_s`` per key."""
        self.warnings.append(message)
        self.warning_counts[key] += 1
        now = time.monotonic()
        if now - self._warned_at.get(key, -math.inf) >= self._params["warn_throttle_s"]:
            self._warned_at[key] = now
            repeats = self.warning_counts[key]
            self.get_logger().warning(message + (f" ({repeats} so far)" if repeats > 1 else ""))

    # --- subscriptions ---
    def _subscribe_fixed_topics(self) -> None:
        p, g = self._params, self._ingest_group
        self._pending_sensor_topics = [(CameraInfo, p["camera_info_topic"], self._on_camera_info)]
        if p["depth_topic"]:
            self._pending_sensor_topics.append((Image, p["depth_topic"], self._on_depth))
        for kind, name in (("objects", "gt_objects_topic"), ("parts", "gt_parts_topic")):
            if p[name]:
                self._pending_sensor_topics.append((Image, p[name], lambda m, k=kind: self._on_annotation(k, m)))
        self._subscribe_sensor_topics()
        if p["labels_topic"]:
            self.create_subscription(String, p["labels_topic"], self._on_labels, _latched(), callback_group=g)

    def _sensor_qos(self, topic: str) -> QoSProfile | None:
        """The QoS of a sensor subscription to ``topic``; None while ``auto`` waits for a publisher."""
        mode = self._params["sensor_reliability"]
        qos = _sensor(self._params["sensor_queue_depth"])
        if mode == "reliable":
            qos.reliability = ReliabilityPolicy.RELIABLE
        elif mode == "auto":
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                return None
            if all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos):
                qos.reliability = ReliabilityPolicy.RELIABLE
        return qos

    def _subscribe_sensor_topics(self) -> None:
        """Subscribe the fixed sensor topics whose QoS is decided (all at once unless ``auto`` waits)."""
        waiting = []
        for msg_type, topic, callback in self._pending_sensor_topics:
            qos = self._sensor_qos(topic)
            if qos is None:
                waiting.append((msg_type, topic, callback))
                continue
            # One group per topic: each stream stays in order, and a busy stream does not hold the others up
            # (their samples would age past max_wait_s while they queue); the assembler has its own lock.
            self.create_subscription(msg_type, topic, callback, qos, callback_group=MutuallyExclusiveCallbackGroup())
        self._pending_sensor_topics = waiting

    def _topic_types(self) -> dict[str, list[str]]:
        return dict(self.get_topic_names_and_types())

    def _discover(self) -> None:
        """Subscribe the image and pose topics once their types are known (from the parameters or the graph)."""
        p = self._params
        types = None
        if self._image_sub is None:
            topic, msg_type = p["image_topic"], None
            if p["image_transport"] == "raw":
                msg_type = Image
            elif p["image_transport"] == "compressed":
                msg_type = CompressedImage
                topic = topic if topic.endswith("/compressed") else topic + "/compressed"
            else:
                types = self._topic_types()
                if IMAGE_TYPE in types.get(topic, []):
                    msg_type = Image
                elif COMPRESSED_TYPE in types.get(topic, []):
                    msg_type = CompressedImage
                elif COMPRESSED_TYPE in types.get(topic + "/compressed", []):
                    topic, msg_type = topic + "/compressed", CompressedImage
            qos = self._sensor_qos(topic) if msg_type is not None else None
            if msg_type is None or qos is None:
                self.warn("waiting for image topic", f"image_topic {topic}: no publisher yet; expected {IMAGE_TYPE} "
                          f"on it or {COMPRESSED_TYPE} on {topic}/compressed (set image_transport to skip the wait)")
            else:
                self._image_topic = topic
                self._image_sub = self.create_subscription(msg_type, topic, self._on_image, qos,
                                                           callback_group=MutuallyExclusiveCallbackGroup())
                reliability = "reliable" if qos.reliability == ReliabilityPolicy.RELIABLE else "best effort"
                self.get_logger().info(f"subscribed {topic} ({msg_type.__name__}, {reliability})")
        if self._pose_sub is None:
            self._pose_sub = self._subscribe_pose(types)
        if self._pending_sensor_topics:
            self._subscribe_sensor_topics()
        if self._image_sub is not None and self._pose_sub is not None and not self._pending_sensor_topics:
            self._discovery_timer.cancel()

    def _subscribe_pose(self, types: dict | None) -> Any:
        p, g = self._params, self._pose_group
        qos = _sensor(max(50, p["sensor_queue_depth"]))
        topic = p["pose_topic"]
        if not topic:
            try:
                from tf2_msgs.msg import TFMessage
            except ImportError:
                self.get_logger().error(
                    "pose_topic is empty and tf2 messages (tf2_msgs) are not importable here, so there is no pose "
                    "source: set pose_topic to a PoseStamped or Odometry topic, or publish one from a bag with "
                    "`opennerf play BAG --pose-from-tf FIXED_FRAME`")
                return False  # not None: stop trying
            self.create_subscription(TFMessage, "/tf", lambda m: self._on_tf(m, False), qos, callback_group=g)
            self.create_subscription(TFMessage, "/tf_static", lambda m: self._on_tf(m, True), _latched(100),
                                     callback_group=g)
            self.get_logger().info(f"poses from /tf + /tf_static in fixed frame {self.fixed_frame}")
            return True
        kind = p["pose_type"]
        if kind == "auto":
            found = (types if types is not None else self._topic_types()).get(topic, [])
            kind = "PoseStamped" if POSE_STAMPED_TYPE in found else "Odometry" if ODOMETRY_TYPE in found else None
        if kind is None:
            self.warn("waiting for pose topic", f"pose_topic {topic}: no publisher yet; expected "
                      f"{POSE_STAMPED_TYPE} or {ODOMETRY_TYPE} (set pose_type to skip the wait)")
            return None
        msg_type = PoseStamped if kind == "PoseStamped" else Odometry
        self.get_logger().info(f"subscribed {topic} ({kind})")
        return self.create_subscription(msg_type, topic, self._on_pose, qos, callback_group=g)

    # --- callbacks: convert, copy, enqueue ---
    def _check_order(self, stream: str, topic: str, stamp: int) -> None:
        last = self._last_stamp.get(stream)
        if last is not None and stamp < last:
            self.warn(f"{stream} out of order", f"{topic}: stamp {stamp} ns is older than the previous {last} ns; "
                      "expected increasing stamps (matched only while its pose is still buffered)")
        self._last_stamp[stream] = max(stamp, last or stamp)

    def _on_image(self, msg: Any) -> None:
        t0 = time.perf_counter()
        self.counters["frames_received"] += 1
        topic = self._image_topic
        try:
            rgb = msg_adapters.image_to_rgb(msg)
        except ValueError as exc:
            self.warn("image encoding", f"image {topic}: {exc}")
            return
        stamp = _stamp_ns(msg)
        if stamp == 0:
            self.warn("image stamp", f"image {topic}: header.stamp is 0; expected the capture time")
            return
        self._check_order("image", topic, stamp)
        self._feed(stamp, lambda a: a.add_image(stamp, rgb, msg.header.frame_id))
        self.callback_seconds.append(time.perf_counter() - t0)

    def _on_camera_info(self, msg: Any) -> None:
        topic = self._params["camera_info_topic"]
        try:
            camera = msg_adapters.camera_info_to_intrinsics(msg)
        except ValueError as exc:
            self.warn("camera_info", f"camera_info {topic}: {exc}")
            return
        K = camera.K
        if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and camera.width > 0 and camera.height > 0):
            self.warn("camera_info", f"camera_info {topic}: K has fx={K[0, 0]}, fy={K[1, 1]}, size "
                      f"{camera.width}x{camera.height}; expected a calibrated camera (fx, fy > 0, size > 0)")
            return
        self._feed(_stamp_ns(msg), lambda a: a.add_camera_info(_stamp_ns(msg), camera), newest=False)

    def _on_pose(self, msg: Any) -> None:
        topic = self._params["pose_topic"]
        frame = msg.header.frame_id.lstrip("/")
        if frame and frame != self.fixed_frame:
            self.warn("pose frame", f"pose {topic}: frame_id {frame!r}; expected fixed_frame {self.fixed_frame!r} "
                      "(set the fixed_frame parameter)")
            return
        try:
            T = (msg_adapters.odometry_to_matrix(msg) if isinstance(msg, Odometry)
                 else msg_adapters.pose_stamped_to_matrix(msg))
        except ValueError as exc:
            self.warn("invalid pose", f"pose {topic}: {exc}; expected a finite position and unit quaternion")
            return
        stamp = _stamp_ns(msg)
        self._check_order("pose", topic, stamp)
        self._feed(stamp, lambda a: a.add_pose(stamp, T), newest=np.all(np.isfinite(T)))

    def _on_tf(self, msg: Any, static: bool) -> None:
        try:
            edges = msg_adapters.tf_message_to_transforms(msg, static=static)
        except ValueError as exc:
            self.warn("invalid transform", f"{'/tf_static' if static else '/tf'}: {exc}")
            return
        for edge in edges:
            self._feed(edge.stamp_ns, lambda a, e=edge: a.add_transform(e), newest=not static)

    def _on_depth(self, msg: Any) -> None:
        topic = self._params["depth_topic"]
        if msg.encoding not in DEPTH_ENCODINGS:
            self.warn("depth encoding", f"depth {topic}: encoding {msg.encoding!r}; expected one of "
                      f"{', '.join(DEPTH_ENCODINGS)}")
            return
        try:
            depth = msg_adapters.image_to_numpy(msg).copy()
        except ValueError as exc:
            self.warn("depth encoding", f"depth {topic}: {exc}")
            return
        self._feed(_stamp_ns(msg), lambda a: a.add_depth(_stamp_ns(msg), depth))

    def _on_annotation(self, kind: str, msg: Any) -> None:
        topic = self._params[f"gt_{kind}_topic"]
        if msg.encoding not in ID_ENCODINGS:
            self.warn(f"{kind} encoding", f"gt {kind} {topic}: encoding {msg.encoding!r}; expected one of "
                      f"{', '.join(ID_ENCODINGS)}")
            return
        try:
            ids = msg_adapters.image_to_numpy(msg).copy()
        except ValueError as exc:
            self.warn(f"{kind} encoding", f"gt {kind} {topic}: {exc}")
            return
        self._feed(_stamp_ns(msg), lambda a: a.add_annotation(kind, _stamp_ns(msg), ids))

    def _on_labels(self, msg: Any) -> None:
        try:
            labels = SceneLabels.from_json(str(msg.data))
        except ValueError as exc:
            self.warn("labels", f"labels {self._params['labels_topic']}: {exc}")
            return
        with self._labels_lock:  # applied by the 2D worker between keyframes
            if self._pending_labels is None:
                self._pending_labels = SceneLabels()
            self._pending_labels.merge(labels)

    def _feed(self, stamp: int, add: Callable[[FrameAssembler], str | None], newest: bool = True) -> None:
        """Add one converted sample to the assembler, then hand the frames it decides to keyframe selection."""
        with self._assembler_lock:
            reason = add(self.assembler)
            if reason is None and newest:
                self._newest_stamp = max(self._newest_stamp or stamp, stamp)
            # Stamps, not the wall clock, decide when to stop waiting: bags replay old stamps.
            frames = self.assembler.poll(self._newest_stamp)
            drops = self.assembler.pop_drops()
            # Offered under the lock: pose and image callbacks run in different groups, and keyframe selection
            # must see the frames once each and in stamp order (it only compares poses and enqueues).
            for frame in frames:
                self._offer(frame)
        for line in drops:
            self.warn(line.split(":", 1)[0], f"frame matching: {line}")

    def _offer(self, frame: Frame) -> None:
        self.counters["frames_assembled"] += 1
        shape = frame.rgb.shape[:2]
        if self._keyframe_shape is not None and shape != self._keyframe_shape:
            self.warn("image size changed", f"image at {frame.stamp_ns} ns: size {shape[1]}x{shape[0]}; expected "
                      f"{self._keyframe_shape[1]}x{self._keyframe_shape[0]} like the keyframes (restart the node "
                      "for a new camera size)")
            return
        if self.engine.config.backend == "simulated" and frame.gt_objects is None:
            self.warn("no gt objects", f"image at {frame.stamp_ns} ns: no {self._params['gt_objects_topic']} id "
                      "image within slop_s; expected one per image for the simulated backend")
            return
        accepted, why = self.selector.consider(frame.stamp_ns, frame.pose_c2w)
        if not accepted:
            self.counters["keyframes_skipped"] += 1
            return
        self._keyframe_shape = shape
        self.counters["keyframes_selected"] += 1
        try:
            self._keyframes.put_nowait(frame)
        except queue.Full:
            try:
                self._keyframes.get_nowait()  # the oldest waiting keyframe: the newest views matter more
            except queue.Empty:
                pass
            self._keyframes.put_nowait(frame)
            self.counters["keyframes_dropped_behind"] += 1
            self.warn("2d stage behind", f"2D stage is behind: dropped a waiting keyframe (keyframe_queue_size "
                      f"{self._params['keyframe_queue_size']}); expected fewer keyframes per second")

    # --- workers ---
    def _take_labels(self) -> None:
        with self._labels_lock:
            labels, self._pending_labels = self._pending_labels, None
        if labels is not None:
            self.engine.set_labels(labels)

    def _lower_priority(self) -> None:
        """Make the calling worker thread nicer by ``worker_nice`` (Linux schedules threads by their own nice value;
        threads it starts inherit it), so that on a small CPU the executor's callbacks and queries run first."""
        nice = self._params["worker_nice"]
        if nice <= 0 or not hasattr(os, "setpriority") or not sys.platform.startswith("linux"):
            return
        tid = threading.get_native_id()
        try:
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
        except OSError as exc:
            self.warn("worker_nice", f"worker_nice {nice}: could not lower {threading.current_thread().name}'s "
                      f"priority ({exc}); expected a Linux thread that may raise its nice value")

    def _keyframe_worker(self) -> None:
        self._lower_priority()
        while not self._stop.is_set():
            try:
                frame = self._keyframes.get(timeout=0.1)
            except queue.Empty:
                continue
            self._take_labels()
            while self.engine.config.backend == "simulated" and not self.engine.labels.objects:
                if self._stop.wait(0.1):
                    return
                self._take_labels()
                self.warn("waiting for labels", f"simulated backend: waiting for {self._params['labels_topic']} "
                          "(std_msgs/String SceneLabels JSON, transient local) before the 2D stage")
            t0 = time.perf_counter()
            try:
                knowledge = self.engine.add_keyframe(frame)
            except (ValueError, RuntimeError) as exc:
                self.warn("2d stage", f"keyframe at {frame.stamp_ns} ns: {exc}")
                continue
            self.keyframe_seconds.append(time.perf_counter() - t0)
            kept = self.engine.store.keyframes[-1].frame
            nbytes = keyframe_nbytes(kept.rgb, kept.depth, kept.gt_objects, kept.gt_parts, knowledge.background,
                                     *knowledge.rows.values())
            self.buffer.add(kept.pose_c2w, nbytes)
            for position in self.buffer.evictions():
                self.engine.remove_keyframe(position)
                self.counters["keyframes_dropped_at_cap"] += 1

    def can_train(self) -> bool:
        p = self._params
        limit = p["max_train_steps"]
        return (p["training_enabled"] and len(self.engine.store) >= p["min_keyframes"]
                and (limit == 0 or self.engine.step_count < limit))

    def _training_worker(self) -> None:
        self._lower_priority()
        while not self._stop.is_set():
            if not self.can_train():
                self._stop.wait(0.05)
                continue
            try:
                self.engine.train_step()
            except (ValueError, RuntimeError) as exc:
                self.warn("training", f"training step {self.engine.step_count}: {exc}")
                self._stop.wait(1.0)

    # --- status ---
    @property
    def ready(self) -> bool:
        if self.engine.model is None:
            return False
        return self.loaded_from_checkpoint or self.engine.step_count >= self._params["ready_steps"]

    def status(self) -> dict:
        e = self.engine
        losses = e.trainer.last_losses if e.trainer is not None else {}
        stats = self.assembler.stats()
        return {
            "frames_received": self.counters["frames_received"],
            "frames_assembled": self.counters["frames_assembled"],
            "keyframes": len(e.store),
            "keyframes_selected": self.counters["keyframes_selected"],
            "keyframes_dropped": self.counters["keyframes_dropped_at_cap"] + self.counters["keyframes_dropped_behind"],
            "keyframe_queue": self._keyframes.qsize(),
            "keyframe_memory_mb": round(self.buffer.nbytes / 2**20, 2),
            "objects_tracked": e.kb.tracked_objects(),
            "training_steps": e.step_count,
            "training": self.can_train(),
            "loss": float(losses.get("loss", float("nan"))),
            "psnr": float(losses.get("psnr", float("nan"))),
            "ready": self.ready,
            "queries": self.counters["queries"],
            "dropped": dict(stats.dropped),
            "warnings": sum(self.warning_counts.values()),
        }

    def publish_status(self) -> None:
        text = json.dumps(self.status(), allow_nan=True)
        self.status_pub.publish(String(data=text))

    # --- services ---
    def answer(self, request: Any):
        """Run one query request -> QueryResult; raises QueryRejected / ValueError naming the bad field."""
        text = (request.text or "").strip()
        if not text:
            raise QueryRejected("text is empty: expected a phrase such as 'mug'")
        level = request.level.strip() or "auto"
        threshold = float(request.threshold)
        if not math.isfinite(threshold):
            raise QueryRejected(f"threshold {threshold}: expected a finite number (<= 0: the configured default)")
        negatives = [n.strip() for n in request.negatives]
        if any(not n for n in negatives):
            raise QueryRejected("negatives: an empty phrase; expected non-empty phrases (or no negatives)")
        view = view_from_request(request.camera, request.view_pose)
        if self.engine.model is None:
            raise QueryRejected(
                f"not ready: {len(self.engine.store)} of min_keyframes {self._params['min_keyframes']} keyframes, "
                "training has not started; retry when ~/status reports ready")
        snap = self.engine.snapshot(max_age_steps=self._params["snapshot_max_age_steps"])
        result = self.engine.query(text, level=level, threshold=max(threshold, 0.0), negatives=negatives or None,
                                   max_points=int(request.max_points), view=view,
                                   render_image=bool(request.render_image), snapshot=snap)
        return result, snap.step

    def _on_query(self, request: Any, response: Any) -> Any:
        self.counters["queries"] += 1
        t0 = time.perf_counter()
        try:
            result, step = self.answer(request)
        except ValueError as exc:
            response.success, response.message = False, str(exc)
            self.warn("query", f"query {request.text[:60]!r} refused: {exc}")
            return response
        t_answer = time.perf_counter() - t0
        fill_response(response, result, self.fixed_frame, self.get_clock().now().nanoseconds)
        response.message = (f"{response.num_points} points at level {result.level_used} (threshold "
                            f"{result.threshold:.3f}, training step {step})")
        if self._params["publish_results"]:
            self.cloud_pub.publish(response.cloud)
            if result.image is not None:
                self.relevancy_pub.publish(response.relevancy)
                self.overlay_pub.publish(response.overlay)
        self.query_seconds.append((t_answer, time.perf_counter() - t0))
        return response

    def _on_save(self, request: Any, response: Any) -> Any:
        if self.engine.model is None:
            response.success, response.message = False, "nothing to save: training has not started"
            return response
        path = Path(os.path.expanduser(self._params["checkpoint_path"]))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # Held for the whole write: on CPU the state dict aliases the live weights that training updates.
            with self.engine.lock:
                self.engine.save_checkpoint(str(path))
        except OSError as exc:
            response.success, response.message = False, f"checkpoint_path {path}: {exc}"
            return response
        response.success, response.message = True, str(path)
        return response

    # --- shutdown ---
    def shutdown(self) -> None:
        """Stop the workers (a 2D stage or training step in progress finishes first)."""
        self._stop.set()
        for w in self._workers:
            w.join(timeout=30.0)


def fill_response(response: Any, result: Any, frame_id: str, stamp_ns: int) -> None:
    """QueryResult -> Query response fields (cloud, images, box, centroid, summary)."""
    from opennerf_core.outputs import overlay

    response.success = True
    response.cloud = msg_adapters.pointcloud2_from_arrays(
        result.points.astype(np.float32), result.colors, result.relevancy, frame_id=frame_id, stamp_ns=stamp_ns)
    response.num_points = int(len(result.points))
    response.max_relevancy = float(result.max_relevancy) if math.isfinite(result.max_relevancy) else 0.0
    response.level_used = result.level_used
    c = result.centroid
    response.centroid.x, response.centroid.y, response.centroid.z = (float(v) for v in c)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = result.box.rotation, result.box.center
    response.box_pose = msg_adapters.matrix_to_pose(T)
    response.box_size.x, response.box_size.y, response.box_size.z = (float(v) for v in result.box.size)
    if result.image is not None:
        image = np.ascontiguousarray(result.image, dtype=np.float32)
        response.relevancy = msg_adapters.numpy_to_image(image, "32FC1", stamp_ns, frame_id)
        if result.view_rgb is not None:
            blended = overlay(result.view_rgb, image, threshold=result.threshold)
            response.overlay = msg_adapters.numpy_to_image(blended, "rgb8", stamp_ns, frame_id)


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = OpenNerfNode()
        executor = MultiThreadedExecutor(num_threads=8)  # sensor streams, pose, query, status, save
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except NodeConfigError as exc:
        print(f"opennerf_node: {exc}", flush=True)
        code = 2
    finally:
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
