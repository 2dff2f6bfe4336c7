"""Where ``opennerf replay`` gets its posed frames: a bag's topics (streamed, as always), a folder's own poses, or
structure from motion (``--poses colmap``), or a COLMAP model written before (``--poses colmap:DIR``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from ros2_opennerf.cli import CliError
from ros2_opennerf.commands.poses import _named, add_sfm_arguments, sfm_options


def add_pose_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--poses", default=None, metavar="topic|colmap|colmap:DIR",
                   help="where poses come from: the bag's pose topic or /tf (default for bags), the folder's own "
                   "(transforms.json, COLMAP model, pose files); 'colmap' runs structure from motion first (a bag's "
                   "pose topics and TF are then ignored), 'colmap:DIR' reuses a model (e.g. from `opennerf poses`)")
    add_sfm_arguments(p)
    p.add_argument("--refine-poses", choices=("auto", "on", "off"), default="off",
                   help="learn a pose correction per training frame with the field and align each held-out view's "
                   "pose to the field before scoring it; auto: where the poses come from structure from motion "
                   "(--poses colmap, colmap:DIR, a COLMAP model, transforms.json); default off (on the demo without "
                   "poses it did not pay: AUPRC 82.3 against 82.6, held-out PSNR 19.5 against 19.8)")


ESTIMATED_POSES = ("the COLMAP model", "transforms.json")
"""``FolderFrames.poses_from`` of sources whose poses some structure from motion estimated."""


def refine_poses(args: argparse.Namespace, source) -> bool:
    """Whether replay refines poses (``--refine-poses``; auto: where they come from structure from motion)."""
    if args.refine_poses != "auto":
        return args.refine_poses == "on"
    return bool(getattr(source, "estimated_poses", False))


@dataclass
class _FolderSource:
    """What replay reads from a source besides its frames (a bag's are its BagFrameSource's)."""

    labels: object
    stats: object = None
    warnings: list[str] = field(default_factory=list)
    topics: object = None
    estimated_poses: bool = False
    """Poses from structure from motion (see :func:`refine_poses`)."""

    def __post_init__(self) -> None:
        from ros2_opennerf.frames import FrameStats

        self.stats = FrameStats()


def replay_source(args: argparse.Namespace, topics, out: Path) -> tuple[object, Iterable]:
    """(source with ``labels``, ``stats``, ``warnings``, ``topics``; its frames in order) for ``args.bag``."""
    from opennerf_core.sfm import SfmError, trajectory_extent
    from ros2_opennerf.bags import BagError
    from ros2_opennerf.frames import BagFrameSource
    from ros2_opennerf.sources import SourceError, is_bag
    from ros2_opennerf.sources.load import load_frames, posed_by_model, posed_by_sfm

    poses = args.poses or ""
    if poses not in ("", "topic", "colmap") and not poses.startswith("colmap:"):
        raise CliError(f"--poses {poses!r}: expected topic, colmap or colmap:DIR")
    path = Path(args.bag)
    if is_bag(path) and poses in ("", "topic"):
        source = BagFrameSource(path, topics)
        return source, source
    if poses == "topic":
        raise CliError(f"--poses topic: {path} is not a bag; a folder's poses are its own (or use --poses colmap)")
    options = sfm_options(args) if poses == "colmap" else None  # bad --sfm-* values fail before the frames load
    try:
        loaded = load_frames(path, topics, max_frames=args.max_frames)
        if poses == "":
            if not loaded.has_poses or not all(f.K.size and (f.K == f.K).all() for f in loaded.frames):
                raise CliError(f"{path}: {len(loaded.frames)} images ({loaded.kind}) without poses or intrinsics; "
                               "run with --poses colmap (structure from motion) or `opennerf poses` first")
            print(f"{len(loaded.frames)} frames ({loaded.kind}), poses from {loaded.poses_from}", flush=True)
            frames = loaded.frames
        else:
            if poses == "colmap":
                posed = posed_by_sfm(loaded, options, workdir=out / "sfm_work", model_dir=out / "colmap",
                                     progress=not args.quiet)
                print(f"structure from motion: {len(posed.frames)} of {len(loaded.frames)} frames registered "
                      f"({posed.sfm.matching} matching); model in {out / 'colmap'}", flush=True)
            else:
                posed = posed_by_model(loaded, Path(poses.split(":", 1)[1]))
                print(f"{len(posed.frames)} of {len(loaded.frames)} frames posed by the model {poses[7:]}")
            print(posed.scale_line(), flush=True)
            if posed.warning:
                print(f"opennerf replay: warning: {posed.warning}", file=sys.stderr, flush=True)
            if posed.alignment is not None:
                a, extent = posed.alignment, trajectory_extent([f.pose_c2w for f in loaded.frames])
                print(f"against the source's own poses ({loaded.poses_from}): ATE {a.ate_rmse:.4f} after Sim(3) "
                      f"({100 * a.ate_rmse / max(extent, 1e-12):.2f}% of the extent {extent:.3f}), scale "
                      f"{a.scale:.4f}", flush=True)
            frames = posed.frames
    except (SfmError, SourceError, BagError, FileNotFoundError) as exc:
        raise CliError(_named(path, exc)) from None
    source = loaded.bag_source if loaded.bag_source is not None else _FolderSource(labels=loaded.labels)
    source.estimated_poses = poses != "" or loaded.poses_from in ESTIMATED_POSES
    return source, frames


def write_trajectory(out: Path, frames) -> Path:
    """OUT/trajectory.tum: every frame replay used (training and held out), in frame order."""
    from opennerf_core.sfm import write_tum

    frames = sorted(frames, key=lambda f: f.index)
    return write_tum(out / "trajectory.tum", [f.stamp_ns * 1e-9 for f in frames], [f.pose_c2w for f in frames])
