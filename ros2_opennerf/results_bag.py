"""Replay's results as a rosbag2 MCAP (``DIR/results.mcap``) that Foxglove, RViz (through ``ros2 bag play``) and
``rosbags`` open: the map, each query's answer and the held-out views with each query's relevancy overlay.

Written with the MCAP machinery of :mod:`ros2_opennerf.bag_writer` (ros2msg schemas, CDR, rosbag2 channel metadata
with offered QoS, the ``rosbag2`` metadata record); the messages are the ones the node publishes
(:mod:`ros2_opennerf.visualization`).

=====================================  ==============================  ==============================================
topic                                  type                            content
=====================================  ==============================  ==============================================
/opennerf/map_cloud                    sensor_msgs/msg/PointCloud2     the map's coloured surface points (latched)
/opennerf/markers                      visualization_msgs/MarkerArray  every query's box, outline and label, one
                                                                       namespace per query (latched)
/opennerf/queries/<slug>/cloud         sensor_msgs/msg/PointCloud2     a query's segmented points with relevancy
/opennerf/views/image                  sensor_msgs/msg/Image           each view's recorded rgb8 image
/opennerf/views/camera_info            sensor_msgs/msg/CameraInfo      its intrinsics
/opennerf/queries/<slug>/overlay       sensor_msgs/msg/Image           the query's relevancy over that view (rgb8)
/tf                                    tf2_msgs/msg/TFMessage          <frame> -> opennerf_view, the view's camera
=====================================  ==============================  ==============================================

The map, the markers and the clouds come first, at the bag's start; view ``i`` follows ``(i + 1) * view_period_s``
later (its TF, camera_info, image and overlays share its stamp), so a player steps through the views while the
answers stay on screen. The overlays are splatted from the surface points as the node's ``~/overlay`` is (the
volume-rendered ones are replay's ``images/*_overlay.png``).
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from msg_adapters import (
    intrinsics_to_camera_info_dict,
    matrix_to_transform_stamped_dict,
    numpy_to_image_dict,
    pointcloud2_from_arrays_dict,
)
from opennerf_core.outputs import overlay, safe_name
from ros2_opennerf.bag_writer import ROS_DISTRO, _Rosbag2McapWriter, bag_metadata
from ros2_opennerf.visualization import answer_marker_dicts, map_cloud_dict, query_color

VIEW_FRAME = "opennerf_view"
"""The optical frame (x right, y down, z forward) of the views, moved by /tf."""

FIXED_TOPICS = {
    "map_cloud": ("/opennerf/map_cloud", "sensor_msgs/msg/PointCloud2"),
    "markers": ("/opennerf/markers", "visualization_msgs/msg/MarkerArray"),
    "view_image": ("/opennerf/views/image", "sensor_msgs/msg/Image"),
    "view_camera_info": ("/opennerf/views/camera_info", "sensor_msgs/msg/CameraInfo"),
    "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
}
"""key -> (topic, type) of the topics every results bag has (with views)."""


@dataclass
class ResultsSummary:
    """What :func:`write_results_mcap` wrote."""

    path: Path
    topics: dict[str, str] = field(default_factory=dict)
    """topic -> type"""
    message_counts: dict[str, int] = field(default_factory=dict)
    """topic -> number of messages"""
    num_views: int = 0


class _ResultsWriter(_Rosbag2McapWriter):
    """The scene writer's channels, with the result topics (query topics are added as queries come)."""

    def __init__(self, stream: Any) -> None:
        self.topics = dict(FIXED_TOPICS)
        self.latched = {"map_cloud", "markers"}
        super().__init__(stream)

    def add_query_topics(self, slug: str) -> tuple[str, str]:
        cloud, over = f"cloud:{slug}", f"overlay:{slug}"
        self.topics[cloud] = (f"/opennerf/queries/{slug}/cloud", "sensor_msgs/msg/PointCloud2")
        self.topics[over] = (f"/opennerf/queries/{slug}/overlay", "sensor_msgs/msg/Image")
        self.latched.add(cloud)
        return cloud, over

    def finish(self, file_name: str) -> dict:
        # As the scene writer's finish, naming this generator in the rosbag2 metadata.
        info = bag_metadata(file_name, self.types, self.qos, self.counts, self.start_ns or 0, self.end_ns or 0)
        info["rosbag2_bagfile_information"]["custom_data"]["generator"] = "ros2_opennerf replay results"
        serialized = yaml.safe_dump(info["rosbag2_bagfile_information"], sort_keys=False)
        self._writer.add_metadata("rosbag2", {"serialized_metadata": serialized, "ROS_DISTRO": ROS_DISTRO})
        self._writer.finish()
        return info


