"""Where the viewer's map and answers come from: a checkpoint (an engine in this process) or the running node.

A source has ``levels`` (the level selector's choices), ``map_state() -> MapState``, ``views() -> list[CameraView]``,
``query(text, level, threshold) -> ViewerAnswer`` (raises ValueError naming the bad input) and ``close()``.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any

import numpy as np

from ros2_opennerf.viewer.model import CameraView, MapState, ViewerAnswer

LEVELS = ("auto", "object", "part", "background")
"""Query levels the node's service takes."""


class CheckpointSource:
    """An :class:`opennerf_core.engine.Engine` (loaded from a checkpoint): the map is its surface cloud, the views are
    its held-out views (replay checkpoints) or its latest keyframe's view, answers come from ``Engine.query``."""

    def __init__(self, engine: Any) -> None:
        self.engine = engine
        self._snapshot = engine.snapshot()
        self.levels = ("auto", *engine.config.field.levels)
        # The first query loads the text encoder and whatever the answer's score needs: do it now, not on a click.
        engine.query("object", render_image=False, snapshot=self._snapshot)

    @classmethod
    def from_checkpoint(cls, path: str, device: str = "cpu") -> CheckpointSource:
        """Load ``path`` (``Engine.load_checkpoint``); FileNotFoundError / ValueError name the file."""
        from opennerf_core.engine import Engine

        return cls(Engine.load_checkpoint(str(path), config_overrides={"device": device}))

    def map_state(self) -> MapState:
        snap = self._snapshot
        return MapState(np.asarray(snap.points, np.float32), np.asarray(snap.colors, np.uint8), version=0)

    def views(self) -> list[CameraView]:
        out = []
        for v in getattr(self.engine, "extra_views", None) or []:
            out.append(CameraView(np.asarray(v["K"]), np.asarray(v["c2w"]), int(v["width"]), int(v["height"]),
                                  v.get("rgb")))
        latest = self._snapshot.latest_view
        if not out and latest is not None:
            K, c2w, w, h, rgb = latest
            out.append(CameraView(np.asarray(K), np.asarray(c2w), int(w), int(h), rgb))
        return out

    def query(self, text: str, level: str = "auto", threshold: float = 0.0) -> ViewerAnswer:
        t0 = time.perf_counter()
        result = self.engine.query(text, level=level, threshold=max(float(threshold), 0.0), render_image=False,
                                   snapshot=self._snapshot)
        answer = ViewerAnswer.from_result(result)
        answer.seconds = time.perf_counter() - t0
        return answer

    def close(self) -> None:
        pass


class LiveSource:
    """The running node: ``<node>/query`` answers, ``<node>/map_cloud`` (transient local) is the map and grows."""

    levels = LEVELS

    def __init__(self, node: str = "/opennerf", timeout_s: float = 30.0) -> None:
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        from opennerf_interfaces.srv import Query

        self.node_name = "/" + node.strip("/")
        self.timeout_s = float(timeout_s)
        self._owns_context = not rclpy.ok()
        if self._owns_context:
            rclpy.init()
        self._node = rclpy.create_node("opennerf_viewer")
        self._query_type = Query
        self._client = self._node.create_client(Query, f"{self.node_name}/query")
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._map_lock = threading.Lock()
        self._map = MapState(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), version=0)
        self._node.create_subscription(PointCloud2, f"{self.node_name}/map_cloud", self._on_map, latched)
        self._executor = SingleThreadedExecutor()
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._spin, name="opennerf-viewer-ros", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:  # noqa: BLE001 - the executor was shut down under us by close()
            pass

    def _on_map(self, msg: Any) -> None:
        import msg_adapters

        arrays = msg_adapters.pointcloud2_to_arrays(msg)
        rgb = arrays["rgb"] if arrays["rgb"] is not None else np.full((len(arrays["xyz"]), 3), 180, np.uint8)
        with self._map_lock:
            self._map = MapState(arrays["xyz"], rgb, version=self._map.version + 1)

    def map_state(self) -> MapState:
        with self._map_lock:
            return self._map

    def views(self) -> list[CameraView]:
        return []  # the node publishes no keyframe poses

    def query(self, text: str, level: str = "auto", threshold: float = 0.0) -> ViewerAnswer:
        if not self._client.wait_for_service(timeout_sec=self.timeout_s):
            raise ValueError(f"service {self.node_name}/query not available after {self.timeout_s:g} s: is "
                             f"opennerf_node running (ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')})?")
        request = self._query_type.Request(text=text, level=level, threshold=float(threshold), render_image=False)
        t0 = time.perf_counter()
        future = self._client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if not done.wait(self.timeout_s):
            raise ValueError(f"service {self.node_name}/query: no answer after {self.timeout_s:g} s")
        response = future.result()
        if not response.success:
            raise ValueError(response.message)
        answer = answer_from_response(text, response)
        answer.seconds = time.perf_counter() - t0
        return answer

    def close(self) -> None:
        import rclpy

        self._executor.shutdown(timeout_sec=2.0)
        self._node.destroy_node()
        if self._owns_context:
            rclpy.try_shutdown()


def answer_from_response(text: str, response: Any) -> ViewerAnswer:
    """A Query service response -> :class:`ViewerAnswer` (box from ``box_pose`` / ``box_size``)."""
    import msg_adapters
    from opennerf_core.query import OrientedBox

    if response.cloud.width:
        arrays = msg_adapters.pointcloud2_to_arrays(response.cloud)
        points = arrays["xyz"]
        relevancy = arrays["relevancy"] if arrays["relevancy"] is not None else np.ones(len(points), np.float32)
    else:
        points, relevancy = np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    found = bool(getattr(response, "found", True)) and len(points) > 0
    box = None
    if found:
        T = msg_adapters.pose_to_matrix(response.box_pose)
        size = np.array([response.box_size.x, response.box_size.y, response.box_size.z])
        box = OrientedBox(center=T[:3, 3].copy(), rotation=T[:3, :3].copy(), size=size)
    c = response.centroid
    return ViewerAnswer(text=text, level_used=response.level_used, threshold=float("nan"), found=found,
                        score=float(getattr(response, "score", float("nan"))),
                        max_relevancy=float(response.max_relevancy), points=points, relevancy=relevancy, box=box,
                        centroid=np.array([c.x, c.y, c.z]))
