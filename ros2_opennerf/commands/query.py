"""``opennerf query CKPT --query TEXT``: answer queries from a saved checkpoint, without training.

Each query's segmented cloud is written as PLY. A checkpoint of ``opennerf replay`` holds its held-out views: every
query's relevancy heat map and overlay is then rendered on each of them exactly as replay renders them
(``images/<query>_viewNNNN_relevancy.png`` / ``_overlay.png``); an older checkpoint, or one of the node, gives one
relevancy image and overlay of the latest keyframe's view per query instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ros2_opennerf.cli import CliError


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="checkpoint.safetensors written by `opennerf replay` or the node's "
                   "~/save_checkpoint (an old checkpoint.pt is refused: regenerate it)")
    p.add_argument("--query", action="append", required=True, metavar="TEXT", help="a query (repeatable)")
    p.add_argument("--level", default="auto", choices=["auto", "object", "part", "background"])
    p.add_argument("--threshold", type=float, default=0.0, help="absolute relevancy threshold (<= 0: relative)")
    p.add_argument("--device", default="cpu", help="auto, cpu or cuda")
    p.add_argument("--out", default="runs/query", help="output directory")
    p.add_argument("--no-views", action="store_true",
                   help="skip volume-rendering the checkpoint's held-out views (a second or more per view on a CPU); "
                        "write the splatted latest view instead")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from opennerf_core.answers import answer_json
    from opennerf_core.engine import Engine
    from opennerf_core.evaluation import render_relevancy, write_query_result

    try:
        engine = Engine.load_checkpoint(args.checkpoint, config_overrides={"device": args.device})
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    views = [] if args.no_views else engine.extra_views
    answers = []
    for text in args.query:
        try:
            # With stored views the images come from volume rendering them below, not from the splatted view.
            result = engine.query(text, level=args.level, threshold=args.threshold, render_image=not views)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        answers.append((result, {k: str(v) for k, v in write_query_result(result, out).items()}))
    if views:
        texts = list(dict.fromkeys(result.text for result, _ in answers))
        iterator = views
        if not args.quiet:
            from tqdm.auto import tqdm

            iterator = tqdm(views, desc="rendering the checkpoint's held-out views", unit="view", file=sys.stderr,
                            dynamic_ncols=True)
        for view in iterator:
            written = render_relevancy(engine, view, texts, out, level=args.level)
            for result, files in answers:
                for kind, path in written[result.text][2].items():
                    files.setdefault(f"{kind}_views", []).append(str(path))
    for result, files in answers:
        print(json.dumps({**answer_json(result), "files": files}))
    return 0
