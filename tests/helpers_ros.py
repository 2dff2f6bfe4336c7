"""Shared by the ROS tests: an isolated ROS environment, a spinning executor and a scene publisher."""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any

import numpy as np


def isolate_ros(domain_id: int) -> None:
    """Localhost-only discovery on the test module's own domain (call before rclpy.init, in the module's fixture:
    a call at import time would be overwritten by the next module pytest collects)."""
    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_LOCALHOST_ONLY"] = "1"


def init_ros(domain_id: int) -> None:
    """rclpy.init on the module's own domain; subprocesses started afterwards inherit it through the environment."""
    import rclpy

    isolate_ros(domain_id)
    rclpy.init(domain_id=domain_id)


class Spinner:
    """A MultiThreadedExecutor spinning in a background thread."""

    def __init__(self, num_threads: int = 6) -> None:
        from rclpy.executors import MultiThreadedExecutor

        self.executor = MultiThreadedExecutor(num_threads=num_threads)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - executor shut down under us at the end of the tests
            pass

    def add(self, node: Any) -> Any:
        self.executor.add_node(node)
        return node

    def shutdown(self) -> None:
        self.executor.shutdown(timeout_sec=5.0)


def wait_for(predicate, timeout: float, step: float = 0.05, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def call(client: Any, request: Any, timeout: float = 60.0) -> Any:
    """Call a service from the test thread (the executor spins elsewhere)."""
    assert client.wait_for_service(timeout_sec=timeout), f"service {client.srv_name} not available"
    future = client.call_async(request)
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())  # woken at once (polling would add its period to latencies)
    if not done.wait(timeout):
        raise AssertionError(f"timed out after {timeout} s waiting for a response from {client.srv_name}")
    return future.result()


class ScenePublisher:
    """Publishes posed frames (image, camera_info, pose, depth, gt ids) and the labels, like a camera + SLAM."""

    def __init__(self, node: Any, prefix: str = "/camera", gt_prefix: str = "/opennerf/gt",
                 compressed: bool = False) -> None:
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image
        from std_msgs.msg import String

        self.node = node
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.compressed = compressed
        image_topic = f"{prefix}/image_raw" + ("/compressed" if compressed else "")
        self.image = node.create_publisher(CompressedImage if compressed else Image, image_topic, reliable)
        self.info = node.create_publisher(CameraInfo, f"{prefix}/camera_info", reliable)
        self.pose = node.create_publisher(PoseStamped, f"{prefix}/pose", reliable)
        self.depth = node.create_publisher(Image, f"{prefix}/depth", reliable)
        self.objects = node.create_publisher(Image, f"{gt_prefix}/objects", reliable)
        self.parts = node.create_publisher(Image, f"{gt_prefix}/parts", reliable)
        self.gt_depth = node.create_publisher(Image, f"{gt_prefix}/depth", reliable)
        self.labels = node.create_publisher(String, f"{gt_prefix}/labels", latched)
        self._String = String

    def publish_labels(self, labels: Any) -> None:
        self.labels.publish(self._String(data=labels.to_json()))

    def publish_info(self, K: np.ndarray, width: int, height: int, stamp_ns: int) -> None:
        import msg_adapters

        self.info.publish(msg_adapters.intrinsics_to_camera_info(K, width, height, frame_id="camera_optical_frame",
                                                                 stamp_ns=stamp_ns))

    def publish_pose(self, T: np.ndarray, stamp_ns: int, frame_id: str = "world") -> None:
        from geometry_msgs.msg import PoseStamped

        import msg_adapters

        msg = PoseStamped()
        msg_adapters.poses.fill_header(msg.header, stamp_ns, frame_id)
        msg.pose = msg_adapters.matrix_to_pose(T)
        self.pose.publish(msg)

    def publish_image(self, rgb: np.ndarray, stamp_ns: int, encoding: str = "rgb8") -> None:
        import msg_adapters

        if self.compressed:
            self.image.publish(msg_adapters.numpy_to_compressed(rgb, "png", stamp_ns=stamp_ns,
                                                                frame_id="camera_optical_frame"))
        else:
            self.image.publish(msg_adapters.numpy_to_image(rgb, encoding, stamp_ns, "camera_optical_frame"))

    def publish_frame(self, frame: Any, with_info: bool = True) -> None:
        import msg_adapters

        s = frame.stamp_ns
        if with_info:
            self.publish_info(frame.K, frame.width, frame.height, s)
        self.publish_pose(frame.pose_c2w, s)
        if frame.depth is not None:
            self.depth.publish(msg_adapters.numpy_to_image(frame.depth.astype(np.float32), "32FC1", s))
        if frame.gt_objects is not None:
            self.objects.publish(msg_adapters.numpy_to_image(frame.gt_objects.astype(np.uint16), "16UC1", s))
            self.parts.publish(msg_adapters.numpy_to_image(frame.gt_parts.astype(np.uint16), "16UC1", s))
        if frame.depth is None and frame.gt_depth is not None:  # as a bag without its depth camera carries it
            self.gt_depth.publish(msg_adapters.numpy_to_image(frame.gt_depth.astype(np.float32), "32FC1", s))
        self.publish_image(frame.rgb, s)


class StatusListener:
    """Keeps the newest ~/status JSON of a node."""

    def __init__(self, node: Any, topic: str) -> None:
        from std_msgs.msg import String

        self.latest: dict | None = None
        node.create_subscription(String, topic, self._on, 10)

    def _on(self, msg: Any) -> None:
        self.latest = json.loads(msg.data)
