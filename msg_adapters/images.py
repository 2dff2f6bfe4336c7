"""sensor_msgs/Image and CompressedImage <-> numpy (duck-typed: rclpy and mcap-decoded messages alike).

Raw images honour ``step`` (row padding) and ``is_bigendian``; writers always produce little-endian, unpadded
rows. Compressed images (jpeg, png) are decoded by OpenCV (faster than Pillow, bench/bench_decode.py) and encoded by
Pillow.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from msg_adapters.errors import UnsupportedEncodingError
from msg_adapters.poses import fill_header, header_dict

ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "mono16": ("u2", 1),
    "16UC1": ("u2", 1),
    "32FC1": ("f4", 1),
}
"""encoding -> (numpy dtype kind+size, channels) for the raw encodings this package reads and writes."""

RGB_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16")
"""Encodings ``image_to_rgb`` turns into colour (depth encodings 16UC1 / 32FC1 are refused on purpose)."""

COMPRESSED_FORMATS = ("jpeg", "png")
"""CompressedImage formats read (OpenCV) and written (Pillow)."""


def _data_bytes(data: Any) -> np.ndarray:
    """``data`` of an rclpy (array.array), mcap (bytes) or hand-built (list) message -> [N] uint8 without copying."""
    if isinstance(data, list | tuple):
        return np.asarray(data, dtype=np.uint8)
    return np.frombuffer(data, dtype=np.uint8)


def image_to_numpy(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> [H, W] or [H, W, C] array in the message's encoding (channel order kept).

    rgb8/bgr8 -> [H, W, 3] uint8, rgba8/bgra8 -> [H, W, 4] uint8, mono8 -> [H, W] uint8, mono16/16UC1 -> [H, W]
    uint16, 32FC1 -> [H, W] float32 (native byte order, writable copy).
    """
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise UnsupportedEncodingError(encoding, tuple(ENCODINGS))
    kind, channels = ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    dtype = np.dtype((">" if msg.is_bigendian else "<") + kind)
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise ValueError(
            f"Image step: {step} bytes is shorter than width {width} x {channels * dtype.itemsize} bytes/pixel "
            f"({encoding}) = {row_bytes}"
        )
    raw = _data_bytes(msg.data)
    if raw.size != step * height:
        raise ValueError(f"Image data: {raw.size} bytes, expected step {step} x height {height} = {step * height}")
    rows = raw.reshape(height, step)[:, :row_bytes]
    pixels = np.ascontiguousarray(rows).view(dtype).astype(dtype.newbyteorder("="), copy=True)
    shape = (height, width) if channels == 1 else (height, width, channels)
    return pixels.reshape(shape)


