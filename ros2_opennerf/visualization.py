"""What RViz and Foxglove show of the map and of an answer: the map's PointCloud2, the answer's MarkerArray (oriented
box, outline and a text label with the score) and the CameraInfo the relevancy image was rendered with.

Every builder makes a plain dict first (``*_dict``: what the MCAP writer serialises, see
:mod:`ros2_opennerf.results_bag`) and :func:`to_message` turns such a dict into the rclpy message the node
publishes, so the bag and the live topics carry the same content. ``MapCloudThrottle`` decides when the node
republishes the map (at most once per period, only when it changed).
"""

from __future__ import annotations

import importlib
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_adapters import (
    intrinsics_to_camera_info,
    intrinsics_to_camera_info_dict,
    matrix_to_pose_dict,
    pointcloud2_from_arrays,
    pointcloud2_from_arrays_dict,
)
from msg_adapters.poses import header_dict

# visualization_msgs/Marker constants (the dicts must not import rclpy message packages)
MARKER_CUBE = 1
MARKER_LINE_LIST = 5
MARKER_TEXT_VIEW_FACING = 9
MARKER_ADD = 0
MARKER_DELETEALL = 3

QUERY_COLORS = np.array([
    [255, 64, 64], [40, 150, 255], [60, 200, 80], [255, 170, 0], [190, 80, 255], [0, 210, 210], [255, 90, 200],
    [150, 220, 40],
], dtype=np.uint8)
"""[8, 3] one distinct colour per query shown at once (cycled)."""

BOX_MARKER_ID, OUTLINE_MARKER_ID, LABEL_MARKER_ID = 0, 1, 2
"""Marker ids of one answer inside its namespace."""

_BOX_EDGES = ((0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7))
"""The 12 edges of a box whose 8 corners are numbered by the bits (x, y, z) of the corner index."""


def query_color(index: int) -> tuple[int, int, int]:
    """The colour of the ``index``-th query shown (cycled through :data:`QUERY_COLORS`)."""
    r, g, b = QUERY_COLORS[int(index) % len(QUERY_COLORS)]
    return int(r), int(g), int(b)


def answer_label(text: str, found: bool, score: float, max_relevancy: float = float("nan")) -> str:
    """The label drawn next to an answer: the query, found / not found and the score (the maximum relevancy while
    the answer carries no score)."""
    if math.isfinite(score):
        number = f"score {score:.2f}"
    elif math.isfinite(max_relevancy):
        number = f"max relevancy {max_relevancy:.2f}"
    else:
        number = "no score"
    return f"{text}: {'found' if found else 'not found'} ({number})"


def box_corners(center: np.ndarray, rotation: np.ndarray, size: np.ndarray) -> np.ndarray:
    """[8, 3] corners of an oriented box, corner ``i`` at ``center + R @ ((bits of i) - 0.5) * size``."""
    bits = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64)
    return np.asarray(center, np.float64) + ((bits - 0.5) * np.asarray(size, np.float64)) @ np.asarray(rotation).T


def box_edges(center: np.ndarray, rotation: np.ndarray, size: np.ndarray) -> np.ndarray:
    """[12, 2, 3] the box's edges as segments (the outline a viewer draws)."""
    corners = box_corners(center, rotation, size)
    return np.stack([corners[[a, b]] for a, b in _BOX_EDGES])


def _color(rgb: tuple[int, int, int], alpha: float) -> dict:
    return {"r": rgb[0] / 255.0, "g": rgb[1] / 255.0, "b": rgb[2] / 255.0, "a": float(alpha)}


def _marker(ns: str, marker_id: int, kind: int, frame_id: str, stamp_ns: int, **fields: Any) -> dict:
    identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    marker = {
        "header": header_dict(stamp_ns, frame_id), "ns": ns, "id": int(marker_id), "type": int(kind),
        "action": MARKER_ADD, "pose": identity, "scale": {"x": 1.0, "y": 1.0, "z": 1.0},
        "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}, "frame_locked": False,
    }
    marker.update(fields)
    return marker


def delete_all_marker_dict(frame_id: str = "", stamp_ns: int = 0) -> dict:
    """A DELETEALL marker (empty namespace: RViz and Foxglove drop every marker of the topic)."""
    return _marker("", 0, MARKER_CUBE, frame_id, stamp_ns, action=MARKER_DELETEALL)


