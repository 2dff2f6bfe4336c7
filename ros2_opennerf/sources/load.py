"""Any source (a bag or a folder) -> frames with poses: the source's own, or structure from motion's.

Shared by ``opennerf poses`` and ``opennerf replay``. A bag read for structure from motion keeps its camera_info,
depth and annotations; its pose topic and TF are read only as a reference (metric scale, ATE).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opennerf_core.sfm import PosedFrames, SfmOptions, pose_frames_from_model, pose_frames_with_sfm
from opennerf_core.types import Frame, SceneLabels
from ros2_opennerf.sources import SourceError, is_bag, open_folder
from ros2_opennerf.sources.lens import undistorted


@dataclass
class LoadedFrames:
    """Every frame of a source, in order, with the names structure from motion gives them."""

    kind: str
    """"bag" or a folder kind ("images", "3dmatch", "nerfstudio", "colmap")."""
    frames: list[Frame]
    names: list[str]
    image_paths: list[Path] | None
    """Image files (folders): structure from motion reads them in place; None for a bag (arrays are written)."""
    labels: SceneLabels = field(default_factory=SceneLabels)
    poses_from: str = ""
    """What the frames' own poses came from ("" when they have none)."""
    bag_source: object = None
    """The BagFrameSource that read a bag (its stats and warnings), else None."""

    @property
    def has_poses(self) -> bool:
        return bool(self.frames) and all(np.all(np.isfinite(f.pose_c2w)) for f in self.frames)


def load_frames(path: str | Path, topics=None, max_frames: int | None = None) -> LoadedFrames:
    """All frames of ``path`` without requiring poses (a bag's poses, where it has them, are kept as a reference).

    ``topics``: the bag's TopicConfig (its ``poses_from_images`` is set here)."""
    path = Path(path)
    if is_bag(path):
        from ros2_opennerf.frames import BagFrameSource, TopicConfig

        topics = topics or TopicConfig()
        topics.poses_from_images = True
        source = BagFrameSource(path, topics)
        frames = []
        for frame in source:
            if max_frames is not None and len(frames) >= max_frames:
                break
            frames.append(frame)
        poses_from = source.topics.pose or " + ".join(source.topics.tf)
        loaded = LoadedFrames(kind="bag", frames=frames, names=[f"frame_{f.index:06d}.png" for f in frames],
                              image_paths=None, labels=source.labels, poses_from=poses_from, bag_source=source)
        return loaded
    folder = open_folder(path)
    n = len(folder.frames) if max_frames is None else min(max_frames, len(folder.frames))
    return LoadedFrames(kind=folder.kind, frames=folder.frames[:n], names=folder.names[:n],
                        image_paths=None if folder.undistorted else folder.image_paths[:n], labels=folder.labels,
                        poses_from=folder.poses_from)


def posed_by_sfm(loaded: LoadedFrames, options: SfmOptions, workdir: Path, model_dir: Path | None,
                 progress: bool = True) -> PosedFrames:
    """Structure from motion over every loaded frame (their own poses, if any, are the reference).

    A bag is a video-like sequence: ``matching="auto"`` matches it sequentially (with loop detection) at any length.
    Matching every pair of an orbit also pairs views half a turn apart, whose repeated texture (a checkered floor,
    a checkered ball) passes geometric verification and folds the model (bench/bench_sfm.py)."""
    if options.matching == "auto" and loaded.kind == "bag":
        options = dataclasses.replace(options, matching="sequential")
    if len(loaded.frames) < options.min_registered:
        raise SourceError(f"{len(loaded.frames)} frames; structure from motion needs at least "
                          f"{options.min_registered}")
    posed = pose_frames_with_sfm(loaded.frames, images=loaded.image_paths, names=loaded.names, options=options,
                                 workdir=workdir, model_dir=model_dir, progress=progress)
    return undistorted(posed, _posed_names(loaded, posed))


def posed_by_model(loaded: LoadedFrames, model_path: Path) -> PosedFrames:
    """The frames posed by a COLMAP model written before (``--poses colmap:DIR``, e.g. by ``opennerf poses``),
    undistorted where the model's camera has a lens."""
    posed = pose_frames_from_model(loaded.frames, loaded.names, model_path)
    return undistorted(posed, _posed_names(loaded, posed))


def _posed_names(loaded: LoadedFrames, posed: PosedFrames) -> list[str]:
    dropped = set(posed.dropped)
    return [name for i, name in enumerate(loaded.names) if i not in dropped]
