"""The node class and ``main``: builds the engine, the assembler and keyframe selection, the publishers, services,
subscriptions and workers from the parts in this package, and stops cleanly (saving a checkpoint when
``checkpoint_on_exit`` is set) on SIGINT / SIGTERM."""

from __future__ import annotations

import os
import queue
import sys
import threading
from collections import deque
from typing import Any

import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger

from opennerf_core.types import Frame, SceneLabels
from ros2_opennerf.frames import FrameAssembler
from ros2_opennerf.keyframes import BufferConfig, KeyframeBuffer, KeyframeSelector
from ros2_opennerf.node.core_log import forward_core_logs, stop_forwarding
from ros2_opennerf.node.edge import OdometryCamera
from ros2_opennerf.node.guard import GuardMixin
from ros2_opennerf.node.heap import Heap
from ros2_opennerf.node.ingest import IngestMixin, _latched
from ros2_opennerf.node.parameters import SPECS, NodeConfigError, ParametersMixin, parse_extrinsic, pyramid
from ros2_opennerf.node.services import ServicesMixin
from ros2_opennerf.node.status import StatusMixin
from ros2_opennerf.node.workers import WorkersMixin

NODE_NAME = "opennerf"
STREAM_THREADS = 8
"""Executor threads for the sensor streams, poses, status and saving; ``query_threads`` more answer queries."""


