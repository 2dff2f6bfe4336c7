"""Frame sources other than topics: image folders, nerfstudio / instant-ngp ``transforms.json``, COLMAP models.

:func:`open_folder` picks the reader by what the folder holds; :func:`is_bag` tells a recorded bag from a folder.
Each reader returns :class:`FolderFrames` (``opennerf_core.types.Frame`` objects, NaN poses / intrinsics where the
source has none, stamped by sorted position).
"""

from __future__ import annotations

from pathlib import Path

from ros2_opennerf.sources.base import FolderFrames, SourceError
from ros2_opennerf.sources.colmap_model import is_colmap_folder, read_colmap_folder
from ros2_opennerf.sources.image_folder import read_image_folder
from ros2_opennerf.sources.nerfstudio import read_transforms_json


def is_bag(path: str | Path) -> bool:
    """An .mcap / .db3 file or a rosbag2 folder (metadata.yaml, or .mcap / .db3 files in it)."""
    path = Path(path)
    if path.suffix in (".mcap", ".db3"):
        return True  # even when missing: the bag reader says so
    if path.is_file():
        return False
    if path.is_dir():
        return (path / "metadata.yaml").is_file() or any(p.suffix in (".mcap", ".db3") for p in path.iterdir())
    return False


def open_folder(path: str | Path) -> FolderFrames:
    """A transforms.json (the file or a folder holding it), a COLMAP model folder or a folder of images."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_file() and path.name.endswith(".json"):
        return read_transforms_json(path)
    if path.is_dir() and (path / "transforms.json").is_file():
        return read_transforms_json(path)
    if path.is_dir() and is_colmap_folder(path):
        return read_colmap_folder(path)
    if path.is_dir():
        return read_image_folder(path)
    raise SourceError(f"{path}: expected a bag (.mcap, .db3, rosbag2 folder), an image folder, a folder with "
                      "transforms.json or a COLMAP model")


__all__ = ["FolderFrames", "SourceError", "is_bag", "open_folder", "read_colmap_folder", "read_image_folder",
           "read_transforms_json"]
