"""The trackers on the generated scene: association precision / recall against the ground-truth ids and frames per
second; the geometric tracker with the sensor (ground-truth) depth and with depth rendered from a small trained field,
and the video-segmentation (propagation) tracker with a colour+position stand-in key encoder.

    python bench/bench_tracker.py [--frames 24] [--size 160x120] [--steps 150] [--seed 0]

Masks and embeddings come from the simulated backend (default noise: drops, jitter, split/merged granularity,
boundary noise, view-dependent embeddings); the same masks feed both runs, only the tracker's depth differs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--size", default="160x120", help="WxH")
    p.add_argument("--steps", type=int, default=150, help="training steps of the field that renders depth")
    p.add_argument("--rays", type=int, default=2048, help="rays per training step")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = p.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))

    import torch

    from opennerf_core.backends.geometric_tracker import GeometricTracker
    from opennerf_core.backends.simulated import make_simulated_backend
    from opennerf_core.engine import Engine, EngineConfig
    from opennerf_core.scenes import SceneConfig, generate_frames
    from opennerf_core.tracking_eval import association_scores, frame_masks
    from opennerf_core.training import TrainerConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    frames, labels = generate_frames(SceneConfig(seed=args.seed, num_frames=args.frames, width=w, height=h))
    frames = list(frames)
    backend = make_simulated_backend(labels=labels, seed=args.seed)
    t0 = time.perf_counter()
    items = frame_masks(frames, backend)
    print(f"{len(frames)} frames {w}x{h}: 2D stage (simulated) {time.perf_counter() - t0:.1f} s, "
          f"{sum(len(m) for it in items for m in it.masks.values())} masks")

    # A small field trained on the same frames (with their sensor depth), then depth rendered for every view.
    engine = Engine(EngineConfig(device="cpu", seed=args.seed, trainer=TrainerConfig(rays_per_step=args.rays)),
                    backend=backend)
    engine.set_labels(labels)
    for f in frames:
        engine.add_keyframe(f)
    t0 = time.perf_counter()
    engine.train(args.steps)
    t_train = time.perf_counter() - t0
    t0 = time.perf_counter()
    rendered = {f.index: engine.render_view(f.K, f.pose_c2w, f.width, f.height)["depth"].astype(np.float32)
                for f in frames}
    t_render = time.perf_counter() - t0
    errs = np.concatenate([np.abs(rendered[f.index] - f.depth)[np.isfinite(f.depth) & (f.depth > 0)] for f in frames])
    print(f"field: {args.steps} steps in {t_train:.1f} s, {len(frames)} depth renders in {t_render:.1f} s; "
          f"|rendered - sensor| depth: median {np.median(errs) * 100:.1f} cm, "
          f"90% {np.quantile(errs, 0.9) * 100:.1f} cm")

    rows = []
    for name, provider, options in (
        ("sensor (ground truth)", None, {}),
        ("rendered, default tolerance", rendered.get, {}),
        ("rendered, loose z-test", rendered.get, {"depth_rel_tol": 0.1, "depth_abs_tol": 0.05}),
    ):
        provider_fn = None if provider is None else (lambda f, get=provider: get(f.index))
        scores = association_scores(items, GeometricTracker(**options), depth_provider=provider_fn)
        for level in ("object", "part", "all"):
            s = scores[level]
            fps = len(items) / s.seconds if s.seconds > 0 else float("inf")
            rows.append((name, level, s.precision, s.recall, s.masks, fps))
    # The video-segmentation option: memory readout over colour+position keys (a stand-in key encoder: no trained
    # one is available offline; random CLIP weights would give random keys). It needs no depth.
    import tempfile

    from opennerf_core.backends.propagation_tracker import PropagationTracker
    from opennerf_core.export.tracker import export_colour_keys, export_tracker

    with tempfile.TemporaryDirectory() as tmp:
        export_tracker(tmp)
        export_colour_keys(tmp)
        scores = association_scores(items, PropagationTracker(tmp))
    for level in ("object", "part", "all"):
        s = scores[level]
        fps = len(items) / s.seconds if s.seconds > 0 else float("inf")
        rows.append(("none (propagation, colour keys)", level, s.precision, s.recall, s.masks, fps))
    print()
    print(f"{'depth':<32} {'level':<7} {'precision':>9} {'recall':>7} {'masks':>6} {'frames/s':>9}")
    for name, level, prec, rec, n, fps in rows:
        print(f"{name:<32} {level:<7} {prec:>9.3f} {rec:>7.3f} {n:>6d} {fps:>9.1f}")
    print("\nframes/s: tracker time only (per level; 'all' = both levels of a frame), this CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
