"""The node's parameters, declared in one place: name, default (its type too), description, whether it may change at
run time, and the check of a valid value (used on declaration, from a YAML or the command line, and on every set).

:class:`ParametersMixin` declares them on the node and applies the dynamic ones."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from ros2_opennerf.keyframes import BufferConfig, SelectionConfig


class NodeConfigError(ValueError):
    """A configuration the node cannot start with (one line, names the parameter)."""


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


def parse_extrinsic(text: str) -> np.ndarray | None:
    """'x y z qx qy qz qw' -> [4, 4] child_T_camera (None for an empty text); ValueError naming what is wrong."""
    from opennerf_core.transforms import quaternion_to_matrix

    if not text.strip():
        return None
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"camera_frame_extrinsic {text!r}: expected seven numbers 'x y z qx qy qz qw'") from None
    q = np.asarray(values[3:], np.float64)
    if len(values) != 7 or not np.all(np.isfinite(values)) or not np.linalg.norm(q) > 1e-9:
        raise ValueError(f"camera_frame_extrinsic {text!r}: expected seven finite numbers 'x y z qx qy qz qw' "
                         "with a non-zero quaternion")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(q / np.linalg.norm(q))
    T[:3, 3] = values[:3]
    return T


def _extrinsic_ok(text: str) -> bool:
    try:
        parse_extrinsic(text)
    except ValueError:
        return False
    return True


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
    ParamSpec("camera_frame_extrinsic", "", "Odometry only: the camera optical frame in the odometry's child frame, "
              "as 'x y z qx qy qz qw' (metres, unit quaternion); empty: /tf_static when tf2 messages are importable, "
              "else the child frame must be the image's frame (or empty).",
              check=lambda v: v.strip() == "" or _extrinsic_ok(v),
              expected="empty or seven finite numbers 'x y z qx qy qz qw' with a non-zero quaternion"),
    ParamSpec("fixed_frame", "world", "Frame of the poses and of every output (clouds, boxes).",
              check=lambda v: bool(v.strip("/")), expected="a non-empty frame id"),
    ParamSpec("labels_topic", "/opennerf/gt/labels", "std_msgs/String SceneLabels JSON (simulated backend).",
              check=_topic, expected="an absolute topic name or empty"),
    ParamSpec("gt_objects_topic", "/opennerf/gt/objects", "16UC1 object-id images (simulated backend).",
              check=_topic, expected="an absolute topic name or empty"),
    ParamSpec("gt_parts_topic", "/opennerf/gt/parts", "16UC1 part-id images (simulated backend).",
              check=_topic, expected="an absolute topic name or empty"),
    ParamSpec("gt_depth_topic", "/opennerf/gt/depth", "Ground-truth depth images (32FC1 metres or 16UC1 mm) for "
              "the simulated backend's viewing-angle and occlusion effects where there is no depth camera; the "
              "field never reads them.", check=_topic, expected="an absolute topic name or empty"),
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
    ParamSpec("max_image_pixels", 4096 * 4096, "Images (colour, depth, id; raw or compressed) with more pixels "
              "than this are refused before they are decoded.",
              check=lambda v: 1 <= v <= 1 << 28, expected="an integer in [1, 268435456]"),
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
    ParamSpec("max_map_memory_mb", 3072.0, "Cap on the map's memory (MiB): its blocks (every layer with its "
              "optimiser state) and, up to 15 % of it, the surface cloud that queries read; at the cap the least "
              "recently observed regions are dropped from the field (their objects stay in the fused table). "
              "0 = no cap.", check=lambda v: v >= 0 and v == v,
              expected="a finite value >= 0"),
    ParamSpec("field_resolution", 128, "Voxels along the longest side of the first keyframes' bound: fixes the voxel "
              "size of the map, which then grows wherever the cameras look (density, colour).",
              check=lambda v: 8 <= v <= 1024, expected="an integer in [8, 1024]"),
    ParamSpec("embed_resolution", 128, "Voxels along the longest side of the finest embedding grid (coarser levels: "
              "1/2 and 1/4 of it).",
              check=lambda v: 8 <= v <= 1024, expected="an integer in [8, 1024]"),
    ParamSpec("rays_per_step", 4096, "Rays per training step.", check=lambda v: 16 <= v <= 1 << 20,
              expected="an integer in [16, 1048576]"),
    ParamSpec("train_max_width", 320, "Keyframes wider than this are downscaled for training (the field's rays).",
              check=lambda v: 16 <= v <= 8192, expected="an integer in [16, 8192]"),
    ParamSpec("knowledge_max_width", 640, "Region proposals, masks, crops and tracking run on keyframes at up to "
              "this width (or the camera's, if smaller), independent of train_max_width; their maps are then "
              "resampled for training.", check=lambda v: 16 <= v <= 8192, expected="an integer in [16, 8192]"),
    ParamSpec("python_switch_interval_ms", 0.5, "sys.setswitchinterval of the node's process (ms; 0 keeps Python's "
              "5 ms): short turns let callbacks and queries in between the training thread's Python work.",
              check=lambda v: 0 <= v <= 100, expected="a number of milliseconds in [0, 100]"),
    ParamSpec("worker_nice", 10, "Niceness added to the 2D-stage and training threads (Linux; 0: none): callbacks "
              "and queries get the CPU first while those work.",
              check=lambda v: 0 <= v <= 19, expected="an integer in [0, 19]"),
    ParamSpec("malloc_arena_max", 2, "glibc malloc arenas at most (0 keeps glibc's 8 per core): threads that "
              "free what others allocated leave less memory stranded in arenas of their own (see heap.py).",
              check=lambda v: 0 <= v <= 1024, expected="an integer in [0, 1024]"),
    ParamSpec("malloc_mmap_threshold_mb", 8.0, "glibc serves blocks of at least this many MiB with mmap, which "
              "returns them to the system when freed (0: glibc's default, a threshold that rises to 32 MiB as blocks "
              "are freed, so the node's tensors of a few MB come from heaps where freed memory stays; see heap.py). "
              "8 kept the resident set of the corridor bench without depth at 4.9 GiB where it rose to 7.6.",
              check=lambda v: 0 <= v <= 32, expected="MiB in [0, 32]"),
    ParamSpec("heap_trim_period_s", 0.0, "Every this many seconds the training worker hands the heap's free pages "
              "back to the system (glibc malloc_trim; 0: never, the default): resident memory then follows what the "
              "node holds, but swings (the soak bench saw dips of 650 MB, grown back within 10 s).",
              check=lambda v: 0 <= v <= 86400, expected="seconds in [0, 86400]"),
    ParamSpec("torch_threads", 0, "Torch intra-op threads (0 = torch's default).", check=lambda v: 0 <= v <= 256,
              expected="an integer in [0, 256]"),
    # queries
    ParamSpec("query_relative_threshold", 0.5, "Default segmentation threshold: median + r * (max - median) of "
              "the relevancy (used when a request's threshold <= 0).", dynamic=True,
              check=lambda v: 0 <= v <= 1, expected="a value in [0, 1]"),
    ParamSpec("query_mode", "dot", "Relevancy: dot (the paper's) or pairwise (LERF-style against negatives).",
              dynamic=True, check=lambda v: v in ("dot", "pairwise"), expected="dot or pairwise"),
    ParamSpec("part_min_pixels", 100, "The part-level rule's N: pixels of the part level above the object level's "
              "maximum that select the part level (a map point counts the pixels it covers in the latest keyframe).",
              dynamic=True, check=lambda v: v >= 1,
              expected="an integer >= 1"),
    ParamSpec("snapshot_max_age_steps", 25, "A query reuses the last snapshot while training advanced fewer steps.",
              dynamic=True, check=lambda v: v >= 0, expected="an integer >= 0"),
    ParamSpec("query_threads", 4, "Executor threads beyond one per stream, so that several queries are answered "
              "at once (the Query service is in a reentrant callback group; queries read a snapshot, not the live "
              "field).", check=lambda v: 1 <= v <= 64, expected="an integer in [1, 64]"),
    ParamSpec("publish_results", True, "Publish each query's cloud, relevancy and overlay on ~/ topics.",
              dynamic=True),
    # checkpoints, status, logging
    ParamSpec("checkpoint_path", "checkpoint.safetensors", "Where ~/save_checkpoint (and checkpoint_on_exit) "
              "writes, atomically.",
              dynamic=True, check=lambda v: bool(v.strip()), expected="a non-empty file path"),
    ParamSpec("load_checkpoint", "", "Checkpoint loaded at start (the node answers queries at once, and training "
              "goes on with new keyframes); empty: none.",
              check=lambda v: v == "" or Path(os.path.expanduser(v)).exists(),
              expected="an existing checkpoint file or directory, or empty"),
    ParamSpec("checkpoint_on_exit", False, "Save a checkpoint to checkpoint_path when the node stops (SIGINT, "
              "SIGTERM) once training has started.", dynamic=True),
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




class ParametersMixin:
    """Declares :data:`PARAMETERS` on the node, checks every set and applies the dynamic ones at once."""

    _params: dict[str, Any]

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
        self._params = {name: self.get_parameter(name).value for name in SPECS}

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        """Refuse an invalid value with the reason; apply dynamic ones at once (rclpy refuses read-only ones)."""
        try:
            for param in params:
                reason = validate_parameter(param.name, param.value)
                if reason is not None:
                    return SetParametersResult(successful=False, reason=reason)
            if not self._apply_on_set:
                return SetParametersResult(successful=True)
            values = {**self._params, **{q.name: q.value for q in params if q.name in SPECS}}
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