def answer_marker_dicts(
    result: Any, frame_id: str, stamp_ns: int = 0, ns: str = "answer", color: tuple[int, int, int] | None = None
) -> list[dict]:
    """An answer's markers in namespace ``ns``: a translucent CUBE with the oriented box's pose and size (id 0), its
    outline as a LINE_LIST (id 1) and a TEXT_VIEW_FACING label above it (id 2) with found / not found and the score.

    ``result`` is an :class:`opennerf_core.engine.QueryResult` (or anything with ``text``, ``box``, ``found``,
    ``score``, ``max_relevancy`` and ``centroid``). Not found (or no box): only the label, at the centroid.
    """
    rgb = color or query_color(0)
    found = bool(getattr(result, "found", True))
    score = float(getattr(result, "score", float("nan")))
    label = answer_label(result.text, found, score, float(getattr(result, "max_relevancy", float("nan"))))
    box = result.box if found else None
    if box is None or not np.all(np.isfinite(box.size)):
        at = np.asarray(getattr(result, "centroid", np.zeros(3)), np.float64)
        return [_marker(ns, LABEL_MARKER_ID, MARKER_TEXT_VIEW_FACING, frame_id, stamp_ns, text=label,
                        pose=_position_pose(at), scale={"x": 0.0, "y": 0.0, "z": 0.06},
                        color=_color((200, 200, 200), 1.0))]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = box.rotation, box.center
    size = np.maximum(np.asarray(box.size, np.float64), 1e-4)  # a zero scale makes RViz refuse the marker
    extent = float(np.max(size))
    cube = _marker(ns, BOX_MARKER_ID, MARKER_CUBE, frame_id, stamp_ns, pose=matrix_to_pose_dict(T),
                   scale={"x": float(size[0]), "y": float(size[1]), "z": float(size[2])}, color=_color(rgb, 0.25))
    segments = box_edges(box.center, box.rotation, size).reshape(-1, 3)
    outline = _marker(ns, OUTLINE_MARKER_ID, MARKER_LINE_LIST, frame_id, stamp_ns,
                      scale={"x": max(0.002, 0.02 * extent), "y": 0.0, "z": 0.0}, color=_color(rgb, 1.0),
                      points=[{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in segments])
    top = np.asarray(box.center, np.float64) + np.asarray(box.rotation)[:, 2] * (size[2] / 2.0 + 0.05 * extent)
    text = _marker(ns, LABEL_MARKER_ID, MARKER_TEXT_VIEW_FACING, frame_id, stamp_ns, text=label,
                   pose=_position_pose(top), scale={"x": 0.0, "y": 0.0, "z": max(0.03, 0.15 * extent)},
                   color=_color(rgb, 1.0))
    return [cube, outline, text]


def _position_pose(p: np.ndarray) -> dict:
    return {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def answer_markers_dict(
    result: Any, frame_id: str, stamp_ns: int = 0, ns: str = "answer", color: tuple[int, int, int] | None = None
) -> dict:
    """visualization_msgs/MarkerArray that replaces whatever was shown: DELETEALL, then the answer's markers."""
    return {"markers": [delete_all_marker_dict(frame_id, stamp_ns),
                        *answer_marker_dicts(result, frame_id, stamp_ns, ns, color)]}


def clear_markers_dict(frame_id: str = "", stamp_ns: int = 0) -> dict:
    """visualization_msgs/MarkerArray that clears the topic (the answer to an empty query)."""
    return {"markers": [delete_all_marker_dict(frame_id, stamp_ns)]}


def map_cloud_dict(points: np.ndarray, colors: np.ndarray, frame_id: str, stamp_ns: int = 0) -> dict:
    """The map's coloured surface cloud as a sensor_msgs/PointCloud2 dict (x, y, z, rgb)."""
    return pointcloud2_from_arrays_dict(np.asarray(points, np.float32), np.asarray(colors, np.uint8), None,
                                        frame_id, stamp_ns)


def map_cloud_message(points: np.ndarray, colors: np.ndarray, frame_id: str, stamp_ns: int = 0) -> Any:
    """:func:`map_cloud_dict` as an rclpy sensor_msgs/PointCloud2."""
    return pointcloud2_from_arrays(np.asarray(points, np.float32), np.asarray(colors, np.uint8), None, frame_id,
                                   stamp_ns)


def relevancy_camera_info_dict(K: np.ndarray, width: int, height: int, frame_id: str, stamp_ns: int = 0) -> dict:
    """The CameraInfo of a rendered relevancy view (same stamp and frame as the image, so overlays line up)."""
    return intrinsics_to_camera_info_dict(np.asarray(K, np.float64), int(width), int(height), frame_id=frame_id,
                                          stamp_ns=stamp_ns)


def relevancy_camera_info(K: np.ndarray, width: int, height: int, frame_id: str, stamp_ns: int = 0) -> Any:
    """:func:`relevancy_camera_info_dict` as an rclpy sensor_msgs/CameraInfo."""
    return intrinsics_to_camera_info(np.asarray(K, np.float64), int(width), int(height), frame_id=frame_id,
                                     stamp_ns=stamp_ns)


def answer_markers(result: Any, frame_id: str, stamp_ns: int = 0, ns: str = "answer",
                   color: tuple[int, int, int] | None = None) -> Any:
    """:func:`answer_markers_dict` as an rclpy visualization_msgs/MarkerArray."""
    return to_message("visualization_msgs/msg/MarkerArray", answer_markers_dict(result, frame_id, stamp_ns, ns, color))


def clear_markers(frame_id: str = "", stamp_ns: int = 0) -> Any:
    """:func:`clear_markers_dict` as an rclpy visualization_msgs/MarkerArray."""
    return to_message("visualization_msgs/msg/MarkerArray", clear_markers_dict(frame_id, stamp_ns))


def _message_class(type_name: str) -> type:
    pkg, *_, name = [p for p in type_name.split("/") if p]
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def to_message(type_name: str, data: dict) -> Any:
    """A plain dict (field name -> value, nested dicts and lists of dicts) -> an rclpy message of ``type_name``
    (``"visualization_msgs/msg/MarkerArray"``); a key that the message lacks is a ValueError naming it."""
    cls = _message_class(type_name)
    msg = cls()
    types = cls.get_fields_and_field_types()
    for key, value in data.items():
        if key not in types:
            raise ValueError(f"{type_name}: no field {key!r} (fields: {', '.join(types)})")
        field_type = types[key]
        if isinstance(value, dict):
            setattr(msg, key, to_message(field_type, value))
        elif isinstance(value, list) and field_type.startswith("sequence<") and "/" in field_type:
            element = field_type[len("sequence<"):].split(",")[0].rstrip(">")
            setattr(msg, key, [to_message(element, v) for v in value])
        else:
            setattr(msg, key, value)
    return msg


@dataclass
class MapCloudThrottle:
    """When to republish the map cloud: only when its version changed, and at most once per ``min_period_s``."""

    min_period_s: float = 1.0
    """Shortest time between two publications."""
    _published_version: int | None = None
    _published_at: float = -math.inf

    def due(self, version: int, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        return version != self._published_version and now - self._published_at >= self.min_period_s

    def mark(self, version: int, now: float | None = None) -> None:
        self._published_version = version
        self._published_at = time.monotonic() if now is None else now


class NodeVisualization:
    """The node's RViz/Foxglove outputs: ``~/map_cloud`` (refreshed at most once per ``period_s`` while the map
    changes), ``~/markers`` (the last answer's box and label; cleared by an empty query) and
    ``~/relevancy/camera_info`` (the intrinsics the relevancy image was rendered with, same header). All three are
    transient local, so RViz and Foxglove get them when they join late."""

    def __init__(self, node: Any, engine: Any, frame_id: str, period_s: float = 1.0, callback_group: Any = None):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, PointCloud2
        from visualization_msgs.msg import MarkerArray

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node, self.engine, self.frame_id = node, engine, frame_id
        self.map_pub = node.create_publisher(PointCloud2, "~/map_cloud", latched)
        self.markers_pub = node.create_publisher(MarkerArray, "~/markers", latched)
        self.camera_info_pub = node.create_publisher(CameraInfo, "~/relevancy/camera_info", latched)
        self.throttle = MapCloudThrottle(period_s)
        # The node's guard (a throttled log and a count, never a dead node) when it has one.
        guarded = getattr(node, "guarded", None)
        tick = guarded("~/map_cloud", self.refresh_map) if guarded is not None else self.refresh_map
        self.timer = node.create_timer(period_s, tick, callback_group=callback_group)

    def _now_ns(self) -> int:
        return int(self.node.get_clock().now().nanoseconds)

    def refresh_map(self) -> bool:
        """Publish the map cloud if it changed and the period has passed; whether it did."""
        cloud = self.engine.cloud
        version = int(cloud.version)
        if not self.throttle.due(version):
            return False
        points, colors = cloud.arrays()
        self.throttle.mark(version)
        if not len(points):
            return False
        self.map_pub.publish(map_cloud_message(points, colors, self.frame_id, self._now_ns()))
        return True

    def publish_answer(self, request: Any, result: Any, response: Any) -> None:
        """After a query: its markers, and the camera_info of its relevancy image (when one was rendered)."""
        stamp_ns = self._now_ns()
        self.markers_pub.publish(answer_markers(result, self.frame_id, stamp_ns, ns="answer"))
        if result.image is None:
            return
        h, w = result.image.shape[:2]
        K = self._view_intrinsics(request)
        if K is None:
            return
        info = relevancy_camera_info(K, w, h, response.relevancy.header.frame_id)
        info.header = response.relevancy.header  # same stamp and frame as the image: overlays line up
        self.camera_info_pub.publish(info)

    def _view_intrinsics(self, request: Any) -> np.ndarray | None:
        camera = getattr(request, "camera", None)
        if camera is not None and int(camera.width) > 0:
            return np.asarray(camera.k, np.float64).reshape(3, 3)
        snap = self.engine.snapshot(max_age_steps=2**31)  # the answer's snapshot (or a newer one): no new copy
        return None if snap.latest_view is None else np.asarray(snap.latest_view[0], np.float64)

    def clear(self) -> None:
        """An empty query: no answer is shown any more."""
        self.markers_pub.publish(clear_markers(self.frame_id, self._now_ns()))
