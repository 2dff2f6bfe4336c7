"""Per-frame cost of the CLIP models at 640x480 through onnxruntime: mask crops, crop batches, text, dense features.

    python bench/bench_models.py                 # exports ViT-B-32-quickgelu with random weights to a temp dir
    python bench/bench_models.py --models DIR    # an existing models directory (real weights: same timings)
    python bench/bench_models.py --crops 16 --repeats 5 --threads 2

Random weights cost exactly what real ones do (same graph, same sizes). Memory: onnxruntime allocates outside
Python, so the table reports the process's resident set (``ru_maxrss`` peak, and its growth during each stage);
``py peak`` is tracemalloc's peak of Python/numpy allocations in the stage (the crops and input tensors).

What a GPU changes: with ``onnxruntime-gpu`` the sessions pick ``CUDAExecutionProvider`` on their own. ViT-B-32 at
224 is ~4.4 GFLOP per crop, ~70 GFLOP for a 16-crop batch: tens of milliseconds on a small GPU, and the dense tower
(12x16 patches at 384x512) likewise, so crop preprocessing in numpy (cutting, PIL resize) becomes the larger share;
batch more crops per call (``clip_batch_size``) there. On this 2-core CPU the transformer dominates.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from opennerf_core.backends.onnx_clip import (  # noqa: E402
    ClipDenseFeatures,
    ClipImageEncoder,
    ClipTextEncoder,
    masked_crop,
)
from opennerf_core.types import Frame  # noqa: E402


def max_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def synthetic_frame(height: int = 480, width: int = 640, n_masks: int = 16, seed: int = 0):
    """A textured frame and ``n_masks`` blob masks of assorted sizes (from 2% to 25% of the image)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    rgb = (rng.integers(0, 256, (height, width, 3)) // 2 + 64).astype(np.uint8)
    masks = np.zeros((n_masks, height, width), bool)
    for k in range(n_masks):
        r = rng.uniform(0.08, 0.28) * min(height, width)
        cy, cx = rng.uniform(r, height - r), rng.uniform(r, width - r)
        masks[k] = (yy - cy) ** 2 + ((xx - cx) * rng.uniform(0.6, 1.4)) ** 2 < r * r
    frame = Frame(index=0, stamp_ns=0, rgb=rgb, K=np.eye(3), pose_c2w=np.eye(4))
    return frame, masks


def timed(fn, repeats: int) -> tuple[float, float, float, float]:
    """(median s, min s, growth of peak RSS MiB, tracemalloc peak MiB) of ``fn()`` over ``repeats`` runs."""
    fn()  # warm-up: session creation, arena growth
    rss0 = max_rss_mib()
    tracemalloc.start()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    _, py_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return float(np.median(times)), float(min(times)), max_rss_mib() - rss0, py_peak / 2**20


def export_models(out: Path) -> None:
    cmd = [sys.executable, "-m", "ros2_opennerf.cli", "models", "export", "--out", str(out),
           "--clip", "ViT-B-32-quickgelu:random"]
    print("exporting:", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)  # torch stays out of this process


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", default=None, help="models directory (default: export one to a temp dir)")
    parser.add_argument("--crops", type=int, default=16, help="masks per frame (default 16)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all)")
    args = parser.parse_args(argv)

    tmp = None
    models = Path(args.models) if args.models else None
    if models is None:
        tmp = tempfile.TemporaryDirectory(prefix="opennerf_bench_")
        models = Path(tmp.name)
        export_models(models)

    frame, masks = synthetic_frame(n_masks=args.crops)
    rss_start = max_rss_mib()
    image = ClipImageEncoder(models, batch_size=args.crops, intra_op_threads=args.threads).load()
    text = ClipTextEncoder(models, intra_op_threads=args.threads).load()
    dense = ClipDenseFeatures(models, intra_op_threads=args.threads).load()
    rss_loaded = max_rss_mib()
    crops = [masked_crop(frame.rgb, m, image.margin, image.blank) for m in masks]
    batch = image.preprocess(crops)

    rows = [
        (f"crop + preprocess x{args.crops} (numpy)", True,
         lambda: image.preprocess([masked_crop(frame.rgb, m, image.margin, image.blank) for m in masks])),
        (f"clip_image batch of {args.crops} crops", True, lambda: image.encode_images(batch)),
        (f"encode_masks x{args.crops} (end to end)", True, lambda: image.encode_masks(frame, masks)),
        ("encode_text, 1 query", False, lambda: text.encode_text(["a red mug on the table"])),
        (f"dense features {'x'.join(map(str, dense.grid))} patches", False, lambda: dense.extract(frame)),
    ]
    print(f"\nmodels: {models}  providers: {image.model.active_providers}  frame: 640x480, {args.crops} masks")
    print(f"resident set: {rss_start:.0f} MiB before loading, {rss_loaded:.0f} MiB with the three sessions\n")
    header = f"{'stage':42s} {'median ms':>10s} {'min ms':>8s} {'per crop ms':>12s} {'RSS grow MiB':>13s} " \
             f"{'py peak MiB':>12s}"
    print(header)
    print("-" * len(header))
    for name, is_per_crop, fn in rows:
        med, best, rss_grow, py_peak = timed(fn, args.repeats)
        per_crop = f"{1000 * med / args.crops:12.1f}" if is_per_crop else " " * 12
        print(f"{name:42s} {1000 * med:10.1f} {1000 * best:8.1f} {per_crop} {rss_grow:13.1f} {py_peak:12.1f}")
    print(f"\npeak resident set of the run: {max_rss_mib():.0f} MiB")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
