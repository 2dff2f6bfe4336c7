"""``opennerf poses SOURCE --out DIR``: camera poses from images alone (structure from motion with pycolmap)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ros2_opennerf.cli import CliError


def add_sfm_arguments(p: argparse.ArgumentParser) -> None:
    """The structure-from-motion options shared by ``poses`` and ``replay``."""
    p.add_argument("--sfm-max-size", type=int, default=1024, metavar="PIXELS",
                   help="downscale images to this longer side for feature extraction and matching (default 1024)")
    p.add_argument("--sfm-min-size", type=int, default=400, metavar="PIXELS",
                   help="upsample smaller images by an integer factor to reach this longer side for SIFT (default "
                   "400: a 200x150 bag is matched at 400x300, ~5x more accurate poses and ~10x the time; 0: off)")
    p.add_argument("--sfm-matching", choices=("auto", "sequential", "exhaustive"), default="auto",
                   help="auto (default): a bag sequentially with loop detection (video), a folder every pair up to "
                   "100 images, else sequentially")
    p.add_argument("--sfm-threads", type=int, default=-1, metavar="N",
                   help="threads of feature extraction, matching and mapping (default -1: all cores; 1 gives the "
                   "same model on every run, several threads may register a different set of frames)")


SFM_FLAGS = {"sfm_max_size": "--sfm-max-size", "sfm_min_size": "--sfm-min-size", "matching": "--sfm-matching",
             "num_threads": "--sfm-threads"}
"""SfmOptions field -> the argument that sets it (an invalid value's error names the argument)."""


def sfm_options(args: argparse.Namespace):
    from opennerf_core.sfm import SfmOptions

    options = SfmOptions(sfm_max_size=args.sfm_max_size, sfm_min_size=args.sfm_min_size, matching=args.sfm_matching,
                         num_threads=args.sfm_threads)
    try:
        options.validate()
    except ValueError as exc:
        flag = next((f for name, f in SFM_FLAGS.items() if str(exc).startswith(name)), " / ".join(SFM_FLAGS.values()))
        raise CliError(f"{flag}: {exc}") from None
    return options


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", help="a bag (.mcap, .db3, rosbag2 folder), a folder of images (directly or in images/, "
                   "optional depth/), a folder with transforms.json, or a COLMAP model folder")
    p.add_argument("--out", required=True, help="output folder: trajectory.tum and the model in colmap/")
    add_sfm_arguments(p)
    p.add_argument("--image-topic", default="/camera/image_raw", help="bag: Image or CompressedImage topic")
    p.add_argument("--camera-info-topic", default="/camera/camera_info",
                   help="bag: CameraInfo topic (optional: without it one shared camera is estimated)")
    p.add_argument("--depth-topic", default=None, help="bag: depth topic for metric scale (default /camera/depth)")
    p.add_argument("--max-frames", type=int, default=None, help="use at most this many frames")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from opennerf_core.sfm import SfmError, trajectory_extent, write_tum
    from ros2_opennerf.bags import BagError
    from ros2_opennerf.frames import TopicConfig
    from ros2_opennerf.sources import SourceError
    from ros2_opennerf.sources.load import load_frames, posed_by_sfm

    out = Path(args.out)
    options = sfm_options(args)
    depth_topic = TopicConfig.depth_topic if args.depth_topic is None else (args.depth_topic or None)
    topics = TopicConfig(image_topic=args.image_topic, camera_info_topic=args.camera_info_topic,
                         depth_topic=depth_topic)
    try:
        loaded = load_frames(args.source, topics, max_frames=args.max_frames)
        print(f"poses {args.source}: {len(loaded.frames)} frames ({loaded.kind}), structure from motion with "
              f"pycolmap (SIFT at <= {options.sfm_max_size} px"
              + (f", smaller images upsampled to >= {options.sfm_min_size} px)" if options.sfm_min_size else ")"),
              flush=True)
        posed = posed_by_sfm(loaded, options, workdir=out / "sfm_work", model_dir=out / "colmap",
                             progress=not args.quiet)
    except (SfmError, SourceError, BagError, FileNotFoundError) as exc:
        raise CliError(_named(args.source, exc)) from None
    if posed.warning:
        print(f"opennerf poses: warning: {posed.warning}", file=sys.stderr, flush=True)
    frames = posed.frames
    tum = write_tum(out / "trajectory.tum", [f.stamp_ns * 1e-9 for f in frames], [f.pose_c2w for f in frames])
    timings = posed.sfm.timings
    n = len(loaded.frames)
    per_frame = ", ".join(f"{k} {1000 * v / n:.0f} ms" for k, v in timings.items())
    print(f"registered {len(frames)} of {n} frames ({posed.sfm.matching} matching, {len(posed.sfm.points)} points); "
          f"per frame: {per_frame}")
    print(posed.scale_line())
    if posed.sfm.lens is not None:
        print(posed.sfm.lens.line())
    camera = _camera_summary(posed.sfm)
    if not all(f.K.size and np.isfinite(f.K).all() for f in loaded.frames):
        lens = camera.get("distortion_model")
        print(f"camera estimated: fx {camera['K'][0][0]:.2f}, fy {camera['K'][1][1]:.2f}, principal point "
              f"({camera['K'][0][2]:.2f}, {camera['K'][1][2]:.2f})"
              + (f", lens {lens} D = {[round(d, 5) for d in camera['D']]} (frames undistorted with it)" if lens
                 else ", no lens distortion"))
    summary = {"source": str(args.source), "frames": n, "registered": len(frames), "dropped": posed.dropped,
               "matching": posed.sfm.matching, "points": len(posed.sfm.points), "scale_source": posed.scale_source,
               "scale": posed.scale, "camera": camera, "timings_s": {k: round(v, 3) for k, v in timings.items()}}
    if posed.alignment is not None:
        a = posed.alignment
        extent = trajectory_extent([f.pose_c2w for f in loaded.frames])
        print(f"against the source's own poses ({loaded.poses_from}): ATE {a.ate_rmse:.4f} after Sim(3) alignment "
              f"({100 * a.ate_rmse / max(extent, 1e-12):.2f}% of the trajectory extent {extent:.3f}), max rotation "
              f"error {a.rotation_errors_deg.max():.2f} deg, Sim(3) scale {a.scale:.4f}")
        summary.update(ate_rmse=a.ate_rmse, extent=extent, rotation_error_max_deg=float(a.rotation_errors_deg.max()),
                       sim3_scale=a.scale)
    (out / "poses.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {tum}, {posed.sfm.model_dir}/ (COLMAP binary model), {out / 'poses.json'}")
    return 0


def _camera_summary(sfm) -> dict:
    """The first registered image's camera for poses.json: K (project pixel convention) and its lens, if any."""
    import numpy as np

    first = int(np.flatnonzero(sfm.registered)[0])
    lens = sfm.distortion[first] if sfm.distortion else None
    camera = {"K": np.round(sfm.K[first], 6).tolist()}
    if lens is not None:
        camera.update(distortion_model=lens[0], D=[float(d) for d in lens[1]])
    return camera


def _named(source, exc: Exception) -> str:
    """The error, starting with the source's path (once)."""
    text = str(exc)
    return text if text.startswith(str(source)) else f"{source}: {text}"
