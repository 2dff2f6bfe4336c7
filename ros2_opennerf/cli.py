"""The ``opennerf`` command: one entry point, one module per subcommand (loaded only when used)."""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "make-scene": ("ros2_opennerf.commands.make_scene", "render the procedural demo scene into a rosbag2 MCAP"),
    "inspect": ("ros2_opennerf.commands.inspect", "list a bag's topics and what the pipeline can use"),
    "replay": ("ros2_opennerf.commands.replay", "train on a bag and answer queries, with metrics"),
    "poses": ("ros2_opennerf.commands.poses", "camera poses from images alone (structure from motion, pycolmap)"),
    "query": ("ros2_opennerf.commands.query", "answer queries from a saved checkpoint"),
    "batch": ("ros2_opennerf.commands.batch", "replay many bags on Ray (local or a cluster), resumable"),
    "play": ("ros2_opennerf.commands.play", "publish a bag's topics to drive the live node"),
    "ask": ("ros2_opennerf.commands.ask", "call the node's query service"),
    "models": ("ros2_opennerf.commands.models", "export and check the real foundation models (ONNX)"),
    "view": ("ros2_opennerf.viewer.command", "web viewer of a checkpoint or the live node (viser)"),
}


class CliError(Exception):
    """An error the user can fix; printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="opennerf", description="Open-vocabulary embedding fields for ROS 2.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        # Each module registers its own arguments; import lazily so `opennerf ask` does not load torch.
        if len(sys.argv) > 1 and sys.argv[1] == name:
            module = importlib.import_module(module_name)
            module.add_parser(sub.add_parser(name, help=help_text, description=help_text))
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    saved = sys.argv
    sys.argv = [saved[0], *argv]
    try:
        args = build_parser().parse_args(argv)
        module = importlib.import_module(SUBCOMMANDS[args.command][0])
        return int(module.run(args) or 0)
    except CliError as exc:
        print(f"opennerf {argv[0] if argv else ''}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        sys.argv = saved


if __name__ == "__main__":
    # Under `python -m` this file is also `__main__`; the commands raise the CliError of `ros2_opennerf.cli`.
    from ros2_opennerf.cli import main as _main

    sys.exit(_main())
