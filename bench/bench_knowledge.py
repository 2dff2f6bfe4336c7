"""What distillation starts from: held-out AUPRC of the 2D knowledge itself, with no field.

Runs the 2D stage on the demo scene's training frames (7 of 8), then on each held-out frame, and scores relevancy
images made straight from what the field would be distilled from: at the object and part levels the fused table's
row under each pixel (its per-pixel feature where no mask is), at the background level the per-pixel features,
with the paper's level rule (``query.choose_level``, N = 100 pixels). A held-out frame's own masks join the fused
table (as a keyframe's would). Compare it with `bench_seeds.py`'s rendered numbers: the field can beat it (one 3D
embedding per place must agree with every view, which averages the views' disagreements once more), and where it
does not, better numbers must come from the 2D stage rather than from training.

    python bench/bench_knowledge.py [--seeds 0,1,2] [--layout explore] [--no-depth [--no-gt-depth]] [--no-integration]
        [--no-centering] [--backend-option KEY=JSON ...]

(~40 s per seed on 2 cores.) ``--backend-option`` sets a simulated-backend knob (docs/SIMULATOR.md), e.g.
``--backend-option modality_gap_cosine=0``; ``--part-level part`` scores part queries at the part level always (what the
part knowledge holds, without the level rule).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opennerf_core.engine import Engine, EngineConfig  # noqa: E402
from opennerf_core.evaluation import default_queries, gt_mask  # noqa: E402
from opennerf_core.imaging import resize_image  # noqa: E402
from opennerf_core.knowledge import KeyframeKnowledge, prepare_keyframe  # noqa: E402
from opennerf_core.metrics import segmentation_metrics  # noqa: E402
from opennerf_core.query import choose_level  # noqa: E402
from opennerf_core.scene.desk import SECOND_TABLE  # noqa: E402
from opennerf_core.scenes import SceneConfig, generate_frames  # noqa: E402
from ros2_opennerf.cli import CliError  # noqa: E402
from ros2_opennerf.commands.replay import _backend_options  # noqa: E402

HOLDOUT_EVERY = 8
KINDS = ("paraphrase", "label", "part")
FRAMES = {"table": 72, "explore": 120}
"""what `opennerf make-scene --layout LAYOUT` writes"""


def knowledge_relevancy(knowledge: KeyframeKnowledge, tables: dict[str, np.ndarray], background_center,
                        text: np.ndarray, height: int, width: int) -> dict[str, np.ndarray]:
    """level -> [H, W] relevancy of ``text`` from a keyframe's knowledge, as the field's targets define it."""
    cells = knowledge.background.astype(np.float64)
    if background_center is not None:  # the field is distilled from the centred per-pixel features
        cells = cells - background_center
        cells /= np.maximum(np.linalg.norm(cells, axis=-1, keepdims=True), 1e-12)
    bg = (cells @ text).astype(np.float32)
    if bg.shape != (height, width):
        bg = resize_image(bg, width, height, "linear")
    out = {lv: np.where(knowledge.rows[lv] > 0, tables[lv][knowledge.rows[lv]] @ text, bg)
           for lv in tables if lv in knowledge.rows}
    out["background"] = bg
    return out


def run(seed: int, integration: bool, centering: bool, options: dict, part_level: str = "auto",
        size: tuple[int, int] = (200, 150), layout: str = "table", depth: bool = True, gt_depth: bool = True) -> dict:
    frames, labels = generate_frames(SceneConfig(layout=layout, seed=0, num_frames=FRAMES[layout], width=size[0],
                                                 height=size[1]))
    frames = [f if depth else dataclasses.replace(f, depth=None) for f in frames]
    if not gt_depth:
        frames = [dataclasses.replace(f, gt_depth=None) for f in frames]
    config = EngineConfig(seed=seed, backend_options=dict(options))
    config.knowledge = dataclasses.replace(config.knowledge, integration=integration, center_embeddings=centering)
    engine = Engine(config)
    engine.set_labels(labels)
    for i, f in enumerate(frames):
        if i % HOLDOUT_EVERY:
            engine.add_keyframe(f)
    held = [prepare_keyframe(f, engine.backend, engine.kb, config.knowledge_max_width, config.train_max_width)
            for i, f in enumerate(frames) if i % HOLDOUT_EVERY == 0]
    dim = engine.backend.embedding_dim
    tables = {lv: engine.kb.dense_table(lv, dim) for lv in ("object", "part") if lv in config.knowledge.levels}
    center = engine.kb.background_center()
    per_query = {}
    for q in default_queries(labels):
        t = engine.text_embedding(q.text).astype(np.float64)
        scores, truth = [], []
        for frame, knowledge in held:
            rels = knowledge_relevancy(knowledge, tables, center, t, frame.height, frame.width)
            mask = gt_mask(frame, q.gt_ids)
            if mask is not None:
                level = choose_level(rels, config.query.part_min_pixels)
                if q.kind == "part" and part_level == "part":
                    level = "part"
                scores.append(rels[level].ravel())
                truth.append(mask.ravel())
        y = np.concatenate(truth) if truth else np.zeros(0, bool)
        if y.any():
            gid = q.gt_ids[0]
            owner = labels.objects.get(gid) or labels.objects.get(labels.parts.get(gid, ("", 0))[1], "")
            per_query[q.text] = {"kind": q.kind, "desk": owner in SECOND_TABLE,
                                 **segmentation_metrics(np.concatenate(scores), y)}
    means = {k: float(np.mean([v["auprc"] for v in per_query.values() if v["kind"] == k])) for k in KINDS}
    if layout == "explore":  # the first table's objects and the desk's apart, as bench_robot_world.py reports them
        for k in ("paraphrase", "label"):
            for desk, name in ((False, "first table"), (True, "desk")):
                means[f"{name} {k}"] = float(np.mean([v["auprc"] for v in per_query.values()
                                                      if v["kind"] == k and v["desk"] == desk]))
    return {"seed": seed, "means": means, "queries": per_query}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0", help="comma-separated seeds of the simulator")
    ap.add_argument("--no-integration", action="store_true")
    ap.add_argument("--no-centering", action="store_true")
    ap.add_argument("--backend-option", action="append", default=[], metavar="KEY=JSON")
    ap.add_argument("--part-level", choices=("auto", "part"), default="auto",
                    help="part queries at the paper's automatic level (default) or always at the part level")
    ap.add_argument("--size", default="200x150", help="the demo scene rendered at WIDTHxHEIGHT (default 200x150, "
                    "the demo's; the 2D stage runs at up to knowledge_max_width 640)")
    ap.add_argument("--layout", choices=tuple(FRAMES), default="table",
                    help="the demo's table (default) or the explore scene (its first table and desk apart)")
    ap.add_argument("--no-depth", action="store_true", help="the frames without their depth (visibility then "
                    "counts only the image border)")
    ap.add_argument("--no-gt-depth", action="store_true", help="with --no-depth: the simulator without the scene's "
                    "3D too (no viewing-angle or occlusion effects), as bags without depth were simulated before "
                    "/opennerf/gt/depth")
    ap.add_argument("--per-query", action="store_true", help="print every query's AUPRC")
    ap.add_argument("--out", default=None, help="also write the results as JSON here")
    args = ap.parse_args()
    try:
        options = _backend_options(args.backend_option)  # replay's KEY=JSON parser
    except CliError as exc:
        raise SystemExit(str(exc)) from None
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        if len(size) != 2 or min(size) < 16:
            raise ValueError
    except ValueError:
        raise SystemExit(f"--size {args.size}: expected WIDTHxHEIGHT, each at least 16") from None
    results = [run(int(s), not args.no_integration, not args.no_centering, options, args.part_level, size,
                   args.layout, not args.no_depth, not args.no_gt_depth) for s in args.seeds.split(",")]
    mode = (f"{args.layout} scene {'without' if args.no_depth else 'with'} depth, "
            + ("the simulator without the scene's 3D, " if args.no_gt_depth else "")
            + f"{'without' if args.no_integration else 'with'} integration, "
            f"{'raw' if args.no_centering else 'centred'} embeddings, part queries at the {args.part_level} level, "
            f"views {size[0]}x{size[1]}"
            + (f", {options}" if options else ""))
    print(f"\n2D knowledge on held-out views (no field), {mode}: AUPRC %, mean +- std over seeds {args.seeds}")
    print("| kind | AUPRC |\n|---|---|")
    for kind in results[0]["means"]:
        values = [100 * r["means"][kind] for r in results]
        std = np.std(values, ddof=1) if len(values) > 1 else 0.0
        print(f"| {kind} | {np.mean(values):.1f} +- {std:.1f} |")
    if args.per_query:
        for text, entry in results[0]["queries"].items():
            print(f"  {'desk ' if entry['desk'] else 'table'} {entry['kind']:10s} {100 * entry['auprc']:5.1f}  {text}")
    if args.out:
        Path(args.out).write_text(json.dumps({"mode": mode, "results": results}, indent=1))


if __name__ == "__main__":
    main()