def _check_array(array: np.ndarray, encoding: str) -> np.ndarray:
    if encoding not in ENCODINGS:
        raise UnsupportedEncodingError(encoding, tuple(ENCODINGS))
    kind, channels = ENCODINGS[encoding]
    array = np.asarray(array)
    if channels == 1 and array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    expected = "[H, W]" if channels == 1 else f"[H, W, {channels}]"
    if (channels == 1 and array.ndim != 2) or (channels > 1 and (array.ndim != 3 or array.shape[2] != channels)):
        raise ValueError(f"array for encoding {encoding}: expected shape {expected}, got {array.shape}")
    if array.dtype.kind != kind[0] or array.dtype.itemsize != int(kind[1]):
        raise ValueError(f"array for encoding {encoding}: expected dtype {np.dtype(kind)}, got {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.dtype("<" + kind))


def numpy_to_image_dict(array: np.ndarray, encoding: str, stamp_ns: int = 0, frame_id: str = "") -> dict:
    """[H, W(, C)] array -> sensor_msgs/Image dict for mcap_ros2's writer (little-endian, unpadded rows)."""
    pixels = _check_array(array, encoding)
    height, width = pixels.shape[:2]
    return {
        "header": header_dict(stamp_ns, frame_id),
        "height": height,
        "width": width,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": width * (pixels.itemsize * (pixels.shape[2] if pixels.ndim == 3 else 1)),
        "data": pixels.tobytes(),
    }


def numpy_to_image(array: np.ndarray, encoding: str, stamp_ns: int = 0, frame_id: str = "") -> Any:
    """[H, W(, C)] array -> rclpy sensor_msgs/Image (little-endian, unpadded rows)."""
    from sensor_msgs.msg import Image

    d = numpy_to_image_dict(array, encoding, stamp_ns, frame_id)
    msg = Image(height=d["height"], width=d["width"], encoding=encoding, is_bigendian=0, step=d["step"])
    fill_header(msg.header, stamp_ns, frame_id)
    msg.data = d["data"]
    return msg


def _format_of(fmt: str) -> str:
    """CompressedImage.format ("jpeg", "png", or image_transport's "rgb8; jpeg compressed bgr8") -> jpeg|png."""
    text = str(fmt).lower()
    if "compresseddepth" in text:
        raise UnsupportedEncodingError(str(fmt), COMPRESSED_FORMATS, what="compressed image")
    for name in COMPRESSED_FORMATS:
        if name in text or (name == "jpeg" and "jpg" in text):
            return name
    raise UnsupportedEncodingError(str(fmt), COMPRESSED_FORMATS, what="compressed image")


def compressed_to_numpy(msg: Any) -> np.ndarray:
    """sensor_msgs/CompressedImage -> [H, W, 3] uint8 RGB, or [H, W] uint8/uint16 for grayscale images.

    Decoded by ``cv2.imdecode`` (3-17x faster than Pillow on 640x480 frames, the same pixels: bench/bench_decode.py);
    alpha is dropped and 16-bit colour keeps its top byte (as cv_bridge does).
    """
    import cv2

    fmt = _format_of(msg.format)
    data = _data_bytes(msg.data)
    out = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if out is None:
        raise ValueError(f"CompressedImage data (format {msg.format!r}): cannot decode as {fmt} "
                         f"({data.size} bytes that OpenCV does not read as an image)")
    if out.ndim == 3 and out.shape[2] == 1:
        out = out[:, :, 0]
    if out.ndim == 2:
        return out if out.dtype in (np.uint8, np.uint16) else out.astype(np.uint16)
    if out.dtype == np.uint16:
        out = (out >> 8).astype(np.uint8)
    return cv2.cvtColor(out, cv2.COLOR_BGRA2RGB if out.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def numpy_to_compressed_dict(
    array: np.ndarray, fmt: str = "jpeg", stamp_ns: int = 0, frame_id: str = "", quality: int = 90
) -> dict:
    """[H, W, 3] uint8 RGB or [H, W] uint8 (png also uint16) -> sensor_msgs/CompressedImage dict."""
    from PIL import Image as PILImage

    if fmt not in COMPRESSED_FORMATS:
        raise UnsupportedEncodingError(fmt, COMPRESSED_FORMATS, what="compressed image")
    array = np.asarray(array)
    ok = (array.ndim == 3 and array.shape[2] == 3 and array.dtype == np.uint8) or (
        array.ndim == 2 and (array.dtype == np.uint8 or (fmt == "png" and array.dtype == np.uint16))
    )
    if not ok:
        raise ValueError(
            f"array for {fmt}: expected [H, W, 3] uint8 RGB or [H, W] uint8"
            f"{' / uint16' if fmt == 'png' else ''}, got shape {array.shape} dtype {array.dtype}"
        )
    img = PILImage.fromarray(np.ascontiguousarray(array))
    buf = io.BytesIO()
    if fmt == "jpeg":
        img.save(buf, format="JPEG", quality=int(quality))
    else:
        img.save(buf, format="PNG")
    return {"header": header_dict(stamp_ns, frame_id), "format": fmt, "data": buf.getvalue()}


def numpy_to_compressed(
    array: np.ndarray, fmt: str = "jpeg", stamp_ns: int = 0, frame_id: str = "", quality: int = 90
) -> Any:
    """[H, W, 3] uint8 RGB or [H, W] uint8 -> rclpy sensor_msgs/CompressedImage."""
    from sensor_msgs.msg import CompressedImage

    d = numpy_to_compressed_dict(array, fmt, stamp_ns, frame_id, quality)
    msg = CompressedImage(format=d["format"])
    fill_header(msg.header, stamp_ns, frame_id)
    msg.data = d["data"]
    return msg


def is_compressed(msg: Any) -> bool:
    """True for a CompressedImage (it has ``format`` and no ``encoding``)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def _gray_to_rgb(gray: np.ndarray) -> np.ndarray:
    if gray.dtype == np.uint16:
        gray = (gray >> 8).astype(np.uint8)  # keep the top byte, like cv_bridge's mono16 -> mono8
    return np.repeat(gray[:, :, None], 3, axis=2)


def image_to_rgb(msg: Any) -> np.ndarray:
    """Image (rgb8, bgr8, rgba8, bgra8, mono8, mono16) or CompressedImage -> [H, W, 3] uint8 RGB."""
    if is_compressed(msg):
        pixels = compressed_to_numpy(msg)
        return _gray_to_rgb(pixels) if pixels.ndim == 2 else pixels
    encoding = str(msg.encoding)
    if encoding not in RGB_ENCODINGS:
        raise UnsupportedEncodingError(encoding, RGB_ENCODINGS, what="colour image")
    pixels = image_to_numpy(msg)
    if encoding in ("mono8", "mono16"):
        return _gray_to_rgb(pixels)
    if encoding.startswith("bgr"):
        pixels = pixels[:, :, 2::-1]
    return np.ascontiguousarray(pixels[:, :, :3])
