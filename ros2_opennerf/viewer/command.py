"""``opennerf view CHECKPOINT [--port 8080]`` / ``opennerf view --live``: serve the web viewer on 127.0.0.1."""

from __future__ import annotations

import argparse
import time

from ros2_opennerf.cli import CliError


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", nargs="?", default=None,
                   help="checkpoint written by `opennerf replay` or the node's ~/save_checkpoint (not with --live)")
    p.add_argument("--live", action="store_true", help="ask the running node (its ~/query and ~/map_cloud)")
    p.add_argument("--node", default="/opennerf", help="the node's name with --live (default /opennerf)")
    p.add_argument("--port", type=int, default=8080, help="HTTP port on 127.0.0.1 (default 8080)")
    p.add_argument("--device", default="cpu", help="auto, cpu or cuda (checkpoint only)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the node's answers (--live)")
    p.add_argument("--max-map-points", type=int, default=400_000,
                   help="draw at most this many map points (a fixed random subset beyond)")


def run(args: argparse.Namespace) -> int:
    if args.live == (args.checkpoint is not None):
        raise CliError("expected a CHECKPOINT or --live (one of them)")
    if not 0 < args.port < 65536:
        raise CliError(f"--port {args.port}: expected 1..65535")
    if args.max_map_points < 1:
        raise CliError(f"--max-map-points {args.max_map_points}: expected at least 1")
    from ros2_opennerf.viewer.app import ViewerApp
    from ros2_opennerf.viewer.sources import CheckpointSource, LiveSource

    try:
        source = LiveSource(args.node, timeout_s=args.timeout) if args.live else \
            CheckpointSource.from_checkpoint(args.checkpoint, device=args.device)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    try:
        app = ViewerApp(source, host="127.0.0.1", port=args.port, max_map_points=args.max_map_points)
    except OSError as exc:
        source.close()
        raise CliError(f"--port {args.port}: cannot listen on 127.0.0.1 ({exc})") from None
    what = f"the node {args.node}" if args.live else args.checkpoint
    print(f"opennerf view: {what} on {app.url} ({app.map_points} map points, {app.num_views} views); Ctrl-C stops",
          flush=True)
    try:
        while True:
            time.sleep(1.0)
    finally:
        app.close()
