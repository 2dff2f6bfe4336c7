"""The node's input edge: every subscribed message kind is checked and converted here, in one place, before anything
reaches the frame assembler or the engine.

Each ``*_sample`` function takes a message (rclpy or duck-typed) and returns plain numpy data, or raises
:class:`InputRejected`, a ValueError whose ``reason`` is the short key counted under ``rejected`` in ``~/status``
and whose text names the input and what was expected. Nothing here touches ROS or the node's state, so the same
checks are property-tested directly (tests/test_edge_properties.py).
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

import msg_adapters
from msg_adapters.images import COMPRESSED_FORMATS, ENCODINGS, RGB_ENCODINGS
from opennerf_core.types import SceneLabels

DEPTH_ENCODINGS = tuple(e for e in ("16UC1", "mono16", "32FC1") if e in ENCODINGS)
"""Depth encodings read (16-bit: millimetres, 32FC1: metres); only those the adapters decode are advertised."""
ID_ENCODINGS = tuple(e for e in ENCODINGS if e in ("16UC1", "mono16", "mono8"))
"""Encodings of the object / part id images: unsigned integer single-channel encodings the adapters decode."""
COLOUR_ENCODINGS = RGB_ENCODINGS
"""Raw colour encodings read (``image_to_rgb``); CompressedImage formats: ``COMPRESSED_FORMATS``."""
MAX_LABELS_BYTES = 1 << 20
"""A labels message longer than this is refused (a scene's labels are a few kilobytes)."""


class InputRejected(ValueError):
    """A message the node refuses: ``reason`` is the counted key, the text names the input and what was expected."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


def stamp_ns(msg: Any, what: str) -> int:
    """header.stamp in nanoseconds; InputRejected when it is missing or not a valid stamp."""
    try:
        stamp = msg_adapters.stamp_to_ns(msg.header.stamp)
    except (AttributeError, TypeError, ValueError, OverflowError) as exc:
        raise InputRejected(f"{what} stamp", f"{what}: header.stamp is not a valid stamp ({exc})") from None
    if stamp < 0:
        raise InputRejected(f"{what} stamp", f"{what}: header.stamp {stamp} ns is negative; expected the capture "
                                             "time")
    return stamp


def frame_id(msg: Any) -> str:
    return str(getattr(msg.header, "frame_id", "") or "").lstrip("/")


def _check_size(what: str, width: int, height: int, max_pixels: int) -> None:
    if width <= 0 or height <= 0:
        raise InputRejected(f"{what} size", f"{what}: size {width}x{height}; expected width and height > 0")
    if width * height > max_pixels:
        raise InputRejected(f"{what} too large", f"{what}: {width}x{height} = {width * height} pixels; expected at "
                                                 f"most max_image_pixels {max_pixels}")


def compressed_size(msg: Any) -> tuple[int, int]:
    """(width, height) read from a CompressedImage's header only (nothing is decoded, so a small file that
    unpacks to gigabytes is refused before it is)."""
    from PIL import Image as PILImage

    try:
        with PILImage.open(io.BytesIO(bytes(msg.data))) as im:
            return int(im.width), int(im.height)
    except PILImage.DecompressionBombError as exc:
        raise InputRejected("image too large", f"CompressedImage: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - Pillow raises many types for data that is not an image
        raise InputRejected("image encoding", f"CompressedImage (format {str(msg.format)!r}): not a "
                                              f"{'/'.join(COMPRESSED_FORMATS)} image ({type(exc).__name__}: {exc})"
                            ) from None


def image_sample(msg: Any, max_pixels: int, what: str = "image") -> tuple[int, np.ndarray, str]:
    """Image or CompressedImage -> (stamp ns, [H, W, 3] uint8 RGB, frame id)."""
    stamp = stamp_ns(msg, what)
    if stamp == 0:
        raise InputRejected(f"{what} stamp", f"{what}: header.stamp is 0; expected the capture time")
    if hasattr(msg, "format") and not hasattr(msg, "encoding"):
        _check_size(what, *compressed_size(msg), max_pixels)
    else:
        _check_size(what, int(msg.width), int(msg.height), max_pixels)
        if msg.encoding not in COLOUR_ENCODINGS:
            raise InputRejected(f"{what} encoding", f"{what}: encoding {msg.encoding!r}; expected one of "
                                                    f"{', '.join(COLOUR_ENCODINGS)}")
    try:
        rgb = msg_adapters.image_to_rgb(msg)
    except ValueError as exc:
        raise InputRejected(f"{what} encoding", f"{what}: {exc}") from None
    return stamp, np.ascontiguousarray(rgb), frame_id(msg)


def _single_channel(msg: Any, max_pixels: int, what: str, encodings: tuple[str, ...]) -> tuple[int, np.ndarray]:
    stamp = stamp_ns(msg, what)
    _check_size(what, int(msg.width), int(msg.height), max_pixels)
    if msg.encoding not in encodings:
        raise InputRejected(f"{what} encoding", f"{what}: encoding {msg.encoding!r}; expected one of "
                                                f"{', '.join(encodings)}")
    try:
        return stamp, msg_adapters.image_to_numpy(msg).copy()
    except ValueError as exc:
        raise InputRejected(f"{what} encoding", f"{what}: {exc}") from None


def depth_sample(msg: Any, max_pixels: int, what: str = "depth") -> tuple[int, np.ndarray]:
    """Depth Image -> (stamp ns, [H, W] depth as encoded: uint16 millimetres or float32 metres)."""
    return _single_channel(msg, max_pixels, what, DEPTH_ENCODINGS)


def ids_sample(kind: str, msg: Any, max_pixels: int) -> tuple[int, np.ndarray]:
    """Object or part id Image -> (stamp ns, [H, W] ids)."""
    return _single_channel(msg, max_pixels, f"gt {kind}", ID_ENCODINGS)


def camera_info_sample(msg: Any, max_pixels: int) -> tuple[int, msg_adapters.CameraModel]:
    """CameraInfo -> (stamp ns, CameraModel); NaN/inf or non-positive focal lengths are refused by the adapter."""
    stamp = stamp_ns(msg, "camera_info")
    try:
        camera = msg_adapters.camera_info_to_intrinsics(msg)
    except ValueError as exc:
        raise InputRejected("camera_info", f"camera_info: {exc}") from None
    K = np.asarray(camera.K, np.float64)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):  # the adapter checks this too (H2)
        raise InputRejected("camera_info", f"camera_info: K has fx={K[0, 0]}, fy={K[1, 1]}; expected finite focal "
                                           "lengths > 0 (a calibrated camera)")
    _check_size("camera_info", int(camera.width), int(camera.height), max_pixels)
    return stamp, camera


def _finite_rigid(T: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(T)):
        raise InputRejected("invalid pose", f"{what}: position or orientation is not finite; expected a finite "
                                            "position and unit quaternion")
    return T


def pose_sample(msg: Any, fixed_frame: str) -> tuple[int, np.ndarray]:
    """PoseStamped -> (stamp ns, [4, 4] fixed_T_camera)."""
    stamp = stamp_ns(msg, "pose")
    frame = frame_id(msg)
    if frame and frame != fixed_frame:
        raise InputRejected("pose frame", f"pose: frame_id {frame!r}; expected fixed_frame {fixed_frame!r} (set "
                                          "the fixed_frame parameter)")
    try:
        T = msg_adapters.pose_stamped_to_matrix(msg)
    except ValueError as exc:
        raise InputRejected("invalid pose", f"pose: {exc}; expected a finite position and unit quaternion") from None
    return stamp, _finite_rigid(T, "pose")


def odometry_sample(msg: Any, fixed_frame: str) -> tuple[int, np.ndarray, str]:
    """Odometry -> (stamp ns, [4, 4] fixed_T_child, child frame id); the caller maps the child frame to the
    camera's (:class:`OdometryCamera`)."""
    stamp = stamp_ns(msg, "odometry")
    frame = frame_id(msg)
    if frame and frame != fixed_frame:
        raise InputRejected("pose frame", f"odometry: frame_id {frame!r}; expected fixed_frame {fixed_frame!r} (set "
                                          "the fixed_frame parameter)")
    try:
        T = msg_adapters.odometry_to_matrix(msg)
    except ValueError as exc:
        raise InputRejected("invalid pose", f"odometry: {exc}; expected a finite position and unit quaternion"
                            ) from None
    return stamp, _finite_rigid(T, "odometry"), str(msg.child_frame_id or "").lstrip("/")


