"""What ``opennerf replay BAG --eval`` does, with the held-out views scored at several training-time checkpoints.

Shared by ``bench_vs_nerfacto.py`` and ``bench_depthless.py``: frames are read from the bag with the project's bag
reader (every 8th held out, as replay does), the engine runs the 2D stage on the training frames and then trains
against a clock that counts training steps only (CPU seconds of this process by default: on a shared machine they
are about what the steps would take in wall time alone on one core; or wall seconds). At each checkpoint the clock
pauses while the held-out views are rendered and scored by ``opennerf_core.evaluation.evaluate`` (PSNR, SSIM, depth
AbsRel where the bag has depth, and the object queries' AUPRC / FPR95 when asked). Training on between checkpoints is
the same as one replay with the longer budget: evaluation reads the field and changes nothing in it.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opennerf_core.engine import Engine, EngineConfig  # noqa: E402
from opennerf_core.evaluation import default_queries, evaluate  # noqa: E402
from opennerf_core.types import Frame, SceneLabels  # noqa: E402
from ros2_opennerf.frames import BagFrameSource, TopicConfig  # noqa: E402

HOLDOUT_EVERY = 8
"""As ``opennerf replay``'s default ``--holdout-every``."""


def write_demo_bag(path: Path, frames: int = 72, size: tuple[int, int] = (200, 150), seed: int = 0,
                   depth: bool = True) -> Path:
    """The demo scene as ``opennerf make-scene PATH [--no-depth]`` writes it (kept when it already exists; written
    under another name and renamed, so two benches started at once do not read a half-written bag)."""
    from opennerf_core.scenes import SceneConfig, generate_frames
    from ros2_opennerf.bag_writer import write_scene_bag

    if not path.exists():
        config = SceneConfig(seed=seed, num_frames=frames, width=size[0], height=size[1])
        scene_frames, labels = generate_frames(config)
        partial = path.with_name(f"{path.stem}.{os.getpid()}.partial{path.suffix}")
        write_scene_bag(partial, scene_frames, labels, progress=False, depth=depth)
        os.replace(partial, path)
    return path


def read_bag(path: Path, use_depth: bool = True) -> tuple[list[Frame], list[Frame], SceneLabels]:
    """Training frames, held-out frames (index % 8 == 0) and labels, as replay reads them."""
    topics = TopicConfig(depth_topic=TopicConfig.depth_topic if use_depth else None)
    source = BagFrameSource(path, topics)
    frames = list(source)
    train = [f for f in frames if f.index % HOLDOUT_EVERY != 0]
    held = [f for f in frames if f.index % HOLDOUT_EVERY == 0]
    return train, held, source.labels


def train_and_score(
    train: list[Frame],
    held: list[Frame],
    labels: SceneLabels,
    budgets_s: list[float],
    seed: int = 0,
    queries: bool = True,
    log=print,
    tag: str = "",
    clock: str = "cpu",
) -> list[dict]:
    """Train one engine and score the held-out views after each training-time budget (seconds, increasing) on
    ``clock`` ("cpu": this process's CPU seconds in the training steps; "wall": their wall seconds).

    Returns one dict per budget: ``train_s`` (the training clock), ``train_cpu_s`` and ``train_wall_s`` (both),
    ``steps``, ``wall_s`` (since the engine was made: the 2D stage and the evaluations before it included),
    ``views`` (evaluation's ``{"psnr", "ssim", ...}`` without ``per_view``), ``per_view`` and, with ``queries``,
    ``mean`` (AUPRC / FPR95 / AUROC over the default queries: the objects' paraphrases). Frames without depth are
    triangulated first, as replay does (``triangulate_s``, not counted in the training clock)."""
    if clock not in ("cpu", "wall"):
        raise ValueError(f"clock {clock!r}: expected 'cpu' or 'wall'")
    started = time.perf_counter()
    engine = Engine(EngineConfig(seed=seed))
    engine.set_labels(labels)
    for frame in train:
        engine.add_keyframe(frame)
    stage2d_s = time.perf_counter() - started
    log(f"{tag}2D stage: {len(train)} keyframes in {stage2d_s:.1f} s")
    triangulate_s = 0.0
    if any(f.depth is None for f in train):  # as replay does: sparse geometry from the images themselves
        t = time.perf_counter()
        got = engine.triangulate_keyframes(progress=False, window=0)
        triangulate_s = time.perf_counter() - t
        log(f"{tag}triangulated {engine.triangulated_points} points for {got} keyframes in {triangulate_s:.1f} s")
    specs = default_queries(labels) if queries else []
    cpu_s = wall_s = 0.0
    points = []
    for budget in sorted(budgets_s):
        while (cpu_s if clock == "cpu" else wall_s) < budget:
            c, t = time.process_time(), time.perf_counter()
            engine.train_step()
            cpu_s += time.process_time() - c
            wall_s += time.perf_counter() - t
        t = time.perf_counter()
        ev = evaluate(engine, held, specs, labels)
        eval_s = time.perf_counter() - t
        views = {k: v for k, v in ev.views.items() if k != "per_view"}
        point = {"budget_s": budget, "clock": clock, "train_s": round(cpu_s if clock == "cpu" else wall_s, 2),
                 "train_cpu_s": round(cpu_s, 2), "train_wall_s": round(wall_s, 2), "steps": engine.step_count,
                 "wall_s": round(time.perf_counter() - started, 1), "stage2d_s": round(stage2d_s, 1),
                 "triangulate_s": round(triangulate_s, 1),
                 "eval_s": round(eval_s, 1), "views": views, "per_view": ev.views.get("per_view", [])}
        if queries:
            point["mean"] = ev.mean
        points.append(point)
        extra = (f", AUPRC {ev.mean['auprc'] * 100:.1f}, FPR95 {ev.mean['fpr95'] * 100:.1f}" if queries else "")
        log(f"{tag}{budget:g} {clock} s ({wall_s:.0f} wall s): {engine.step_count} steps, "
            f"PSNR {views.get('psnr', float('nan')):.2f}, "
            f"SSIM {views.get('ssim', float('nan')):.3f}{extra} (eval {eval_s:.1f} s)")
    return points
