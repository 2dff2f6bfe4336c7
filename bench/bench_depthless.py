"""The demo scene with and without its depth topic: held-out image quality and segmentation against training time.

    python bench/bench_depthless.py                          # 1, 2, 5 and 9 minutes, both bags (~35 min on 2 cores)
    python bench/bench_depthless.py --minutes 0.05,0.1 --frames 17 --size 64x48    # smoke run, about 2 minutes
    python bench/bench_depthless.py --modes without-depth --clock wall --out runs/depthless.json

Both bags are the demo scene as ``opennerf make-scene`` writes it (72 frames, 200x150), one with ``--no-depth``.
Each is replayed as ``opennerf replay BAG --eval`` does (``bench/timed_replay.py``: every 8th frame held out, the 2D
stage, then training), and after each training-time checkpoint the held-out views are scored: PSNR, SSIM, depth
AbsRel against the scene's true depth (the bag without depth is scored on the same held-out views read from the bag
with depth, so its rendered depth is measured too; held-out views are never trained on), and the mean over the
objects' paraphrases (the default queries, not the labels) of AUPRC and FPR95, as ``metrics.json``'s ``mean``. The
training clock is CPU seconds of the training steps by default (``--clock cpu``; one torch thread), which on a
shared machine is about what a quiet one would take in wall time.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from timed_replay import read_bag, train_and_score, write_demo_bag  # noqa: E402

from opennerf_core.outputs import write_json  # noqa: E402

MODES = ("with-depth", "without-depth")


def parse_minutes(text: str) -> list[float]:
    try:
        values = sorted({float(s) for s in text.split(",") if s.strip()})
    except ValueError:
        raise SystemExit(f"--minutes {text!r}: expected comma-separated numbers such as 1,2,5,9") from None
    if not values or values[0] <= 0:
        raise SystemExit(f"--minutes {text!r}: expected positive minutes")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", default="1,2,5,9", help="training-time checkpoints, minutes")
    parser.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {', '.join(MODES)}")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu", help="what a training minute counts")
    parser.add_argument("--frames", type=int, default=72, help="frames of the demo scene")
    parser.add_argument("--size", default="200x150", help="image size WIDTHxHEIGHT")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", default="runs/bench_depthless", help="where the two bags are written")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in MODES for m in modes):
        raise SystemExit(f"--modes {args.modes!r}: expected a comma-separated subset of {', '.join(MODES)}")
    minutes = parse_minutes(args.minutes)
    width, height = (int(v) for v in args.size.lower().split("x"))

    import torch

    torch.set_num_threads(args.threads)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    stem = f"{args.frames}_{width}x{height}_seed{args.seed}"
    bags = {"with-depth": write_demo_bag(work / f"scene_{stem}.mcap", args.frames, (width, height), args.seed),
            "without-depth": write_demo_bag(work / f"scene_nodepth_{stem}.mcap", args.frames, (width, height),
                                            args.seed, depth=False)}
    _, held_with_depth, _ = read_bag(bags["with-depth"])

    def log(text: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)

    load_start = os.getloadavg()[0]
    results = {}
    for mode in modes:
        train, held, labels = read_bag(bags[mode], use_depth=mode == "with-depth")
        if (mode == "without-depth") == any(f.depth is not None for f in train + held):
            raise SystemExit(f"{bags[mode]}: depth {'present' if mode == 'without-depth' else 'missing'}")
        if [f.index for f in held] != [f.index for f in held_with_depth]:
            raise SystemExit(f"{bags[mode]}: held-out frames differ from {bags['with-depth']}'s")
        # Held-out views are only scored, never trained on: the bag without depth is scored on the same views with
        # their true depth, so its depth error is measured too.
        points = train_and_score(train, held_with_depth, labels, [m * 60 for m in minutes], seed=args.seed, log=log,
                                 tag=f"[{mode}] ", clock=args.clock)
        results[mode] = points
    load_end = os.getloadavg()[0]

    print()
    print(f"demo scene {args.frames} frames {args.size}, every 8th held out; training clock: {args.clock} seconds, "
          f"{args.threads} torch thread(s); load average {load_start:.2f} at the start, {load_end:.2f} at the end")
    print(f"{'bag':14s} {'min':>5s} {'steps':>6s} {'wall s':>7s} {'PSNR':>6s} {'SSIM':>6s} {'AbsRel':>7s} "
          f"{'AUPRC':>6s} {'FPR95':>6s}")
    for mode, points in results.items():
        for p in points:
            v, m = p["views"], p["mean"]
            rel = f"{v['depth_abs_rel']:7.3f}" if "depth_abs_rel" in v else f"{'-':>7s}"
            print(f"{mode:14s} {p['budget_s'] / 60:5g} {p['steps']:6d} {p['train_wall_s']:7.0f} {v['psnr']:6.2f} "
                  f"{v['ssim']:6.3f} {rel} {m['auprc'] * 100:6.1f} {m['fpr95'] * 100:6.1f}")
    if args.out:
        write_json(args.out, {"minutes": minutes, "clock": args.clock, "threads": args.threads,
                              "load_avg": [load_start, load_end], "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