def _views(engine: Any) -> list[dict]:
    """The views to show: the checkpoint's held-out views, else the latest keyframe's view (or none)."""
    if getattr(engine, "extra_views", None):
        return list(engine.extra_views)
    latest = getattr(engine, "_latest_view", None)
    if latest is None:
        return []
    K, c2w, w, h, rgb = latest
    return [{"index": 0, "K": K, "c2w": c2w, "width": w, "height": h, "rgb": rgb}]


def _unique_slugs(texts: list[str]) -> list[str]:
    slugs: list[str] = []
    for text in texts:
        slug, n = safe_name(text), 2
        while slug in slugs:
            slug, n = f"{safe_name(text)}_{n}", n + 1
        slugs.append(slug)
    return slugs


def write_results_mcap(
    path: str | os.PathLike,
    engine: Any,
    texts: list[str],
    frame_id: str = "world",
    view_period_s: float = 1.0,
    start_ns: int | None = None,
    level: str = "auto",
) -> ResultsSummary:
    """Answer ``texts`` on ``engine`` (an :class:`opennerf_core.engine.Engine` with a field) and write the map,
    the answers and the views (``engine.extra_views``, else the latest keyframe's view) to ``path`` (one MCAP file,
    written to a temporary name and renamed). ``frame_id`` is the fixed frame of the map and the poses.
    Raises ValueError for an empty query list or a bad query (the engine's message)."""
    texts = list(dict.fromkeys(t for t in (t.strip() for t in texts) if t))
    if not texts:
        raise ValueError("write_results_mcap: no queries (expected at least one non-empty text)")
    if not view_period_s > 0:
        raise ValueError(f"view_period_s {view_period_s}: expected > 0")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    t0 = int(time.time_ns() if start_ns is None else start_ns)
    period = int(round(view_period_s * 1e9))
    views = _views(engine)
    snap = engine.snapshot()
    slugs = _unique_slugs(texts)

    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as out:
            writer = _ResultsWriter(out)
            writer.write("map_cloud", map_cloud_dict(snap.points, snap.colors, frame_id, t0), t0)
            markers = []
            keys = []
            for i, (text, slug) in enumerate(zip(texts, slugs, strict=True)):
                result = engine.query(text, level=level, render_image=False, snapshot=snap)
                cloud_key, overlay_key = writer.add_query_topics(slug)
                keys.append((text, overlay_key))
                markers += answer_marker_dicts(result, frame_id, t0, ns=slug, color=query_color(i))
                writer.write(cloud_key, pointcloud2_from_arrays_dict(
                    result.points.astype(np.float32), result.colors, result.relevancy, frame_id, t0), t0)
            writer.write("markers", {"markers": markers}, t0)
            for vi, view in enumerate(views):
                _write_view(writer, engine, snap, view, keys, frame_id, t0 + (vi + 1) * period, level)
            writer.finish(target.name)
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return ResultsSummary(target, {topic: writer.types[topic] for topic in writer.types}, dict(writer.counts),
                          len(views))


def _write_view(writer: _ResultsWriter, engine: Any, snap: Any, view: dict, keys: list[tuple[str, str]],
                frame_id: str, t: int, level: str) -> None:
    K, c2w = np.asarray(view["K"], np.float64), np.asarray(view["c2w"], np.float64)
    w, h = int(view["width"]), int(view["height"])
    writer.write("tf", {"transforms": [matrix_to_transform_stamped_dict(c2w, frame_id, VIEW_FRAME, t)]}, t)
    writer.write("view_camera_info", intrinsics_to_camera_info_dict(K, w, h, frame_id=VIEW_FRAME, stamp_ns=t), t)
    rgb = view.get("rgb")
    for text, key in keys:
        result = engine.query(text, level=level, view=(K, c2w, w, h), render_image=True, snapshot=snap)
        if rgb is None or np.asarray(rgb).shape[:2] != (h, w):
            rgb = result.view_rgb
        blended = overlay(rgb, result.image, threshold=result.threshold)
        writer.write(key, numpy_to_image_dict(np.ascontiguousarray(blended), "rgb8", stamp_ns=t, frame_id=VIEW_FRAME),
                     t)
    if rgb is not None:
        writer.write("view_image", numpy_to_image_dict(np.ascontiguousarray(rgb, np.uint8), "rgb8", stamp_ns=t,
                                                        frame_id=VIEW_FRAME), t)
