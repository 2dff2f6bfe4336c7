"""Stereo depth (opennerf_core/sfm/stereo.py) against the renderer's exact depth on the demo orbit: how many pixels
get a depth, how far off they are, and how many lie on the sky (no surface), by option.

    python bench/bench_stereo.py                      # the demo orbit, 72 views at 200x150, defaults and variants
    python bench/bench_stereo.py --frames 36 --size 320x240

Each view's search range comes from its rendered depth (2nd / 98th percentiles widened by 1.25, as
``with_stereo_depth`` does from the triangulated points), so this measures the matching and its filters, not the
range. The simulated scene is a rendering: real images (noise, exposure, pose error) are harder.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = {
    "defaults": {},
    "no filter beside unmatched pixels (unknown_radius 0)": {"unknown_radius": 0},
    "no filters beside jumps or unmatched pixels": {"unknown_radius": 0, "edge_radius": 0},
    "agreement 5 %": {"agreement": 0.05},
}


def main() -> int:
    from opennerf_core.scenes import SceneConfig, generate_frames
    from opennerf_core.sfm.stereo import StereoOptions, depth_range, stereo_depth_maps

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=72)
    ap.add_argument("--size", default="200x150")
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    frames = list(generate_frames(SceneConfig(num_frames=args.frames, width=width, height=height))[0])
    images = [f.rgb for f in frames]
    Ks, poses = np.stack([f.K for f in frames]), np.stack([f.pose_c2w for f in frames])
    ranges = [depth_range(np.where(f.depth > 0, f.depth, np.nan)) for f in frames]
    truth = np.stack([f.depth for f in frames])
    print(f"demo orbit, {args.frames} views at {args.size}; percent")
    print(f"{'options':<55} {'covered':>8} {'median err':>10} {'> 5 % off':>9} {'on sky':>7} {'s':>6}")
    for name, overrides in VARIANTS.items():
        t = time.perf_counter()
        maps = stereo_depth_maps(images, Ks, poses, ranges, StereoOptions(**overrides))
        seconds = time.perf_counter() - t
        depth = np.stack([d for d, _ in maps])
        surface, given = truth > 0, np.isfinite(depth)
        ok = given & surface
        rel = np.abs(depth[ok] - truth[ok]) / truth[ok]
        print(f"{name:<55} {100 * ok.sum() / surface.sum():8.1f} {100 * np.median(rel):10.2f} "
              f"{100 * (rel > 0.05).mean():9.1f} {100 * (given & ~surface).sum() / max(1, given.sum()):7.1f} "
              f"{seconds:6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