def tf_edges(msg: Any, static: bool) -> list:
    """TFMessage -> the StampedTransform edges; InputRejected naming the bad transform."""
    try:
        edges = msg_adapters.tf_message_to_transforms(msg, static=static)
    except ValueError as exc:
        raise InputRejected("invalid transform", f"{'/tf_static' if static else '/tf'}: {exc}") from None
    for e in edges:
        if not (e.parent and e.child) or not np.all(np.isfinite(e.matrix)):
            raise InputRejected("invalid transform", f"{'/tf_static' if static else '/tf'}: transform "
                                                     f"{e.parent!r} -> {e.child!r}: expected named frames and a "
                                                     "finite transform")
    return edges


def labels_sample(text: Any) -> SceneLabels:
    """std_msgs/String labels JSON -> SceneLabels (the README's annotation contract)."""
    text = str(text)
    if len(text) > MAX_LABELS_BYTES:
        raise InputRejected("labels", f"labels: {len(text)} characters; expected at most {MAX_LABELS_BYTES}")
    try:
        return SceneLabels.from_json(text)
    except ValueError as exc:
        raise InputRejected("labels", f"labels: {exc}") from None


class OdometryCamera:
    """Maps an Odometry's child frame to the camera optical frame: the ``camera_frame_extrinsic`` parameter when
    set, else /tf_static (edges fed by the node when tf2 messages are importable), else the identity when the child
    frame is empty or is the image's own frame; anything else is refused, never guessed."""

    def __init__(self, extrinsic: np.ndarray | None) -> None:
        from opennerf_core.transforms import TransformBuffer

        self.extrinsic = extrinsic
        """[4, 4] child_T_camera from the parameter, or None."""
        self.static_tf = TransformBuffer()
        self.camera_frame: str | None = None
        """The images' (and camera infos') frame id, once one arrived."""

    def camera_pose(self, T_fixed_child: np.ndarray, child: str) -> np.ndarray:
        if self.extrinsic is not None:
            return T_fixed_child @ self.extrinsic
        camera = self.camera_frame
        if not child or child == camera:
            return T_fixed_child
        if camera is None:
            raise InputRejected("odometry frame", f"odometry: child_frame_id {child!r} and no image yet to tell the "
                                                  "camera frame; expected camera_frame_extrinsic, or an image first")
        try:
            return T_fixed_child @ self.static_tf.lookup(child, camera, None)
        except LookupError:
            raise InputRejected("odometry frame", f"odometry: child_frame_id {child!r} is not the camera frame "
                                                  f"{camera!r}; expected camera_frame_extrinsic (the camera in "
                                                  f"{child!r} as 'x y z qx qy qz qw') or /tf_static joining them"
                                ) from None
