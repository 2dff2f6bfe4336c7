"""A folder of images: ``*.jpg`` / ``*.png`` sorted by name, directly or in ``images/`` (nerfstudio's layout), with
optional ``depth/<stem>.png`` (16-bit millimetres); or the 3DMatch / 7-Scenes layout (``frame-N.color.png``,
``frame-N.depth.png``, ``frame-N.pose.txt`` camera-to-world, ``camera-intrinsics.txt``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ros2_opennerf.sources.base import (
    IMAGE_SUFFIXES,
    FolderFrames,
    SourceError,
    make_frame,
    read_depth_png,
    read_rgb,
)


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise SourceError(f"{path}: expected a {shape[0]}x{shape[1]} matrix of numbers ({exc})") from None
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise SourceError(f"{path}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def read_image_folder(path: str | Path) -> FolderFrames:
    """The images of ``path`` (see the module docstring); SourceError when there are none."""
    path = Path(path)
    if not path.is_dir():
        raise SourceError(f"{path}: not a folder")
    root = path / "images" if (path / "images").is_dir() else path
    files = _images_in(root)
    colour = [p for p in files if p.name.lower().rsplit(".", 2)[-2:-1] == ["color"]]
    if colour:
        return _read_3dmatch(path, root, colour)
    depth_dir = next((d for d in (path / "depth", root / "depth") if d.is_dir()), None)
    if not files:
        raise SourceError(f"{path}: no images (expected *.jpg or *.png in {path} or {path}/images)")
    frames = []
    for i, f in enumerate(files):
        rgb = read_rgb(f)
        depth = None
        if depth_dir is not None and (depth_dir / f"{f.stem}.png").is_file():
            depth = read_depth_png(depth_dir / f"{f.stem}.png", rgb.shape[:2])
        frames.append(make_frame(i, rgb, depth=depth))
    return FolderFrames(kind="images", path=path, frames=frames, names=[f.name for f in files], image_paths=files,
                        image_dir=root)


def _read_3dmatch(path: Path, root: Path, colour: list[Path]) -> FolderFrames:
    intrinsics = next((d / "camera-intrinsics.txt" for d in (root, path, path.parent)
                       if (d / "camera-intrinsics.txt").is_file()), None)
    K = _read_matrix(intrinsics, (3, 3)) if intrinsics is not None else None
    frames = []
    poses = 0
    for i, f in enumerate(colour):
        stem = f.name[: -len(".color" + f.suffix)]
        rgb = read_rgb(f)
        depth_file = root / f"{stem}.depth.png"
        depth = read_depth_png(depth_file, rgb.shape[:2]) if depth_file.is_file() else None
        pose_file = root / f"{stem}.pose.txt"
        pose = _read_matrix(pose_file, (4, 4)) if pose_file.is_file() else None
        poses += pose is not None
        frames.append(make_frame(i, rgb, K=None if K is None else K.copy(), pose_c2w=pose, depth=depth))
    return FolderFrames(kind="3dmatch", path=path, frames=frames, names=[f.name for f in colour],
                        image_paths=colour, image_dir=root, poses_from="pose files" if poses == len(frames) else "")
