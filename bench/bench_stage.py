"""Per-keyframe cost of the whole onnx 2D stage at 640x480 (``Engine.add_keyframe``), by component, with peak memory.

    python bench/bench_stage.py                            # CLIP ViT-B-32 + MobileSAM + OWLv2, random weights
    python bench/bench_stage.py --sam vit_b --detector none  # SAM's point grid proposes instead of a detector
    python bench/bench_stage.py --models DIR               # an existing models directory (real weights)
    python bench/bench_stage.py --keyframes 5 --threads 2 --max-width 640,320 --out results.json

The backend is built as users build it (``make_backend("onnx", models_dir=DIR)``) and driven through
``Engine.add_keyframe`` on rendered demo-scene frames with depth (the geometric tracker warps masks with it). The
models are exported to a temporary directory in a child process, so torch's export memory stays out of the figures.
``--max-width`` sets ``EngineConfig.train_max_width``: 640 runs the stage on the full frame; the engine's default
320 downsizes the keyframe first (SAM, OWL and the dense tower resize to their fixed inputs anyway, so mostly the
numpy parts get cheaper). One warm-up keyframe (first runs, arena growth) precedes ``--keyframes`` timed ones.

Random weights cost the same time per model run as trained ones (same graphs, same sizes), but the number of
proposals depends on the weights, and every mask costs a crop, a CLIP run and tracker work: the counts are printed
with the times. ``--keep-all`` turns the proposers' score filters and NMS off, so that they return their caps (OWL:
50 boxes per level, the SAM grid: 100, after upscaling all of its 3 x 16 x 16 candidates): an upper bound of the
per-mask work (SAM decoder and upscaling, CLIP crops, tracker). Random OWL weights predict a handful of distinct
boxes, so the kept boxes repeat (same cost per mask); the greedy NMS then also loops over every candidate (about
0.25 s per level more than with a real threshold).

The breakdown wraps the backend's methods with timers (no library change): each row is exclusive time, nested rows
(``a > b``) are calls made inside ``a``; ``*.onnx`` rows are onnxruntime runs, the others numpy/PIL in Python.
Memory is the process's resident set: ``ru_maxrss`` (peak so far) and VmRSS (now); onnxruntime's arenas keep what
they grew to, so the resident set stays near the peak, which the first one or two keyframes set.

What a GPU changes: with ``onnxruntime-gpu`` every session picks ``CUDAExecutionProvider`` on its own (``providers``
in ``backend_options`` pins them) and ``EngineConfig.device`` "auto" puts the ray store on CUDA. Only the ``.onnx``
rows move: on a 2-core CPU they are over 90% of a keyframe with few masks (OWLv2's 960x960 image graph about 6 s,
SAM's encoder about 0.8 s for MobileSAM and 5-8 s for vit_b, the SAM grid's 256 decoder prompts about 12 s); on
one modern GPU each becomes tens of milliseconds. What stays on the CPU: SAM's prompt transforms and its mask
upscaling (a 256x256 -> 640x480 matrix product per box, in numpy), OWL's preprocessing (PIL resize to 960) and its
scoring and NMS, the masked CLIP crops (numpy cutting, PIL resize per crop), the geometric tracker (numpy warping of
the stored masks), the majority vote, fusion and the row maps; with a GPU these numpy rows set the keyframe rate,
and they scale with the number of masks and the image size (``--max-width 320`` cuts them by several times and
hardly changes the model runs, whose inputs are fixed).

``--threads`` goes to ``make_backend(..., intra_op_threads=N)``, which today reaches the CLIP sessions only (SAM's and
the detector's keep onnxruntime's default, one thread per core): the table lists each session's setting.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import resource
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PER_LEVEL = ("proposer", "masks", "CLIP crops", "tracker")
"""Components called once per level (the row names get ``[level]``)."""
SCENE_FRAMES = 24
"""The camera path is cut into this many frames (15 degrees apart, like the node's keyframes) and the first ones are
used, so the tracker sees overlapping views."""


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def export_all(out: Path, sam_variant: str, detector: str) -> None:
    """CLIP (``bench_models``'s exporter, ViT-B-32-quickgelu with pretrained=None) and SAM plus the detector
    (``bench_sam``'s), all random weights."""
    import bench_models
    import bench_sam

    bench_models.export_models(out)
    bench_sam.export_models(out, sam_variant, detector)


def export_in_child(out: Path, sam_variant: str, detector: str) -> float:
    """Run :func:`export_all` in a spawned process (the torch models and their export memory stay out
    of this one; the engine still imports torch); seconds."""
    t0 = time.perf_counter()
    child = multiprocessing.get_context("spawn").Process(target=export_all, args=(out, sam_variant, detector))
    child.start()
    child.join()
    if child.exitcode != 0:
        raise SystemExit(f"model export failed (exit code {child.exitcode})")
    return time.perf_counter() - t0


class ComponentTimers:
    """Exclusive wall time (and peak-RSS growth) of wrapped methods, nested calls subtracted from their callers."""

    def __init__(self) -> None:
        self.level: str | None = None
        self._stack: list[list] = []  # [row name, child seconds, child peak growth]
        self._wrapped: list[tuple] = []  # (object, attribute, its instance value or None)
        self.reset()

    def reset(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.peak_growth: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    def wrap(self, obj, attr: str, name: str, count_rows: bool = False) -> None:
        """Replace ``obj.attr`` (bound method or callable attribute) by a timed call on the instance."""
        original = getattr(obj, attr, None)
        if original is None:
            return
        timers = self

        def timed(*args, **kwargs):
            if name == "proposer" and len(args) > 1:
                timers.level = str(args[1])  # propose(frame, level): what follows belongs to this level
            label = f"{name}[{timers.level}]" if name in PER_LEVEL and timers.level else name
            row = f"{timers._stack[-1][0]} > {label}" if timers._stack else label
            timers.seconds[row] += 0.0  # the caller's row is listed before its children
            timers._stack.append([row, 0.0, 0.0])
            peak0, t0 = peak_rss_mib(), time.perf_counter()
            try:
                out = original(*args, **kwargs)
            finally:
                elapsed, grown = time.perf_counter() - t0, peak_rss_mib() - peak0
                _, child_s, child_grown = timers._stack.pop()
                timers.seconds[row] += elapsed - child_s
                timers.peak_growth[row] += grown - child_grown
                timers.calls[row] += 1
                if timers._stack:
                    timers._stack[-1][1] += elapsed
                    timers._stack[-1][2] += grown
            if count_rows:
                timers.counts[label] += len(out)
            return out

        self._wrapped.append((obj, attr, vars(obj).get(attr)))
        setattr(obj, attr, timed)

    def restore(self) -> None:
        """Undo every :meth:`wrap` (instance attributes back, class methods showing through again)."""
        for obj, attr, own in reversed(self._wrapped):
            if own is None:
                delattr(obj, attr)
            else:
                setattr(obj, attr, own)
        self._wrapped.clear()


def onnx_models(component) -> list:
    """The :class:`OnnxModel` objects a backend component holds (attributes of the instance)."""
    from opennerf_core.backends.onnx_runtime import OnnxModel

    return [v for v in vars(component).values() if isinstance(v, OnnxModel)]


def load_sessions(backend) -> dict[str, dict]:
    """Create every session now (otherwise the first keyframe does); per model file, providers and intra-op threads."""
    sessions = {}
    for component in (backend.proposer, backend.masks, backend.image_encoder, backend.text_encoder,
                      backend.pixel_features):
        if hasattr(component, "load"):
            component.load()
        for model in onnx_models(component):
            session = model.session
            threads = session.get_session_options().intra_op_num_threads
            sessions[model.path.name] = {"providers": session.get_providers(), "intra_op_threads": int(threads)}
    return sessions


def instrument(backend, engine, timers: ComponentTimers) -> None:
    """Wrap the components that ``Engine.add_keyframe`` calls, and the onnxruntime runs inside them."""
    timers.wrap(backend.proposer, "propose", "proposer", count_rows=True)
    timers.wrap(backend.masks, "segment", "masks")
    timers.wrap(backend.image_encoder, "encode_masks", "CLIP crops")
    timers.wrap(backend.image_encoder, "preprocess", "resize + normalise")
    timers.wrap(backend.tracker, "track", "tracker")
    timers.wrap(backend.pixel_features, "extract", "dense features")
    for component in (backend.proposer, backend.masks, backend.image_encoder, backend.pixel_features):
        for model in onnx_models(component):
            timers.wrap(model, "run", model.path.name)
    timers.wrap(engine.store, "add", "engine: ray store")
    timers.wrap(engine, "_add_to_cloud", "engine: surface cloud")


def keyframe_record(engine, frame, timers: ComponentTimers, levels) -> dict:
    timers.reset()
    encoder_runs = getattr(engine.backend.masks, "encoder_runs", 0)
    t0 = time.perf_counter()
    knowledge = engine.add_keyframe(frame)
    total = time.perf_counter() - t0
    components = dict(timers.seconds)
    components["rest (resize, vote, fuse, row maps)"] = total - sum(components.values())
    return {
        "frame": int(frame.index),
        "stage_image": "x".join(str(v) for v in knowledge.rows[levels[0]].shape[::-1]),
        "seconds": total,
        "components": components,
        "calls": dict(timers.calls),
        "peak_growth_mib": dict(timers.peak_growth),
        "proposals": {lv: int(timers.counts.get(f"proposer[{lv}]", 0)) for lv in levels},
        "masks": {lv: int(knowledge.num_masks.get(lv, 0)) for lv in levels},
        "track_ids": {lv: [int(t) for t in knowledge.track_ids.get(lv, [])] for lv in levels},
        "sam_encoder_runs": int(getattr(engine.backend.masks, "encoder_runs", 0) - encoder_runs),
        "peak_rss_mib": peak_rss_mib(),
        "rss_mib": rss_mib(),
    }


def run_width(backend, frames, max_width: int, keyframes: int, timers: ComponentTimers) -> dict:
    """Warm-up plus ``keyframes`` timed keyframes through a fresh engine on the shared backend."""
    from opennerf_core.engine import Engine, EngineConfig

    engine = Engine(EngineConfig(backend="onnx", train_max_width=max_width, device="cpu"), backend=backend)
    backend.tracker.reset()
    levels = engine.config.knowledge.levels
    instrument(backend, engine, timers)
    try:
        records = [keyframe_record(engine, f, timers, levels) for f in frames[:keyframes + 1]]
    finally:
        timers.restore()
    seen: dict[str, set[int]] = {lv: set() for lv in levels}
    for record in records:  # masks that joined a track of an earlier keyframe
        record["matched"] = {lv: sum(t in seen[lv] for t in record["track_ids"][lv] if t > 0) for lv in levels}
        for lv in levels:
            seen[lv].update(record["track_ids"][lv])
    warm, timed = records[0], records[1:]
    return {"max_width": max_width, "image": f"{frames[0].width}x{frames[0].height}", "warmup": warm,
            "keyframes": timed}


def summarise(run: dict) -> list[tuple[str, float, float, float, float, float]]:
    """Rows (name, mean s, min s, % of the mean total, calls per keyframe, peak growth MiB) over the timed keyframes."""
    kfs = run["keyframes"]
    names: list[str] = []
    for kf in kfs:
        names += [n for n in kf["components"] if n not in names]
    total = float(np.mean([kf["seconds"] for kf in kfs]))
    rows = []
    for name in names:
        values = [kf["components"].get(name, 0.0) for kf in kfs]
        calls = np.mean([kf["calls"].get(name, 0) for kf in kfs])
        grown = max(kf["peak_growth_mib"].get(name, 0.0) for kf in kfs)
        rows.append((name, float(np.mean(values)), float(min(values)), 100.0 * np.mean(values) / total, float(calls),
                     grown))
    return rows


def print_run(run: dict, levels) -> None:
    kfs, warm = run["keyframes"], run["warmup"]
    secs = [kf["seconds"] for kf in kfs]
    print(f"\n== train_max_width {run['max_width']}: frames {run['image']}, 2D stage at {warm['stage_image']}, "
          f"{len(kfs)} timed keyframes ==")
    print(f"warm-up keyframe: {warm['seconds']:.2f} s, peak RSS {warm['peak_rss_mib']:.0f} MiB")
    print(f"per keyframe: mean {np.mean(secs):.2f} s, min {min(secs):.2f} s  ({1 / np.mean(secs):.3f} keyframes/s)\n")
    header = f"{'component (exclusive time)':66s} {'mean s':>8s} {'min s':>8s} {'share':>6s} {'calls':>6s} " \
             f"{'peak+MiB':>9s}"
    print(header)
    print("-" * len(header))
    onnx = 0.0
    for name, mean, best, share, calls, grown in summarise(run):
        if name.endswith(".onnx"):
            onnx += mean
        calls_text = f"{calls:6.1f}" if name in run["keyframes"][0]["calls"] else " " * 6
        print(f"{name:66s} {mean:8.3f} {best:8.3f} {share:5.1f}% {calls_text} {grown:9.1f}")
    print("-" * len(header))
    print(f"{'total':66s} {np.mean(secs):8.3f} {min(secs):8.3f} {100.0:5.1f}%")
    print("(calls: per keyframe; peak+MiB: growth of the peak RSS during the row's calls, largest keyframe)")
    print(f"onnxruntime runs (*.onnx rows): {onnx:.2f} s of {np.mean(secs):.2f} s ({100 * onnx / np.mean(secs):.0f}%); "
          "the rest stays on the CPU with a GPU\n")
    cols = " ".join(f"{f'{k} {lv}':>12s}" for k in ("proposals", "masks", "matched") for lv in levels)
    header = f"{'keyframe':>8s} {'seconds':>8s} {cols} {'SAM enc':>8s} {'peak RSS MiB':>13s} {'RSS MiB':>8s}"
    print(header)
    print("-" * len(header))
    for kf in [warm] + kfs:
        tag = f"{kf['frame']}{'w' if kf is warm else ''}"
        counts = " ".join(f"{kf[k][lv]:12d}" for k in ("proposals", "masks", "matched") for lv in levels)
        print(f"{tag:>8s} {kf['seconds']:8.2f} {counts} {kf['sam_encoder_runs']:8d} {kf['peak_rss_mib']:13.0f} "
              f"{kf['rss_mib']:8.0f}")
    print("(w: warm-up keyframe, not in the means; masks: kept after min_mask_pixels; matched: masks that joined a "
          "track of an earlier keyframe; SAM enc: encoder runs)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=Path, help="existing models directory (skips the export)")
    parser.add_argument("--sam", default="mobile", choices=["mobile", "vit_b", "vit_l", "vit_h"],
                        help="SAM variant to export (default mobile)")
    parser.add_argument("--detector", default="owlv2", choices=["owlv2", "owlvit", "none"],
                        help="detector to export; none: SAM's point grid proposes (default owlv2)")
    parser.add_argument("--keyframes", type=int, default=3, help="timed keyframes after the warm-up (default 3)")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: ort's)")
    parser.add_argument("--max-width", default="640",
                        help="EngineConfig.train_max_width, comma-separated for several runs (default 640; 320 is "
                        "the engine's default)")
    parser.add_argument("--keep-all", action="store_true",
                        help="score filters and NMS off: the proposers return their caps (OWL 50 boxes per level, "
                        "the SAM grid 100), an upper bound of the per-mask work")
    parser.add_argument("--out", type=Path, help="also write the results as JSON")
    args = parser.parse_args(argv)
    widths = [int(w) for w in args.max_width.split(",") if w.strip()]

    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]  # other processes on the cores move every figure
    tmp = None
    models = args.models
    export_s = 0.0
    if models is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_stage_")
        models = Path(tmp.name)
        print(f"exporting CLIP ViT-B-32-quickgelu, SAM {args.sam}, detector {args.detector} (random weights) "
              f"in a child process ...", flush=True)
        export_s = export_in_child(models, args.sam, args.detector)

    from opennerf_core.backends.base import make_backend
    from opennerf_core.backends.manifest import load_manifest
    from opennerf_core.scenes import SceneConfig, generate_frames

    manifest = load_manifest(models)
    options: dict = {"models_dir": str(models)}
    if args.threads:
        options["intra_op_threads"] = args.threads
    if args.keep_all:  # score filters and NMS off: the proposers return their caps (max_proposals)
        if manifest.has("detector_image"):
            options["proposer_options"] = {"score_threshold": 0.0, "nms_iou": 1.0}
        else:
            options["proposer_options"] = {"pred_iou_thresh": -np.inf, "stability_score_thresh": 0.0,
                                           "box_nms_thresh": 1.0}

    print(f"rendering {args.keyframes + 1} demo-scene frames at 640x480 ...", flush=True)
    stream, _ = generate_frames(SceneConfig(num_frames=max(SCENE_FRAMES, args.keyframes + 1), width=640, height=480))
    frames = [f for _, f in zip(range(args.keyframes + 1), stream)]

    rss_before = peak_rss_mib()
    backend = make_backend("onnx", **options)
    t0 = time.perf_counter()
    sessions = load_sessions(backend)
    session_s = time.perf_counter() - t0
    rss_loaded = peak_rss_mib()

    timers = ComponentTimers()
    runs = []
    for width in widths:
        runs.append(run_width(backend, frames, width, args.keyframes, timers))

    sam_variant = manifest.entry("sam_encoder").config.get("variant", "?")
    detector = (manifest.entry("detector_image").config.get("variant", "?") if manifest.has("detector_image")
                else "none (SAM point grid)")
    clip = manifest.info.get("clip", {})
    weights = {k: v.get("weights", "?") for k, v in manifest.info.items() if isinstance(v, dict)}
    print(f"\nmodels: {models}" + (" (exported, random weights: same time per run as real ones)" if tmp else ""))
    print(f"CLIP {clip.get('model', '?')}, SAM {sam_variant}, proposer {type(backend.proposer).__name__} "
          f"({detector}), tracker {type(backend.tracker).__name__}; weights {weights}"
          + ("; --keep-all" if args.keep_all else ""))
    print(f"threads: --threads {args.threads or 'not given'}; per session (0 = onnxruntime's default, one per core):")
    for name, info in sessions.items():
        print(f"  {name:24s} intra_op_threads {info['intra_op_threads']:<3d} {', '.join(info['providers'])}")
    print(f"export {export_s:.0f} s (child process); session creation {session_s:.1f} s; peak RSS {rss_before:.0f} MiB "
          f"before the backend, {rss_loaded:.0f} MiB with all sessions")
    for run in runs:
        print_run(run, tuple(run["warmup"]["masks"]))
    print(f"\npeak RSS of the run {peak_rss_mib():.0f} MiB, RSS now {rss_mib():.0f} MiB; wall time "
          f"{time.perf_counter() - t_start:.0f} s; load average {load_start:.2f} at the start (1 min, "
          f"{os.cpu_count()} cores)")
    if args.out:
        result = {"models": str(models), "random_weights": tmp is not None, "sam": sam_variant, "detector": detector,
                  "threads": args.threads, "keep_all": args.keep_all, "sessions": sessions, "load_start": load_start,
                  "export_s": export_s, "session_creation_s": session_s, "peak_rss_before_backend_mib": rss_before,
                  "peak_rss_sessions_mib": rss_loaded, "runs": runs}
        args.out.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
