"""Per-frame cost at 640x480 of SAM (encoder, decoder per box, batched) and the region proposers, with peak memory.

    python bench/bench_sam.py                       # MobileSAM + OWLv2-base, random weights, exported to a tmp dir
    python bench/bench_sam.py --sam vit_b --detector owlvit
    python bench/bench_sam.py --models DIR          # an existing models directory (real weights)

Random weights cost the same time as trained ones (same graphs); proposal counts differ, so the proposer rows use
fixed thresholds that keep every candidate (an upper bound for the NMS/upscaling part).

What a GPU changes: with ``onnxruntime-gpu`` the sessions pick CUDAExecutionProvider automatically. The SAM image
encoder is >95% of the SAM cost on CPU (seconds; vit_h tens of seconds) and drops to roughly 0.05-0.5 s on one
modern GPU; the decoder per box becomes ~1 ms, so box batching matters less than the numpy mask upscaling, which
stays on the CPU (about 10-20 ms per box at 640x480). OWLv2-base at 960x960 (3600 patches) is the heaviest
proposer on CPU and benefits the most; the point-grid proposer is dominated by its 3*n^2 decoder prompts.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opennerf_core.types import Frame  # noqa: E402


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def frame(index: int = 0) -> Frame:
    rng = np.random.default_rng(index)
    yy, xx = np.mgrid[0:480, 0:640]
    rgb = np.stack([xx * 255 // 640, yy * 255 // 480, np.full_like(xx, 90)], axis=-1).astype(np.uint8)
    for _ in range(6):
        x0, y0 = rng.integers(0, 500), rng.integers(0, 360)
        rgb[y0:y0 + rng.integers(40, 120), x0:x0 + rng.integers(40, 140)] = rng.integers(0, 255, 3)
    return Frame(index=index, stamp_ns=index, rgb=rgb, K=np.eye(3), pose_c2w=np.eye(4))


def timed(fn, repeats: int = 1):
    fn()  # warm-up: session creation, first-run allocations
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn()
    return (time.perf_counter() - start) / repeats, out


def export_models(out: Path, sam_variant: str, detector: str) -> None:
    from opennerf_core.export.sam import export_sam

    print(f"exporting SAM {sam_variant} (random weights) to {out} ...", flush=True)
    export_sam(out, sam_variant)
    if detector != "none":
        from opennerf_core.export.proposer import export_detector

        print(f"exporting detector {detector} (random weights) ...", flush=True)
        export_detector(out, detector)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=Path, help="existing models directory (skips the export)")
    parser.add_argument("--sam", default="mobile", choices=["mobile", "vit_b", "vit_l", "vit_h"])
    parser.add_argument("--detector", default="owlv2", choices=["owlv2", "owlvit", "none"])
    parser.add_argument("--boxes", type=int, default=16, help="box prompts per frame")
    parser.add_argument("--points-per-side", type=int, default=8, help="SAM point-grid proposer density")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)

    from opennerf_core.backends.manifest import load_manifest
    from opennerf_core.backends.onnx_proposer import (
        OwlDetectorProposer,
        OwlProposerConfig,
        SamGridConfig,
        SamGridProposer,
    )
    from opennerf_core.backends.onnx_sam import SamOnnxConfig

    tmp = None
    models = args.models
    if models is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_sam_")
        models = Path(tmp.name)
        export_models(models, args.sam, args.detector)
    manifest = load_manifest(models)
    rows = []
    f = frame()
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 400, (args.boxes, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(40, 240, (args.boxes, 2))], axis=1).astype(np.float32)

    sam = SamOnnxConfig.from_models_dir(models).setup()
    sam.load()
    base = peak_rss_mb()

    def encode():
        sam._cache.clear()
        return sam.image_embedding(f)

    t, _ = timed(encode, args.repeats)
    rows.append(("SAM encoder (1 frame)", t, peak_rss_mb()))
    t, _ = timed(lambda: sam.segment(f, boxes), args.repeats)
    rows.append((f"SAM decoder+upscale, {args.boxes} boxes batched (per box)", t / args.boxes, peak_rss_mb()))
    one = SamOnnxConfig.from_models_dir(models, prompt_batch=1).setup()
    one._cache = sam._cache
    t, _ = timed(lambda: one.segment(f, boxes), 1)
    rows.append(("SAM decoder+upscale, one box per call (per box)", t / args.boxes, peak_rss_mb()))

    grid = SamGridProposer(sam, SamGridConfig(points_per_side=args.points_per_side, pred_iou_thresh=-np.inf,
                                              stability_score_thresh=0.0))

    def grid_frame():
        grid._frame_key = None
        return grid.propose(f, "object"), grid.propose(f, "part")

    t, (obj, part) = timed(grid_frame, 1)
    rows.append((f"proposer SAM grid {args.points_per_side}x{args.points_per_side} (both levels, "
                 f"{len(obj)}+{len(part)} boxes; encoder cached)", t, peak_rss_mb()))
    if manifest.has("detector_image"):
        owl = OwlDetectorProposer(models, OwlProposerConfig(score_threshold=0.0))

        def owl_frame():
            owl._frame_key = None
            return owl.propose(f, "object"), owl.propose(f, "part")

        t, (obj, part) = timed(owl_frame, args.repeats)
        variant = manifest.entry("detector_image").config.get("variant", "?")
        rows.append((f"proposer {variant} (both levels, {len(obj)}+{len(part)} boxes)", t, peak_rss_mb()))

    print(f"\nmodels: {models}  providers: {sam._encoder.active_providers}  image 640x480")
    print(f"peak RSS after loading sessions: {base:.0f} MB")
    print(f"{'stage':78s} {'seconds':>9s} {'peak RSS MB':>12s}")
    for name, seconds, rss in rows:
        print(f"{name:78s} {seconds:9.3f} {rss:12.0f}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
