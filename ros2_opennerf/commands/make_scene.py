"""``opennerf make-scene OUT.mcap``: render the procedural demo scene into a rosbag2 MCAP (or bag directory)."""

from __future__ import annotations

import argparse
import re
import time

from ros2_opennerf.cli import CliError

LAYOUTS = ("table", "explore")
"""opennerf_core.scene.config.LAYOUTS, spelled out so that `--help` needs no numpy (a test keeps them equal)."""
MIN_FRAMES = 2
"""Fewest frames: /tf interpolation and the pipeline need at least two views."""
MIN_SIZE = (32, 24)
"""Smallest image (width, height)."""
MAX_SIDE = 4096
"""Largest image side: beyond that the pure-numpy renderer takes minutes per frame."""


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> (width, height); raises CliError with the accepted form."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match:
        raise CliError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 200x150")
    width, height = int(match.group(1)), int(match.group(2))
    if width < MIN_SIZE[0] or height < MIN_SIZE[1]:
        raise CliError(f"--size {text}: must be at least {MIN_SIZE[0]}x{MIN_SIZE[1]}")
    if width > MAX_SIDE or height > MAX_SIDE:
        raise CliError(f"--size {text}: each side must be at most {MAX_SIDE}")
    return width, height


def add_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="OUT", help="output: a .mcap file, or any other path for a rosbag2 directory")
    parser.add_argument("--seed", type=int, default=0, help="scene layout and camera path seed (default 0)")
    parser.add_argument("--layout", choices=LAYOUTS, default="table",
                        help="table: the demo, one table seen all round; explore: a room with a table and a desk 4.5 m "
                        "apart, the camera walks from one to the other (default table)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="explore only: copies of the table and desk along a corridor, 9 m apart (default 1)")
    parser.add_argument("--frames", type=int, default=None,
                        help=f"number of frames, >= {MIN_FRAMES} (default 72; explore: 120 per copy)")
    parser.add_argument("--size", default="200x150", help="image size WIDTHxHEIGHT (default 200x150)")
    parser.add_argument("--rate", type=float, default=10.0, help="image rate in Hz (default 10)")
    parser.add_argument(
        "--compressed", action="store_true", help="write JPEG on /camera/image_raw/compressed instead of raw rgb8"
    )
    parser.add_argument("--no-depth", action="store_true", help="leave out /camera/depth (an RGB-only bag)")
    parser.add_argument("--no-poses", action="store_true",
                        help="leave out /camera/pose, /tf and /tf_static (poses must come from the images)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.repeat < 1 or (args.repeat > 1 and args.layout != "explore"):
        raise CliError(f"--repeat {args.repeat}: must be >= 1, and 1 unless --layout explore")
    if args.frames is None:
        args.frames = 120 * args.repeat if args.layout == "explore" else 72
    if args.frames < MIN_FRAMES:
        raise CliError(f"--frames {args.frames}: must be >= {MIN_FRAMES}")
    if not args.rate > 0:
        raise CliError(f"--rate {args.rate}: must be > 0")
    width, height = parse_size(args.size)

    # Imported here so `opennerf make-scene --help` stays instant.
    from opennerf_core.scenes import SceneConfig, generate_frames
    from ros2_opennerf.bag_writer import write_scene_bag

    config = SceneConfig(seed=args.seed, layout=args.layout, repeat=args.repeat, num_frames=args.frames, width=width,
                         height=height, rate_hz=args.rate)
    started = time.perf_counter()
    try:
        frames, labels = generate_frames(config)
        summary = write_scene_bag(
            args.out,
            frames,
            labels,
            compressed=args.compressed,
            rate_hz=args.rate,
            progress=not args.quiet,
            total=args.frames,
            depth=not args.no_depth,
            poses=not args.no_poses,
        )
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
    seconds = time.perf_counter() - started

    span = (summary.end_ns - summary.start_ns) / 1e9
    print(
        f"wrote {summary.path} ({summary.num_frames} frames {width}x{height}, layout {args.layout} x{args.repeat}, "
        f"seed {args.seed}, "
        f"{summary.message_count} messages over {span:.2f} s of bag time) in {seconds:.1f} s"
    )
    if summary.mcap_path != summary.path:
        print(f"  storage: {summary.mcap_path}")
    for topic, count in sorted(summary.message_counts.items()):
        print(f"  {topic:32s} {count:6d}")
    objects = ", ".join(f"{i} {n}" for i, n in sorted(labels.objects.items()))
    parts = ", ".join(f"{i} {n}" for i, (n, _) in sorted(labels.parts.items()))
    print(f"  objects: {objects}")
    print(f"  parts:   {parts}")
    return 0
