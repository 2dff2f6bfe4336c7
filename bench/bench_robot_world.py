"""The robot's world: a map that grows (the explore scene: a table, a 4.5 m walk, a desk with other objects) and
answers that can say "not here".

    python bench/bench_robot_world.py explore                 # explore scene, with and without depth, and found
    python bench/bench_robot_world.py found                   # the demo scene: present vs absent queries
    python bench/bench_robot_world.py explore --steps 100 --frames 40                 # smoke run

``explore`` trains on 7 of every 8 frames (as ``opennerf replay`` does) and prints held-out AUPRC per object, with the
means of the first table's objects and of the desk's (which enter the view only in the second half of the path),
the map's memory, and the found decisions below. ``found`` (the demo scene; ``explore`` does the same) asks every
object label, every object's second name (a paraphrase stored in the scene's labels, never used by the simulator)
and its short description, and 20 everyday objects that are in neither scene (ABSENT below, fixed before any
measurement), and prints how many are found.

The simulated backend stands in for SAM and CLIP: its image embeddings are the labels' text embeddings blurred by
simulated failures, so these numbers are an upper bound of what real models give on the same scenes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opennerf_core.engine import Engine, EngineConfig  # noqa: E402
from opennerf_core.evaluation import default_queries, evaluate  # noqa: E402
from opennerf_core.scene.desk import SECOND_TABLE  # noqa: E402
from opennerf_core.scenes import SceneConfig, generate_frames  # noqa: E402

ABSENT = (
    "toothbrush", "umbrella", "scissors", "remote control", "pillow", "wristwatch", "headphones", "guitar", "bicycle",
    "frying pan", "stapler", "hair dryer", "sunglasses", "wallet", "candle", "toaster", "telephone", "backpack",
    "vacuum cleaner", "coat hanger",
)
"""20 everyday objects in neither generated scene (nor a name of one of their objects)."""

HOLDOUT_EVERY = 8


def train_engine(layout: str, depth: bool, steps: int, frames: int, seed: int,
                 centering: bool = True, checkpoint: Path | None = None) -> tuple[Engine, list, list, object, dict]:
    """Render the scene, train an engine on 7 of every 8 frames (or load it from ``checkpoint`` when that file
    exists; save it there after training otherwise); (engine, held-out frames, all rendered frames (whose ground
    truth ``object_hit`` reads), labels, timings)."""
    if frames <= 0:  # what `opennerf make-scene --layout LAYOUT` writes: 120 frames for explore, 72 for the table
        frames = 120 if layout == "explore" else 72
    config = SceneConfig(layout=layout, seed=0, num_frames=frames)
    rendered, labels = generate_frames(config)
    rendered = list(rendered)
    if not depth:
        rendered = [dataclasses.replace(f, depth=None) for f in rendered]
    train = [f for i, f in enumerate(rendered) if i % HOLDOUT_EVERY]
    held = [f for i, f in enumerate(rendered) if i % HOLDOUT_EVERY == 0]
    if checkpoint is not None and checkpoint.exists():
        engine = Engine.load_checkpoint(str(checkpoint))
        engine.set_labels(labels)
        print(f"loaded {checkpoint} (step {engine.step_count}; --steps, --seed and --no-centering are the saved run's)")
        return engine, held, rendered, labels, {"2d_s": 0.0, "triangulate_s": 0.0, "train_s": 0.0}
    config = EngineConfig(seed=seed)
    config.knowledge = dataclasses.replace(config.knowledge, center_embeddings=centering)
    engine = Engine(config)
    engine.set_labels(labels)
    t0 = time.monotonic()
    for f in train:
        engine.add_keyframe(f)
    t_2d = time.monotonic() - t0
    t0 = time.monotonic()
    if not depth:
        engine.triangulate_keyframes(window=0)
    t_tri = time.monotonic() - t0
    t0 = time.monotonic()
    engine.train(steps)
    engine.finish_cloud()
    timings = {"2d_s": t_2d, "triangulate_s": t_tri, "train_s": time.monotonic() - t0}
    if checkpoint is not None:
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
        engine.save_checkpoint(str(checkpoint))
    return engine, held, rendered, labels, timings


def checkpoint_path(args, name: str) -> Path | None:
    return Path(args.checkpoints) / f"{name}.safetensors" if args.checkpoints else None


def run_explore(args) -> dict:
    results = {}
    for depth in {"both": (True, False), "with": (True,), "without": (False,)}[args.depth]:
        engine, held, rendered, labels, timings = train_engine("explore", depth, args.steps, args.frames, args.seed,
                                                     not args.no_centering,
                                                     checkpoint_path(args, f"explore_{'with' if depth else 'without'}"))
        rooms = {gid for gid, name in labels.objects.items() if name in ("floor", "wall", "ceiling")}
        queries = [q for q in default_queries(labels, parts=False) if not set(q.gt_ids) & rooms]
        ev = evaluate(engine, held, queries, labels)
        desk = {q.text: labels.objects[q.gt_ids[0]] in SECOND_TABLE for q in queries}
        kind = {q.text: q.kind for q in queries}
        per = {q: float(v["auprc"]) for q, v in ev.per_query.items() if np.isfinite(v.get("auprc", np.nan))}

        means = {}
        for on_desk, of in ((False, "paraphrase"), (True, "paraphrase"), (False, "label"), (True, "label")):
            vals = [v for q, v in per.items() if desk[q] == on_desk and kind[q] == of]
            means[on_desk, of] = float(np.mean(vals)) if vals else float("nan")
        results["with depth" if depth else "without depth"] = {
            "per_query_auprc": per,
            # The headline: the objects' paraphrases (the scene's aliases); the labels' means apart.
            "first_table_mean": means[False, "paraphrase"], "second_table_mean": means[True, "paraphrase"],
            "first_table_labels_mean": means[False, "label"], "second_table_labels_mean": means[True, "label"],
            "blocks": engine.model.blocks.num_blocks, "map_mb": engine.model.map_bytes() / 2**20,
            "map_bound": engine.model.aabb.tolist(), "views": getattr(ev, "views", None), **timings,
        }
        print(f"\n== explore, {'with' if depth else 'without'} depth: {args.steps} steps ==")
        for q, v in sorted(per.items(), key=lambda kv: (desk[kv[0]], kind[kv[0]], kv[0])):
            print(f"  {'desk ' if desk[q] else 'table'}  {kind[q]:10s} {q:42s} AUPRC {100 * v:5.1f}")
        r = results["with depth" if depth else "without depth"]
        r["found"] = print_found("explore", engine, labels, args.steps, rendered)
        print(f"  paraphrases: first table mean {100 * r['first_table_mean']:.1f}, desk mean "
              f"{100 * r['second_table_mean']:.1f}; labels: {100 * r['first_table_labels_mean']:.1f} / "
              f"{100 * r['second_table_labels_mean']:.1f}; "
              f"map {r['blocks']} blocks, {r['map_mb']:.0f} MB; 2D {timings['2d_s']:.0f} s, "
              f"triangulation {timings['triangulate_s']:.0f} s, training {timings['train_s']:.0f} s")
    return results


def found_table(engine: Engine, labels) -> dict:
    aliases = getattr(labels, "aliases", {}) or {}
    rows = {"label": [], "second name": [], "description": [], "absent": []}
    for gid, name in sorted(labels.objects.items()):
        if name in ("floor", "wall", "ceiling"):
            continue
        rows["label"].append((name, engine.query(name, render_image=False)))
        alt = aliases.get(gid, ())
        if len(alt) > 0:
            rows["second name"].append((alt[0], engine.query(alt[0], render_image=False)))
        if len(alt) > 1:
            rows["description"].append((alt[1], engine.query(alt[1], render_image=False)))
    for text in ABSENT:
        rows["absent"].append((text, engine.query(text, render_image=False)))
    return rows


def object_hit(frames: list, labels, points: np.ndarray, max_points: int = 2000) -> str:
    """Which ground-truth object an answer's points lie on: each point is projected into every rendered frame
    that sees it (in front, inside, and within 5 % of the keyframe's depth where it has depth) and takes the
    ground-truth id there; the most frequent label over all points and views ("?" when no keyframe sees them)."""
    from opennerf_core.surface import project_to_pixels

    if len(points) == 0:
        return "-"
    pts = points[:: max(1, len(points) // max_points)]
    hits = []
    for f in frames:
        if f.gt_objects is None:
            continue
        h, w = f.gt_objects.shape
        u, v, z, front = project_to_pixels(pts, f.K, f.pose_c2w)
        ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        u, v, z = u[ok], v[ok], z[ok]
        if f.depth is not None:
            seen = np.abs(f.depth[v, u] - z) <= 0.05 * z
            u, v = u[seen], v[seen]
        hits.append(f.gt_objects[v, u])
    ids, counts = np.unique(np.concatenate(hits) if hits else np.zeros(0, int), return_counts=True)
    if ids.size == 0:
        return "?"
    gid = int(ids[np.argmax(counts)])
    return labels.objects.get(gid, "background" if gid == 0 else f"id {gid}")


def print_found(name: str, engine: Engine, labels, steps: int, frames: list) -> dict:
    rows = found_table(engine, labels)
    print(f"\n== found decisions, {name} scene ({steps} steps) ==")
    summary = {}
    for kind, answers in rows.items():
        hits = sum(r.found for _, r in answers) if kind != "absent" else sum(not r.found for _, r in answers)
        summary[kind] = {"right": hits, "of": len(answers),
                         "answers": {t: {"found": bool(r.found), "score": round(float(r.score), 4),
                                         "on": object_hit(frames, labels, r.points)}
                                     for t, r in answers}}
        verb = "not found" if kind == "absent" else "found"
        print(f"  {kind:12s} {hits:2d} / {len(answers):2d} {verb}")
        for t, r in answers:
            if (kind == "absent") == bool(r.found):
                on = summary[kind]["answers"][t]["on"]
                print(f"      wrong: {t!r} found={r.found} score={r.score:.3f}" + (f" (on {on})" if r.found else ""))
    present = [summary[k] for k in ("label", "second name")]
    rate = sum(p["right"] for p in present) / max(1, sum(p["of"] for p in present))
    print(f"  labels and second names found: {100 * rate:.0f} %; absent answered not found: "
          f"{summary['absent']['right']} / {summary['absent']['of']}")
    return summary


def run_found(args) -> dict:
    engine, _, rendered, labels, _ = train_engine("table", True, args.steps, args.frames, args.seed,
                                                  not args.no_centering, checkpoint_path(args, "table"))
    return {"table": print_found("demo (table)", engine, labels, args.steps, rendered)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=("explore", "found"))
    p.add_argument("--steps", type=int, default=600, help="training steps (replay's default: 600)")
    p.add_argument("--frames", type=int, default=0,
                   help="frames of each scene (0: make-scene's default, 120 for explore and 72 for the table)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--depth", choices=("both", "with", "without"), default="both",
                   help="explore: the runs with and/or without the scene's depth")
    p.add_argument("--no-centering", action="store_true",
                   help="fuse and distil the raw embeddings (KnowledgeConfig.center_embeddings off)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--checkpoints", default="", metavar="DIR",
                   help="save each trained engine here (explore_with.safetensors, explore_without..., table...); a "
                   "later run with the same DIR loads them instead of training (to re-score the same fields)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    results = run_explore(args) if args.what == "explore" else run_found(args)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
