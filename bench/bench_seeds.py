"""The demo over seeds: mean and standard deviation of every headline number, with and without integration.

    python bench/bench_seeds.py                              # 3 seeds, the demo's scene and steps (~30 min on 2 cores)
    python bench/bench_seeds.py --seeds 0,1 --iters 50 --frames 24 --size 96x72       # smoke run, a few minutes
    python bench/bench_seeds.py --no-depth                   # the demo scene written without its depth topic

The scene is rendered once (``opennerf make-scene``, scene seed 0: the same images for every run); each seed then
varies the simulated backend's draws (missing proposals, mask failures, recognition drift, tracker errors) and the
training's sampling and initialisation: ``opennerf replay BAG --eval --seed S``, with and without integration, as
``scripts/demo.sh`` runs it. The table gives, per mode, the mean +- standard deviation over the seeds (sample std,
n - 1) of the headline AUPRC (the objects' paraphrases, which are not the labels), its FPR95 and AUROC, the labels'
and the parts' AUPRC, and the integration gain; the better mode's value is bold in the Markdown table. A seed's
numbers come from its metrics.json (``--work``/seedS/{with,without}_integration/).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MODES = ("with_integration", "without_integration")
COLUMNS = (  # (name, metrics.json key, metric, lower is better)
    ("AUPRC", "mean", "auprc", False),
    ("FPR95", "mean", "fpr95", True),
    ("AUROC", "mean", "auroc", False),
    ("labels AUPRC", "mean_labels", "auprc", False),
    ("labels FPR95", "mean_labels", "fpr95", True),
    ("parts AUPRC", "mean_parts", "auprc", False),
)


def opennerf(*args: str, threads: int = 0) -> None:
    """Run ``opennerf ARGS`` in its own process; ``threads`` > 0 caps its torch/OpenMP threads (replays at once
    that each use every core were measured 2.7x slower per step than with one thread each on 2 cores)."""
    cmd = [sys.executable, "-c", "import sys; from ros2_opennerf.cli import main; sys.exit(main())", *args]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if threads > 0 and "OMP_NUM_THREADS" not in os.environ:
        env["OMP_NUM_THREADS"] = str(threads)
    subprocess.run(cmd, check=True, env=env)


def mean_std(values: list[float]) -> tuple[float, float]:
    values = [v for v in values if v == v]
    if not values:
        return float("nan"), float("nan")
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def summarise(metrics: dict[str, list[dict]]) -> dict:
    """mode -> column -> (mean, std) over the seeds, and the integration gain's (mean, std)."""
    out: dict = {}
    for mode, runs in metrics.items():
        out[mode] = {name: mean_std([r.get(key, {}).get(m, float("nan")) for r in runs])
                     for name, key, m, _low in COLUMNS}
    if all(m in metrics for m in MODES):
        gains = [a["mean"]["auprc"] - b["mean"]["auprc"] for a, b in zip(metrics[MODES[0]], metrics[MODES[1]])]
        out["gain"] = mean_std(gains)
    return out


def markdown(summary: dict, seeds: list[int]) -> str:
    def cell(mode: str, name: str, low: bool) -> str:
        m, s = summary[mode][name]
        if m != m:
            return "-"
        text = f"{100 * m:.1f} +- {100 * s:.1f}"
        others = [summary[o][name][0] for o in MODES if o != mode and o in summary]
        better = all(o != o or (m < o if low else m > o) for o in others)
        return f"**{text}**" if better and others else text

    lines = [f"| mean +- std over seeds {', '.join(map(str, seeds))} | " + " | ".join(c[0] for c in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for mode in MODES:
        if mode in summary:
            lines.append(f"| {mode.replace('_', ' ')} | "
                         + " | ".join(cell(mode, name, low) for name, _k, _m, low in COLUMNS) + " |")
    if "gain" in summary:
        m, s = summary["gain"]
        lines.append(f"\nintegration gain (AUPRC, paraphrases): {100 * m:+.1f} +- {100 * s:.1f} points")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated seeds of the simulator and training")
    ap.add_argument("--iters", type=int, default=300, help="training steps (the demo's ITERS, 300)")
    ap.add_argument("--frames", type=int, default=72)
    ap.add_argument("--size", default="200x150")
    ap.add_argument("--no-depth", action="store_true", help="write the scene without its depth topic")
    ap.add_argument("--no-stereo", action="store_true", help="replay with --no-stereo (triangulated depth only)")
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {', '.join(MODES)}")
    ap.add_argument("--work", default="runs/bench_seeds", help="scene and runs go here")
    ap.add_argument("--reuse", action="store_true", help="keep the metrics.json of runs already in --work")
    ap.add_argument("--jobs", type=int, default=1, help="replays at once (each is its own process; 2 on 2 cores "
                    "halves the wall time and slows each run)")
    ap.add_argument("--out", default=None, help="also write the summary as JSON here")
    args = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--seeds {args.seeds!r}: expected comma-separated integers such as 0,1,2") from None
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not seeds or any(m not in MODES for m in modes):
        raise SystemExit(f"--seeds/--modes: expected seeds and a subset of {', '.join(MODES)}")
    work = Path(args.work)
    bag = work / ("scene_nodepth.mcap" if args.no_depth else "scene.mcap")
    if not (args.reuse and bag.exists()):
        opennerf("make-scene", str(bag), "--seed", "0", "--frames", str(args.frames), "--size", args.size,
                 *(["--no-depth"] if args.no_depth else []))
    runs = [(seed, mode) for seed in seeds for mode in modes]

    def run_one(seed: int, mode: str) -> dict:
        out = work / f"seed{seed}{'_nodepth' if args.no_depth else ''}{'_nostereo' if args.no_stereo else ''}" / mode
        path = out / "metrics.json"
        if not (args.reuse and path.exists()):
            t = time.monotonic()
            opennerf("replay", str(bag), "--eval", "--quiet", "--iters", str(args.iters), "--seed", str(seed),
                     *(["--no-integration"] if mode == MODES[1] else []),
                     *(["--no-stereo"] if args.no_stereo else []), "--out", str(out),
                     threads=max(1, (os.cpu_count() or 1) // max(1, args.jobs)) if args.jobs > 1 else 0)
            wall[mode].append(time.monotonic() - t)
        m = json.loads(path.read_text())
        print(f"seed {seed}, {mode}: AUPRC {100 * m['mean']['auprc']:.1f} ({m.get('mean_of', 'label')}s), "
              f"FPR95 {100 * m['mean']['fpr95']:.1f}; labels {100 * m['mean_labels']['auprc']:.1f}; parts "
              f"{100 * m.get('mean_parts', {}).get('auprc', float('nan')):.1f}", flush=True)
        return m

    wall: dict[str, list[float]] = {m: [] for m in modes}
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:  # each run is its own process
        done = list(pool.map(lambda r: run_one(*r), runs))
    metrics: dict[str, list[dict]] = {m: [d for (_s, mode), d in zip(runs, done) if mode == m] for m in modes}
    summary = summarise(metrics)
    print(f"\nthe demo scene ({args.frames} frames, {args.size}, {'no depth' if args.no_depth else 'with depth'}), "
          f"{args.iters} steps, seeds {seeds}; percent")
    print(markdown(summary, seeds))
    for mode, times in wall.items():
        if times:
            print(f"{mode}: {statistics.fmean(times):.0f} s per run (wall, this machine's load and --jobs "
                  f"{args.jobs} included)")
    if args.out:
        Path(args.out).write_text(json.dumps({"seeds": seeds, "iters": args.iters, "no_depth": args.no_depth,
                                              "summary": summary, "metrics": metrics}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
