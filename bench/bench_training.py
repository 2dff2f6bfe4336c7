"""Training throughput and held-out quality against training time, on the demo scene, with and without integration.

    python bench/bench_training.py                       # checkpoints at 1, 2 and 5 minutes, both modes (~17 min)
    python bench/bench_training.py --quick               # smoke run: 24 frames, checkpoints at 0.1 and 0.2 minutes
    python bench/bench_training.py --minutes 1,3 --modes integration --threads 2 --out runs/bench_training.json

For each mode the engine runs the 2D stage on the training frames (every 8th frame is held out, as `opennerf replay`
does), then trains against a wall clock that counts training steps only: at each checkpoint the clock pauses while
the held-out views are rendered and scored (AUPRC / FPR95 / AUROC, mean over the object queries, as replay's
``--eval``). A step's cost is reported as rays per step, samples per ray (the sampling config's uniform + surface
samples, all of which read density) and the samples that were shaded (colour and embedding are only evaluated where
a sample's weight exceeds ``min_weight``), with the median seconds per step.

The machine should be quiet: other processes on the cores move every number here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opennerf_core.engine import Engine, EngineConfig  # noqa: E402
from opennerf_core.evaluation import default_queries, evaluate  # noqa: E402
from opennerf_core.knowledge import KnowledgeConfig  # noqa: E402
from opennerf_core.scenes import SceneConfig, generate_frames  # noqa: E402
from opennerf_core.types import Frame, SceneLabels  # noqa: E402

MODES = {"integration": True, "no-integration": False}
HOLDOUT_EVERY = 8


@dataclass
class ShadeCounter:
    """Counts the samples the field shades (colour) during training steps, by wrapping ``model.color`` on the
    instance: the renderer calls it once per batch with exactly the live samples, so the count costs nothing."""

    active: bool = False
    samples: int = 0
    rays: int = 0

    def install(self, engine: Engine) -> None:
        model = engine.ensure_field()
        original = model.color

        def counting_color(points, directions):
            if self.active:
                self.samples += int(points.shape[0])
            return original(points, directions)

        model.color = counting_color  # an instance attribute shadows the method; nothing else changes


@dataclass
class ModeResult:
    mode: str
    integration: bool
    keyframes: int = 0
    stage2d_s: float = 0.0
    backend_load_s: float = 0.0
    steps: int = 0
    step_times: list[float] = field(default_factory=list)
    shaded_samples: int = 0
    shaded_rays: int = 0
    checkpoints: list[dict] = field(default_factory=list)


def finite_or_none(value):
    """JSON has no NaN: metrics that could not be computed (no positive pixel) are written as null."""
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_none(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def parse_minutes(text: str) -> list[float]:
    try:
        values = sorted({float(s) for s in text.split(",") if s.strip()})
    except ValueError:
        raise SystemExit(f"--minutes {text!r}: expected comma-separated numbers such as 1,2,5") from None
    if not values or values[0] <= 0:
        raise SystemExit(f"--minutes {text!r}: expected positive minutes")
    return values


def parse_modes(text: str) -> list[str]:
    modes = [s.strip() for s in text.split(",") if s.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise SystemExit(f"--modes {text!r}: expected a comma-separated subset of {', '.join(MODES)}")
    return modes


def split_frames(frames: list[Frame]) -> tuple[list[Frame], list[Frame]]:
    """Training frames and held-out frames (index % 8 == 0), as replay splits a bag."""
    train = [f for f in frames if f.index % HOLDOUT_EVERY != 0]
    held = [f for f in frames if f.index % HOLDOUT_EVERY == 0]
    return train, held


def run_mode(
    mode: str, train: list[Frame], held: list[Frame], labels: SceneLabels, minutes: list[float], args, console
) -> ModeResult:
    config = EngineConfig(device=args.device, seed=args.seed, knowledge=KnowledgeConfig(integration=MODES[mode]))
    engine = Engine(config)
    engine.set_labels(labels)
    res = ModeResult(mode, MODES[mode], keyframes=len(train))
    # Load the backend's language model first: keyframes/s is the 2D stage's steady rate, not a model load.
    t0 = time.perf_counter()
    engine.text_embedding(next(iter(labels.objects.values()), "object"))
    res.backend_load_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for frame in train:
        engine.add_keyframe(frame)
    res.stage2d_s = time.perf_counter() - t0
    console.log(f"[{mode}] 2D stage: {len(train)} keyframes in {res.stage2d_s:.1f} s "
                f"({len(train) / res.stage2d_s:.1f} keyframes/s)")

    counter = ShadeCounter()
    counter.install(engine)
    queries = default_queries(labels)
    rays_per_step = config.trainer.rays_per_step
    train_clock = 0.0
    for minute in minutes:
        target = minute * 60.0
        while train_clock < target:
            counter.active = True
            t = time.perf_counter()
            losses = engine.train_step()
            dt = time.perf_counter() - t
            counter.active = False
            counter.rays += rays_per_step
            train_clock += dt
            res.step_times.append(dt)
        # The clock is paused: evaluation time is not training time.
        t = time.perf_counter()
        ev = evaluate(engine, held, queries, labels)
        eval_s = time.perf_counter() - t
        point = {"minutes": minute, "train_s": round(train_clock, 2), "steps": engine.step_count,
                 "psnr": round(losses.get("psnr", float("nan")), 2), "eval_s": round(eval_s, 1), **ev.mean,
                 "queries": {q: {k: v for k, v in m.items() if k in ("auprc", "fpr95", "auroc", "level")}
                             for q, m in ev.per_query.items()}}
        res.checkpoints.append(point)
        console.log(f"[{mode}] {minute:g} min: {engine.step_count} steps, AUPRC {ev.mean['auprc']:.3f}, "
                    f"FPR95 {ev.mean['fpr95']:.3f}, AUROC {ev.mean['auroc']:.3f} (eval {eval_s:.1f} s)")
    res.steps = engine.step_count
    res.shaded_samples, res.shaded_rays = counter.samples, counter.rays
    return res


def step_summary(res: ModeResult, config: EngineConfig) -> dict:
    sampling = config.trainer.sampling
    rays = config.trainer.rays_per_step
    samples_per_ray = sampling.num_uniform + sampling.num_surface
    # The first step also builds the field and seeds density from depth: the median ignores it.
    p50 = float(np.median(res.step_times)) if res.step_times else float("nan")
    shaded = res.shaded_samples / res.shaded_rays if res.shaded_rays else float("nan")
    return {
        "rays_per_step": rays,
        "samples_per_ray": samples_per_ray,
        "shaded_samples_per_ray": round(shaded, 2),
        "s_per_step_p50": p50,
        "first_step_s": res.step_times[0] if res.step_times else float("nan"),
        "rays_per_s": rays / p50,
        "samples_per_s": rays * samples_per_ray / p50,
        "shaded_samples_per_s": rays * shaded / p50,
        "keyframes_per_s": res.keyframes / res.stage2d_s if res.stage2d_s else float("nan"),
    }


def print_report(console, results: list[ModeResult], steps: dict[str, dict], machine: dict) -> None:
    from rich.table import Table

    console.print(f"machine: {machine['cpu_count']} CPUs, torch {machine['torch']} with {machine['torch_threads']} "
                  f"threads, device {machine['device']}; load average {machine['load_avg_start']:.2f} at the start, "
                  f"{machine['load_avg_end']:.2f} at the end; {machine['train_frames']} training and "
                  f"{machine['held_out']} held-out frames of {machine['size']}")
    console.print("samples/ray: density samples (uniform + surface); shaded/ray: the mean of those that were shaded "
                  "(colour and embedding, weight > min_weight) during training")
    t1 = Table(title="training step")
    for col in ("mode", "rays/step", "samples/ray", "shaded/ray", "s/step p50", "rays/s", "samples/s",
                "2D keyframes/s"):
        t1.add_column(col, justify="left" if col == "mode" else "right")
    for r in results:
        s = steps[r.mode]
        t1.add_row(r.mode, f"{s['rays_per_step']}", f"{s['samples_per_ray']}", f"{s['shaded_samples_per_ray']:.1f}",
                   f"{s['s_per_step_p50']:.3f}", f"{s['rays_per_s']:,.0f}", f"{s['samples_per_s']:,.0f}",
                   f"{s['keyframes_per_s']:.1f}")
    console.print(t1)
    t2 = Table(title="held-out quality vs training time")
    for col in ("mode", "minutes", "steps", "AUPRC", "FPR95", "AUROC"):
        t2.add_column(col, justify="left" if col == "mode" else "right")
    for r in results:
        for c in r.checkpoints:
            t2.add_row(r.mode, f"{c['minutes']:g}", f"{c['steps']}", f"{c['auprc']:.3f}", f"{c['fpr95']:.3f}",
                       f"{c['auroc']:.3f}")
    console.print(t2)
    by_mode = {r.mode: r for r in results}
    if "integration" in by_mode and "no-integration" in by_mode:
        diffs = [f"{100 * (a['auprc'] - b['auprc']):+.1f} AUPRC points at {a['minutes']:g} min"
                 for a, b in zip(by_mode["integration"].checkpoints, by_mode["no-integration"].checkpoints)]
        console.print(f"integration - no integration: {', '.join(diffs)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", default="1,2,5", help="training-time checkpoints in minutes (default 1,2,5)")
    ap.add_argument("--modes", default="integration,no-integration", help="comma-separated modes to run")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scene layout, sampling and the backend")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda")
    ap.add_argument("--out", default=None, help="write the results as JSON to this path")
    ap.add_argument("--quick", action="store_true", help="smoke run: 24 frames, checkpoints at 0.1 and 0.2 minutes")
    args = ap.parse_args()

    from rich.console import Console

    # Piped output (a log file) would otherwise wrap the tables at 80 columns.
    console = Console(width=None if sys.stdout.isatty() else 120)
    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit(f"--threads {args.threads}: expected at least 1")
        torch.set_num_threads(args.threads)
    minutes = parse_minutes("0.1,0.2" if args.quick and args.minutes == "1,2,5" else args.minutes)
    modes = parse_modes(args.modes)
    scene = SceneConfig(seed=args.seed, num_frames=24) if args.quick else SceneConfig(seed=args.seed)

    load_start = os.getloadavg()[0]
    t = time.perf_counter()
    frames_iter, labels = generate_frames(scene)
    frames = list(frames_iter)
    train, held = split_frames(frames)
    console.log(f"rendered {len(frames)} frames of {scene.width}x{scene.height} in {time.perf_counter() - t:.1f} s; "
                f"{len(train)} train, {len(held)} held out; {len(default_queries(labels))} object queries")

    # The first engine in a process pays one-off costs (imports, first calls into the language model) that would
    # count against whichever mode runs first: pay them on a throwaway engine.
    t = time.perf_counter()
    warm = Engine(EngineConfig(device=args.device, seed=args.seed))
    warm.set_labels(labels)
    warm.add_keyframe(train[0])
    del warm
    console.log(f"warm-up (one keyframe on a throwaway engine): {time.perf_counter() - t:.1f} s")

    results = [run_mode(m, train, held, labels, minutes, args, console) for m in modes]
    config = EngineConfig(device=args.device)
    steps = {r.mode: step_summary(r, config) for r in results}
    machine = {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
               "device": str(Engine(config).device), "train_frames": len(train), "held_out": len(held),
               "size": f"{scene.width}x{scene.height}",
               "load_avg_start": load_start, "load_avg_end": os.getloadavg()[0]}
    print_report(console, results, steps, machine)

    if args.out:
        payload = {
            "machine": machine,
            "args": {"minutes": minutes, "modes": modes, "seed": args.seed, "quick": args.quick},
            "modes": {r.mode: {"integration": r.integration, "keyframes": r.keyframes,
                               "stage2d_s": round(r.stage2d_s, 2), "backend_load_s": round(r.backend_load_s, 2),
                               "steps": r.steps, "step": steps[r.mode],
                               "checkpoints": r.checkpoints} for r in results},
        }
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(finite_or_none(payload), indent=2, default=float) + "\n")
        console.print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
