"""What every folder source yields: frames (poses and intrinsics NaN where the source has none) and their names."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opennerf_core.types import Frame, SceneLabels

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
"""Image files a folder source reads (any case)."""

FRAME_ID = "camera_optical_frame"
"""frame_id given to frames read from folders (they have no ROS header)."""


class SourceError(ValueError):
    """A folder that cannot be read as the source it looks like; names the path and what was expected."""


@dataclass
class FolderFrames:
    """The frames of one folder, in sorted order; stamps are the position in that order (frame i at i seconds)."""

    kind: str
    """"images", "3dmatch", "nerfstudio" or "colmap"."""
    path: Path
    """The folder (or transforms.json) given."""
    frames: list[Frame]
    """Frames with ``pose_c2w`` / ``K`` all NaN where the source has none."""
    names: list[str]
    """Per frame, its file's path relative to :attr:`image_dir` (the image's name in a COLMAP model)."""
    image_paths: list[Path]
    """Per frame, its image file."""
    image_dir: Path
    """Folder the names are relative to."""
    poses_from: str = ""
    """What the poses came from ("transforms.json", "the COLMAP model", "pose files"); "" when there are none."""
    labels: SceneLabels = field(default_factory=SceneLabels)
    """Object names (folders carry no annotations: empty)."""
    undistorted: bool = False
    """Some frames' images were undistorted on reading (a camera with a lens): their files are not the images the
    frames hold, so structure from motion must read the frames' arrays, not :attr:`image_paths`."""

    @property
    def has_poses(self) -> bool:
        return bool(self.frames) and all(np.all(np.isfinite(f.pose_c2w)) for f in self.frames)

    @property
    def has_intrinsics(self) -> bool:
        return bool(self.frames) and all(np.all(np.isfinite(f.K)) for f in self.frames)

    def describe(self) -> str:
        parts = [f"{len(self.frames)} images ({self.kind})"]
        parts.append(f"poses from {self.poses_from}" if self.has_poses else "no poses")
        parts.append("intrinsics given" if self.has_intrinsics else "no intrinsics")
        if any(f.depth is not None for f in self.frames):
            parts.append(f"depth for {sum(f.depth is not None for f in self.frames)}")
        return ", ".join(parts)


def unknown_pose() -> np.ndarray:
    return np.full((4, 4), np.nan)


def unknown_K() -> np.ndarray:
    return np.full((3, 3), np.nan)


def stamp_ns(index: int) -> int:
    """Folder frames are stamped by position: frame i at i seconds (TUM files then read 0, 1, 2, ...)."""
    return int(index) * 1_000_000_000


def read_rgb(path: Path) -> np.ndarray:
    """[H, W, 3] uint8 RGB of an image file; SourceError when it cannot be read."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except (OSError, UnidentifiedImageError) as exc:
        raise SourceError(f"{path}: cannot read the image ({exc})") from None


def read_depth_png(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A 16-bit PNG depth image in millimetres -> [H, W] float32 metres (0 = invalid), checked against ``shape``."""
    from PIL import Image

    from ros2_opennerf.frame_assembly import depth_to_metres

    with Image.open(path) as im:
        raw = np.asarray(im)
    if raw.dtype not in (np.uint16, np.int32) or raw.ndim != 2:
        raise SourceError(f"{path}: expected a 16-bit single-channel PNG (millimetres), got {raw.dtype} {raw.shape}")
    if raw.shape != shape:
        raise SourceError(f"{path}: depth is {raw.shape[1]}x{raw.shape[0]}, its image {shape[1]}x{shape[0]}")
    return depth_to_metres(raw.astype(np.uint16))


def make_frame(index: int, rgb: np.ndarray, K: np.ndarray | None = None, pose_c2w: np.ndarray | None = None,
               depth: np.ndarray | None = None) -> Frame:
    return Frame(index=index, stamp_ns=stamp_ns(index), rgb=rgb, K=unknown_K() if K is None else K,
                 pose_c2w=unknown_pose() if pose_c2w is None else pose_c2w, depth=depth, frame_id=FRAME_ID)