class OpenNerfNode(GuardMixin, ParametersMixin, IngestMixin, WorkersMixin, ServicesMixin, StatusMixin, Node):
    """The live Open-NeRF node (see the package docstring)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._params = {name: spec.default for name, spec in SPECS.items()}  # the guard reads warn_throttle_s
        self._init_guard()
        self._declare_parameters()
        p = self._params

        if p["python_switch_interval_ms"] > 0:
            # Measured with bench/bench_node.py on 2 cores while training: image callback p99 108-222 ms -> 10 ms,
            # query p99 (one view) 125-185 ms -> 52 ms.
            sys.setswitchinterval(p["python_switch_interval_ms"] / 1000.0)
        self._core_log = forward_core_logs(self.get_logger())  # the map's evictions, in the node's log
        self.heap = Heap()
        self.heap.limit_arenas(p["malloc_arena_max"])
        self.heap.mmap_above(int(p["malloc_mmap_threshold_mb"] * 1024 * 1024))
        if p["torch_threads"]:
            import torch

            torch.set_num_threads(int(p["torch_threads"]))
        self.fixed_frame = p["fixed_frame"].lstrip("/")
        self.odometry_camera = OdometryCamera(parse_extrinsic(p["camera_frame_extrinsic"]))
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
        self._publish_lock = threading.Lock()
        self._save_lock = threading.Lock()
        self._keyframe_shape: tuple[int, int] | None = None  # (H, W) of the first keyframe: all must share it
        self._newest_stamp: int | None = None
        self._last_stamp: dict[str, int] = {}
        self.callback_seconds: deque[float] = deque(maxlen=10000)
        """Wall time of each image callback (for the benchmark)."""
        self.keyframe_seconds: deque[float] = deque(maxlen=10000)
        """Wall time of each keyframe's 2D stage."""
        self.query_seconds: deque[tuple[float, float]] = deque(maxlen=10000)
        """(answer, whole callback) wall time of each query: the engine's answer, and with the response filled and
        published (for the benchmark)."""
        self._stop = threading.Event()
        self._saved_on_exit = False

        self._ingest_group = MutuallyExclusiveCallbackGroup()
        # Poses (and TF) get their own group: they are tiny and an image waits for its pose, so they must not queue
        # behind the conversion of large images when the CPU is busy (the assembler has its own lock).
        self._pose_group = MutuallyExclusiveCallbackGroup()
        self._query_group = ReentrantCallbackGroup()  # queries in parallel, each on its snapshot
        self._status_group = MutuallyExclusiveCallbackGroup()
        self._save_group = MutuallyExclusiveCallbackGroup()
        self.cloud_pub = self.create_publisher(PointCloud2, "~/segmented_cloud", _latched())
        self.relevancy_pub = self.create_publisher(Image, "~/relevancy", _latched())
        self.overlay_pub = self.create_publisher(Image, "~/overlay", _latched())
        self.status_pub = self.create_publisher(String, "~/status", 10)
        from ros2_opennerf.visualization import NodeVisualization  # ~/map_cloud, ~/markers, ~/relevancy/camera_info

        self.visualization = NodeVisualization(self, self.engine, self.fixed_frame, callback_group=self._status_group)
        self.create_service(self._query_type(), "~/query", self._on_query, callback_group=self._query_group)
        self.create_service(Trigger, "~/save_checkpoint", self._on_save, callback_group=self._save_group)
        self._image_sub = self._pose_sub = None
        self._image_topic = p["image_topic"]
        self._subscribe_fixed_topics()
        self._discovery_timer = self.create_timer(0.25, self.guarded("topic discovery", self._discover),
                                                  callback_group=self._ingest_group)
        self.create_timer(p["status_period_s"], self.guarded("~/status", self.publish_status),
                          callback_group=self._status_group)
        self._apply_on_set = True

        self._start_workers()
        state = "loaded " + p["load_checkpoint"] if self.loaded_from_checkpoint else "a new field"
        self.get_logger().info(f"ready to ingest {p['image_topic']}: {p['backend']} backend, {state}, "
                               f"training after {p['min_keyframes']} keyframes")

    def _make_engine(self):
        from opennerf_core.engine import Engine, EngineConfig
        from opennerf_core.field import FieldConfig
        from opennerf_core.query import QueryConfig
        from opennerf_core.scene_map import MapConfig
        from opennerf_core.training import TrainerConfig

        p = self._params
        query = {"relative_threshold": p["query_relative_threshold"], "mode": p["query_mode"],
                 "part_min_pixels": p["part_min_pixels"]}
        options = {"models_dir": p["models_dir"], "tracker": p["onnx_tracker"]} if p["backend"] == "onnx" else {}
        if p["load_checkpoint"]:
            path = os.path.expanduser(p["load_checkpoint"])
            try:
                engine = Engine.load_checkpoint(path, {"device": p["device"], "query": query})
            except (ValueError, OSError) as exc:
                raise NodeConfigError(f"load_checkpoint: {exc}") from None
            return engine, True
        config = EngineConfig(
            backend=p["backend"], backend_options=options, device=p["device"], seed=p["seed"],
            field=FieldConfig(resolution=p["field_resolution"], color_levels=pyramid(p["field_resolution"]),
                              embed_levels=pyramid(p["embed_resolution"])),
            trainer=TrainerConfig(rays_per_step=p["rays_per_step"]), query=QueryConfig(**query),
            train_max_width=p["train_max_width"], knowledge_max_width=p["knowledge_max_width"],
            map=MapConfig(max_map_memory_mb=p["max_map_memory_mb"]),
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

    def executor_threads(self) -> int:
        """Threads for a MultiThreadedExecutor spinning this node: the streams' and ``query_threads`` for queries."""
        return STREAM_THREADS + int(self._params["query_threads"])

    def destroy_node(self) -> None:
        stop_forwarding(getattr(self, "_core_log", None))
        self._core_log = None
        super().destroy_node()

    def shutdown(self) -> None:
        """Stop the workers (a 2D stage or training step in progress finishes first); then, with
        ``checkpoint_on_exit``, save the checkpoint once. Safe to call again (e.g. after an interruption)."""
        self.stop_workers()
        if self._params["checkpoint_on_exit"] and self.engine.model is not None and not self._saved_on_exit:
            try:
                path = self.save_checkpoint_now()
                print(f"opennerf_node: checkpoint saved to {path} (checkpoint_on_exit)", flush=True)
            except (OSError, ValueError) as exc:
                print(f"opennerf_node: checkpoint_on_exit: {exc}", file=sys.stderr, flush=True)
            self._saved_on_exit = True


def _finish(node: OpenNerfNode, tries: int = 3) -> None:
    """node.shutdown(), again if the signal that stopped the executor (rclpy chains SIGINT to Python's handler)
    interrupts it as a KeyboardInterrupt; a user who keeps pressing Ctrl-C gets out after ``tries``."""
    for attempt in range(tries):
        try:
            node.shutdown()
            return
        except KeyboardInterrupt:
            if attempt == tries - 1:
                raise


def main(args: list[str] | None = None) -> int:
    # rclpy's signal handlers (SIGINT and SIGTERM) shut the context down; spin then returns or raises
    # ExternalShutdownException, and the finally block stops the workers and saves (checkpoint_on_exit).
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = OpenNerfNode()
        executor = MultiThreadedExecutor(num_threads=node.executor_threads())
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except NodeConfigError as exc:
        print(f"opennerf_node: {exc}", flush=True)
        code = 2
    except Exception:
        if rclpy.ok():
            raise
        # The context was shut down under the executor (a signal): a normal stop.
    finally:
        if node is not None:
            _finish(node)
            node.destroy_node()
        rclpy.try_shutdown()
    return code
