"""``opennerf query CKPT --query TEXT``: answer queries from a saved checkpoint, without training."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ros2_opennerf.cli import CliError


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="checkpoint.pt written by `opennerf replay` or the node")
    p.add_argument("--query", action="append", required=True, metavar="TEXT", help="a query (repeatable)")
    p.add_argument("--level", default="auto", choices=["auto", "object", "part", "background"])
    p.add_argument("--threshold", type=float, default=0.0, help="absolute relevancy threshold (<= 0: relative)")
    p.add_argument("--device", default="cpu", help="auto, cpu or cuda")
    p.add_argument("--out", default="runs/query", help="output directory")


def run(args: argparse.Namespace) -> int:
    from opennerf_core.engine import Engine
    from opennerf_core.evaluation import write_query_result

    try:
        engine = Engine.load_checkpoint(args.checkpoint, config_overrides={"device": args.device})
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    for text in args.query:
        try:
            result = engine.query(text, level=args.level, threshold=args.threshold)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        paths = write_query_result(result, out)
        print(json.dumps({
            "query": result.text, "level_used": result.level_used, "num_points": int(len(result.points)),
            "max_relevancy": round(result.max_relevancy, 4), "centroid": [round(float(c), 4) for c in result.centroid],
            "box_size": [round(float(c), 4) for c in result.box.size],
            "files": {k: str(v) for k, v in paths.items()},
        }))
    return 0
