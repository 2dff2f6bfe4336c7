"""Poses, transforms and stamps <-> numpy (duck-typed: rclpy and mcap-decoded messages alike).

All matrices are [4, 4] float64 and keep the ROS meaning: ``T = header.frame_id _T_ child`` (maps child points
into the parent / header frame). Quaternions are normalised on the way in; NaN or zero-norm ones raise ValueError.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation


class StampedTransform(NamedTuple):
    """One edge of a TF tree read from a message."""

    parent: str
    """header.frame_id (leading '/' stripped)."""
    child: str
    """child_frame_id (leading '/' stripped)."""
    stamp_ns: int
    """header.stamp in nanoseconds."""
    matrix: np.ndarray
    """[4, 4] float64 parent_T_child."""
    static: bool
    """True when read from /tf_static."""


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (``sec``, ``nanosec``) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp_dict(ns: int) -> dict:
    """Integer nanoseconds -> ``{"sec", "nanosec"}`` (nanosec always in [0, 1e9), like rclpy's Time)."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header_dict(stamp_ns: int = 0, frame_id: str = "") -> dict:
    """std_msgs/Header as a dict for mcap_ros2's writer."""
    return {"stamp": ns_to_stamp_dict(stamp_ns), "frame_id": frame_id}


def fill_header(header: Any, stamp_ns: int = 0, frame_id: str = "") -> Any:
    """Set an rclpy std_msgs/Header in place; returns it."""
    stamp = ns_to_stamp_dict(stamp_ns)
    header.stamp.sec, header.stamp.nanosec = stamp["sec"], stamp["nanosec"]
    header.frame_id = frame_id
    return header


def _quaternion(q: Any, what: str) -> np.ndarray:
    """geometry_msgs/Quaternion -> [3, 3] rotation (normalised); NaN or zero norm -> ValueError naming ``what``."""
    values = np.array([float(q.x), float(q.y), float(q.z), float(q.w)])
    norm = float(np.linalg.norm(values))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"{what}: quaternion (x, y, z, w) = {values.tolist()} is NaN or zero-norm")
    return Rotation.from_quat(values / norm).as_matrix()


def _transform(R: np.ndarray, t: Any) -> np.ndarray:
    """[4, 4] from a rotation and a geometry_msgs Point / Vector3."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [float(t.x), float(t.y), float(t.z)]
    return T


def _matrix_to_quaternion(T: np.ndarray) -> np.ndarray:
    """[4, 4] or [3, 3] rotation -> [4] unit quaternion (x, y, z, w) with w >= 0."""
    q = Rotation.from_matrix(np.asarray(T, dtype=np.float64)[:3, :3]).as_quat()
    return -q if q[3] < 0 else q


def pose_to_matrix(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> [4, 4]."""
    return _transform(_quaternion(pose.orientation, "pose.orientation"), pose.position)


def pose_stamped_to_matrix(msg: Any) -> np.ndarray:
    """geometry_msgs/PoseStamped -> [4, 4] pose of the object in ``msg.header.frame_id``."""
    return pose_to_matrix(msg.pose)


def transform_to_matrix(transform: Any) -> np.ndarray:
    """geometry_msgs/Transform or TransformStamped -> [4, 4]."""
    tf = transform.transform if hasattr(transform, "transform") else transform
    return _transform(_quaternion(tf.rotation, "transform.rotation"), tf.translation)


def odometry_to_matrix(msg: Any) -> np.ndarray:
    """nav_msgs/Odometry -> [4, 4] header.frame_id_T_child_frame_id (the covariance is ignored)."""
    return pose_to_matrix(msg.pose.pose)


def tf_message_to_transforms(msg: Any, static: bool = False) -> list[StampedTransform]:
    """tf2_msgs/TFMessage -> one StampedTransform per entry (``static`` tags entries read from /tf_static)."""
    out = []
    for i, t in enumerate(msg.transforms):
        try:
            T = transform_to_matrix(t)
        except ValueError as exc:
            raise ValueError(f"transforms[{i}] ({t.header.frame_id!r} -> {t.child_frame_id!r}): {exc}") from None
        out.append(
            StampedTransform(
                parent=str(t.header.frame_id).lstrip("/"),
                child=str(t.child_frame_id).lstrip("/"),
                stamp_ns=stamp_to_ns(t.header.stamp),
                matrix=T,
                static=static,
            )
        )
    return out


def _check_matrix(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T: expected a [4, 4] matrix, got shape {T.shape}")
    return T


def matrix_to_pose_dict(T: np.ndarray) -> dict:
    """[4, 4] -> geometry_msgs/Pose as a dict for mcap_ros2's writer."""
    T = _check_matrix(T)
    x, y, z, w = _matrix_to_quaternion(T).tolist()
    px, py, pz = T[:3, 3].tolist()
    return {"position": {"x": px, "y": py, "z": pz}, "orientation": {"x": x, "y": y, "z": z, "w": w}}


def matrix_to_pose(T: np.ndarray) -> Any:
    """[4, 4] -> rclpy geometry_msgs/Pose."""
    from geometry_msgs.msg import Point, Pose, Quaternion

    d = matrix_to_pose_dict(T)
    return Pose(position=Point(**d["position"]), orientation=Quaternion(**d["orientation"]))


def matrix_to_transform_stamped_dict(T: np.ndarray, parent: str, child: str, stamp_ns: int = 0) -> dict:
    """[4, 4] parent_T_child -> geometry_msgs/TransformStamped dict (an entry of a TFMessage dict)."""
    d = matrix_to_pose_dict(T)
    return {
        "header": header_dict(stamp_ns, parent),
        "child_frame_id": child,
        "transform": {"translation": d["position"], "rotation": d["orientation"]},
    }


def matrix_to_transform_stamped(T: np.ndarray, parent: str, child: str, stamp_ns: int = 0) -> Any:
    """[4, 4] parent_T_child -> rclpy geometry_msgs/TransformStamped."""
    from geometry_msgs.msg import Quaternion, TransformStamped, Vector3

    d = matrix_to_pose_dict(T)
    msg = TransformStamped()
    fill_header(msg.header, stamp_ns, parent)
    msg.child_frame_id = child
    msg.transform.translation = Vector3(**d["position"])
    msg.transform.rotation = Quaternion(**d["orientation"])
    return msg
