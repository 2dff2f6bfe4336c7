"""A nerfstudio / instant-ngp ``transforms.json``: camera-to-world poses in the OpenGL camera convention (x right,
y up, z backwards) and intrinsics ``fl_x fl_y cx cy w h`` (or ``camera_angle_x``), global or per frame.

Conversions: the optical frame is the OpenGL camera turned 180 degrees about x (``T_opt = T_gl @ diag(1, -1, -1,
1)``); nerfstudio and instant-ngp put pixel centres at +0.5 as COLMAP does (their ``cx`` is COLMAP's), so the
project's ``cx = cx_file - 0.5``. Frames are read sorted by ``file_path``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ros2_opennerf.sources.base import FolderFrames, SourceError, make_frame, read_depth_png, read_rgb
from ros2_opennerf.sources.lens import undistort_frame

OPENGL_TO_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplied onto an OpenGL camera-to-world pose: the optical (REP 103) camera-to-world pose."""
PIXEL_CENTRE_OFFSET = 0.5
"""nerfstudio's / instant-ngp's principal point minus the project's (OpenCV's)."""
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")


def _number(entry: dict, key: str, where: str) -> float | None:
    if key not in entry:
        return None
    value = entry[key]
    if not isinstance(value, int | float) or not math.isfinite(value):
        raise SourceError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def intrinsics_of(entry: dict, defaults: dict, where: str) -> tuple[np.ndarray, int, int, np.ndarray]:
    """(K [3, 3] in the project's convention, width, height, distortion [k1, k2, p1, p2, k3]) of one frame: its own
    keys over the file's."""
    def get(key: str) -> float | None:
        own = _number(entry, key, where)
        return own if own is not None else _number(defaults, key, "transforms.json")

    w, h = get("w"), get("h")
    if w is None or h is None:
        raise SourceError(f"{where}: no image size (expected w and h in the frame or at the top level)")
    fx, fy = get("fl_x"), get("fl_y")
    angle_x = get("camera_angle_x")
    if fx is None and angle_x is not None:
        fx = 0.5 * w / math.tan(0.5 * angle_x)
    if fx is None:
        raise SourceError(f"{where}: no focal length (expected fl_x, or camera_angle_x)")
    if fy is None:
        angle_y = get("camera_angle_y")
        fy = 0.5 * h / math.tan(0.5 * angle_y) if angle_y is not None else fx
    cx, cy = get("cx"), get("cy")
    cx = w / 2.0 if cx is None else cx
    cy = h / 2.0 if cy is None else cy
    K = np.array([[fx, 0.0, cx - PIXEL_CENTRE_OFFSET], [0.0, fy, cy - PIXEL_CENTRE_OFFSET], [0.0, 0.0, 1.0]])
    D = np.array([get(k) or 0.0 for k in DISTORTION_KEYS])
    return K, int(w), int(h), D


def opengl_to_optical(transform_matrix) -> np.ndarray:
    """A ``transform_matrix`` (OpenGL camera-to-world, 4x4 or 3x4) -> [4, 4] optical camera-to-world."""
    T = np.asarray(transform_matrix, dtype=np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"expected a finite 4x4 (or 3x4) matrix, got shape {T.shape}")
    return T @ OPENGL_TO_OPTICAL


def _resolve(base: Path, file_path: str) -> Path:
    p = base / file_path
    if p.is_file():
        return p
    for suffix in (".png", ".jpg", ".jpeg"):  # the Blender synthetic sets omit the extension
        if p.with_name(p.name + suffix).is_file():
            return p.with_name(p.name + suffix)
    return p


def read_transforms_json(path: str | Path) -> FolderFrames:
    """The frames of a ``transforms.json`` (``path`` is the file or its folder)."""
    path = Path(path)
    file = path / "transforms.json" if path.is_dir() else path
    base = file.parent
    try:
        data = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SourceError(f"{file}: cannot read transforms.json ({exc})") from None
    entries = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(entries, list) or not entries:
        raise SourceError(f"{file}: expected a JSON object with a non-empty 'frames' list")
    for n, e in enumerate(entries):
        if not isinstance(e, dict) or "file_path" not in e or "transform_matrix" not in e:
            raise SourceError(f"{file}: frames[{n}] needs 'file_path' and 'transform_matrix'")
    entries = sorted(entries, key=lambda e: str(e["file_path"]))
    frames, names, paths = [], [], []
    undistorted = False
    for i, entry in enumerate(entries):
        where = f"{file}: frame {entry['file_path']}"
        image_path = _resolve(base, str(entry["file_path"]))
        if not image_path.is_file():
            raise SourceError(f"{where}: image {image_path} not found")
        rgb = read_rgb(image_path)
        K, w, h, D = intrinsics_of(entry, data, where)
        if rgb.shape[:2] != (h, w):
            raise SourceError(f"{where}: image is {rgb.shape[1]}x{rgb.shape[0]}, transforms.json says {w}x{h}")
        try:
            pose = opengl_to_optical(entry["transform_matrix"])
        except ValueError as exc:
            raise SourceError(f"{where}: transform_matrix: {exc}") from None
        depth = None
        if entry.get("depth_file_path"):
            depth = read_depth_png(base / str(entry["depth_file_path"]), (h, w))
        frame = make_frame(i, rgb, K=K, pose_c2w=pose, depth=depth)
        lens = bool(np.any(D != 0))
        undistorted |= lens
        frames.append(undistort_frame(frame, "plumb_bob", D, where=where) if lens else frame)
        paths.append(image_path)
        names.append(str(image_path.relative_to(base)))
    return FolderFrames(kind="nerfstudio", path=path, frames=frames, names=names, image_paths=paths, image_dir=base,
                        undistorted=undistorted, poses_from="transforms.json")
