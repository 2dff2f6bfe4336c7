"""Subscriptions and their callbacks: discover the image and pose topics, convert each message at the edge
(:mod:`ros2_opennerf.node.edge`), feed the frame assembler and offer the assembled frames to keyframe selection.

Every callback is wrapped by :meth:`GuardMixin.guarded` with its topic, so what a message makes it raise is counted
and logged there, and the callback returns."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from typing import Any

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import String

from opennerf_core.types import Frame, SceneLabels
from ros2_opennerf.frames import FrameAssembler
from ros2_opennerf.node import edge

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
DEPTH_STREAMING_NS = 1_000_000_000
"""A frame without depth is not a keyframe candidate while a depth image stamped at most this much earlier (or any
later) has arrived: its own depth image was lost, the stream itself runs."""
DEPTH_UNMATCHED_NS = 5_000_000_000
"""Frames without depth are skipped for at most this long in stamps since the last frame matched to a depth image (or
the first depth image): past it the depth stamps never match the images' (a wrong slop_s or clock, or a node so loaded
that it loses most depth images), and frames go on without depth, with a warning. In time rather than in frames, so
that a 30 Hz camera and a 1 Hz one wait alike."""


def _latched(depth: int = 1) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)


def _sensor(depth: int) -> QoSProfile:
    # Best effort accepts reliable and best-effort publishers alike (cameras use either).
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)


def _tf_message_type():
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


class IngestMixin:
    """The input side of :class:`~ros2_opennerf.node.OpenNerfNode`."""

    def _subscribe(self, msg_type: Any, topic: str, handle: Callable[[Any], None], qos: QoSProfile,
                   group: Any = None) -> Any:
        # One group per stream unless given: each stream stays in order, and a busy stream does not hold the others
        # up (their samples would age past max_wait_s while they queue); the assembler has its own lock.
        return self.create_subscription(msg_type, topic, self.guarded(topic, handle), qos,
                                        callback_group=group or MutuallyExclusiveCallbackGroup())

    def _subscribe_fixed_topics(self) -> None:
        p = self._params
        self._pending_sensor_topics = [(CameraInfo, p["camera_info_topic"], self._on_camera_info)]
        if p["depth_topic"]:
            self._pending_sensor_topics.append((Image, p["depth_topic"], self._on_depth))
        for kind, name in (("objects", "gt_objects_topic"), ("parts", "gt_parts_topic")):
            if p[name]:
                self._pending_sensor_topics.append((Image, p[name], lambda m, k=kind: self._on_annotation(k, m)))
        if p["gt_depth_topic"] and p["backend"] == "simulated":
            self._pending_sensor_topics.append((Image, p["gt_depth_topic"], self._on_gt_depth))
        self._subscribe_sensor_topics()
        if p["labels_topic"]:
            self._subscribe(String, p["labels_topic"], self._on_labels, _latched(), self._ingest_group)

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
            self._subscribe(msg_type, topic, callback, qos)
        self._pending_sensor_topics = waiting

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
                types = dict(self.get_topic_names_and_types())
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
                self._image_sub = self._subscribe(msg_type, topic, self._on_image, qos)
                reliability = "reliable" if qos.reliability == ReliabilityPolicy.RELIABLE else "best effort"
                self.get_logger().info(f"subscribed {topic} ({msg_type.__name__}, {reliability})")
        if self._pose_sub is None:
            self._pose_sub = self._subscribe_pose(types)
        if self._pending_sensor_topics:
            self._subscribe_sensor_topics()
        if self._image_sub is not None and self._pose_sub is not None and not self._pending_sensor_topics:
            self._discovery_timer.cancel()

    def _subscribe_tf(self, dynamic: bool) -> bool:
        TFMessage = _tf_message_type()
        if TFMessage is None:
            return False
        qos = _sensor(max(50, self._params["sensor_queue_depth"]))
        if dynamic:
            self._subscribe(TFMessage, "/tf", lambda m: self._on_tf(m, False), qos, self._pose_group)
        self._subscribe(TFMessage, "/tf_static", lambda m: self._on_tf(m, True), _latched(100), self._pose_group)
        return True

    def _subscribe_pose(self, types: dict | None) -> Any:
        p = self._params
        topic = p["pose_topic"]
        if not topic:
            if not self._subscribe_tf(dynamic=True):
                self.get_logger().error(
                    "pose_topic is empty and tf2 messages (tf2_msgs) are not importable here, so there is no pose "
                    "source: set pose_topic to a PoseStamped or Odometry topic, or publish one from a bag with "
                    "`opennerf play BAG --pose-from-tf FIXED_FRAME`")
                return False  # not None: stop trying
            self.get_logger().info(f"poses from /tf + /tf_static in fixed frame {self.fixed_frame}")
            return True
        kind = p["pose_type"]
        if kind == "auto":
            found = (types if types is not None else dict(self.get_topic_names_and_types())).get(topic, [])
            kind = "PoseStamped" if POSE_STAMPED_TYPE in found else "Odometry" if ODOMETRY_TYPE in found else None
        if kind is None:
            self.warn("waiting for pose topic", f"pose_topic {topic}: no publisher yet; expected "
                      f"{POSE_STAMPED_TYPE} or {ODOMETRY_TYPE} (set pose_type to skip the wait)")
            return None
        qos = _sensor(max(50, p["sensor_queue_depth"]))
        if kind == "PoseStamped":
            self.get_logger().info(f"subscribed {topic} (PoseStamped)")
            return self._subscribe(PoseStamped, topic, self._on_pose, qos, self._pose_group)
        # Odometry: the child frame is mapped to the camera's (extrinsic parameter, else /tf_static when available).
        if self.odometry_camera.extrinsic is None and self._subscribe_tf(dynamic=False):
            where = "camera frame from /tf_static"
        else:
            where = "camera_frame_extrinsic" if self.odometry_camera.extrinsic is not None else (
                "child frame must be the image's frame")
        self.get_logger().info(f"subscribed {topic} (Odometry; {where})")
        return self._subscribe(Odometry, topic, self._on_odometry, qos, self._pose_group)

    # --- callbacks: convert at the edge, copy, enqueue ---
    def _check_order(self, stream: str, topic: str, stamp: int) -> None:
        last = self._last_stamp.get(stream)
        if last is not None and stamp < last:
            self.warn(f"{stream} out of order", f"{topic}: stamp {stamp} ns is older than the previous {last} ns; "
                      "expected increasing stamps (matched only while its pose is still buffered)")
        self._last_stamp[stream] = max(stamp, last or stamp)

    def _on_image(self, msg: Any) -> None:
        t0 = time.perf_counter()
        self.count("frames_received")
        stamp, rgb, frame = edge.image_sample(msg, self._params["max_image_pixels"])
        if frame:
            self.odometry_camera.camera_frame = frame
        self._check_order("image", self._image_topic, stamp)
        self._feed(stamp, lambda a: a.add_image(stamp, rgb, frame))
        self.callback_seconds.append(time.perf_counter() - t0)

    def _on_camera_info(self, msg: Any) -> None:
        stamp, camera = edge.camera_info_sample(msg, self._params["max_image_pixels"])
        if self.odometry_camera.camera_frame is None and edge.frame_id(msg):
            self.odometry_camera.camera_frame = edge.frame_id(msg)
        self._feed(stamp, lambda a: a.add_camera_info(stamp, camera), newest=False)

    def _on_pose(self, msg: Any) -> None:
        stamp, T = edge.pose_sample(msg, self.fixed_frame)
        self._check_order("pose", self._params["pose_topic"], stamp)
        self._feed(stamp, lambda a: a.add_pose(stamp, T))

    def _on_odometry(self, msg: Any) -> None:
        stamp, T_child, child = edge.odometry_sample(msg, self.fixed_frame)
        T = self.odometry_camera.camera_pose(T_child, child)
        self._check_order("pose", self._params["pose_topic"], stamp)
        self._feed(stamp, lambda a: a.add_pose(stamp, T))

    def _on_tf(self, msg: Any, static: bool) -> None:
        edges = edge.tf_edges(msg, static)
        for e in edges:
            if static:
                self.odometry_camera.static_tf.add(e.parent, e.child, e.stamp_ns, e.matrix, static=True)
        if self._params["pose_topic"]:
            return  # /tf_static only maps the odometry's child frame
        for e in edges:
            self._feed(e.stamp_ns, lambda a, e=e: a.add_transform(e), newest=not static)

    def _on_depth(self, msg: Any) -> None:
        stamp, depth = edge.depth_sample(msg, self._params["max_image_pixels"])
        self._feed(stamp, lambda a: a.add_depth(stamp, depth))

    def _on_annotation(self, kind: str, msg: Any) -> None:
        stamp, ids = edge.ids_sample(kind, msg, self._params["max_image_pixels"])
        self._feed(stamp, lambda a: a.add_annotation(kind, stamp, ids))

    def _on_gt_depth(self, msg: Any) -> None:
        stamp, depth = edge.depth_sample(msg, self._params["max_image_pixels"], "gt depth")
        self._feed(stamp, lambda a: a.add_annotation("gt_depth", stamp, depth))

    def _on_labels(self, msg: Any) -> None:
        labels = edge.labels_sample(msg.data)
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
        self.count("frames_assembled")
        shape = frame.rgb.shape[:2]
        if self._keyframe_shape is not None and shape != self._keyframe_shape:
            self.reject("image size changed", f"image at {frame.stamp_ns} ns: size {shape[1]}x{shape[0]}; expected "
                        f"{self._keyframe_shape[1]}x{self._keyframe_shape[0]} like the keyframes (restart the node "
                        "for a new camera size)")
            return
        if self.engine.config.backend == "simulated" and frame.gt_objects is None:
            self.reject("no gt objects", f"image at {frame.stamp_ns} ns: no {self._params['gt_objects_topic']} id "
                        "image within slop_s; expected one per image for the simulated backend")
            return
        if frame.depth is None and self.assembler.depth_streaming(frame.stamp_ns, DEPTH_STREAMING_NS):
            # Its depth image was lost (a best-effort stream under load) or the depth camera runs slower than the
            # colour one: as a keyframe without depth it would allocate its whole view frustum in the map, be
            # triangulated and get rendered depth; the next frame with depth serves better. Counted, not warned,
            # unless no frame has matched a depth image for a while (then go on without depth).
            unmatched = self.assembler.depth_unmatched_ns(frame.stamp_ns)
            if unmatched <= DEPTH_UNMATCHED_NS:
                self.count("keyframes_skipped_without_depth")
                return
            self.warn("no depth within slop_s", f"no image has had a {self._params['depth_topic']} image within "
                      f"slop_s ({self._params['slop_s']} s) for {unmatched / 1e9:.1f} s of stamps although that "
                      "stream publishes (depth images lost under load, or stamps that never match): keyframes go on "
                      "without depth; expected a depth image stamped within slop_s of each image")
        accepted, _why = self.selector.consider(frame.stamp_ns, frame.pose_c2w)
        if not accepted:
            self.count("keyframes_skipped")
            return
        self._keyframe_shape = shape
        self.count("keyframes_selected")
        try:
            self._keyframes.put_nowait(frame)
        except queue.Full:
            try:
                self._keyframes.get_nowait()  # the oldest waiting keyframe: the newest views matter more
            except queue.Empty:
                pass
            self._keyframes.put_nowait(frame)
            self.count("keyframes_dropped_behind")
            self.warn("2d stage behind", f"2D stage is behind: dropped a waiting keyframe (keyframe_queue_size "
                      f"{self._params['keyframe_queue_size']}); expected fewer keyframes per second")

