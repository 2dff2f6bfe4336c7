"""Stereo depth (opennerf_core/sfm/stereo.py) against the renderer's exact depth on the demo orbit: how many pixels
get a depth, how far off they are, and how many lie on the sky (no surface), by option.

    python bench/bench_stereo.py                      # the demo orbit, 72 views at 200x150, defaults and variants
    python bench/bench_stereo.py --frames 36 --size 320x240

Each view's search range comes from its rendered depth (2nd / 98th percentiles widened by 1.25, as
``with_stereo_depth`` does from the triangulated points), so this measures the matching and its filters, not the
range. The simulated scene is a rendering: real images (noise, exposure, pose error) are harder.

The second table is what a field without depth trains on, by surface (the floor, the table, the objects on it): the
share of each surface's pixels that get a depth target from the triangulated points (``triangulate_with_poses``
with the true poses, at two smallest triangulation angles) and with the stereo depth between them
(``with_stereo_depth``, search ranges from the points as in training), and how many of those targets are more than
5 % off, at the best of the 3x3 pixels around each (so that a point on an outline is not counted wrong).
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
    targets_by_surface(frames, images, Ks, poses, truth)
    return 0


def off_at_best_neighbour(depth: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """[N, H, W] relative error of each depth against the nearest of the true depths in its 3x3 pixels."""
    true = np.pad(np.where(truth > 0, truth, np.nan), ((0, 0), (1, 1), (1, 1)), constant_values=np.nan)
    H, W = depth.shape[1:]
    best = np.full(depth.shape, np.inf, np.float32)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):  # no wrap-around: beyond the image border there is no true depth
            shifted = true[:, dy : dy + H, dx : dx + W]
            with np.errstate(invalid="ignore"):
                best = np.fmin(best, np.abs(depth - shifted) / shifted)
    return best


def targets_by_surface(frames, images, Ks, poses, truth) -> None:
    from opennerf_core.sfm import sparse_depth_maps, triangulate_with_poses, with_stereo_depth
    from opennerf_core.sfm.options import SfmOptions

    ids = np.stack([f.gt_objects for f in frames])  # 1 the table, 2 the floor, 3 and up the objects on it
    surfaces = {"floor": ids == 2, "table": ids == 1, "objects": ids >= 3}
    print("\ndepth targets by surface; percent of the surface's pixels with a target, and of the targets > 5 % off")
    print(f"{'targets':<44} " + " ".join(f"{s + ' with':>12} {'off':>5}" for s in surfaces) + f" {'points':>7}")
    sizes = [(f.width, f.height) for f in frames]
    for angle in (1.5, 6.0):
        t = time.perf_counter()
        tri = triangulate_with_poses(images, Ks, poses, SfmOptions(num_threads=1, min_triangulation_angle_deg=angle,
                                                              sfm_min_size=0))
        sparse = sparse_depth_maps(tri, Ks, poses, sizes)
        rows = [(f"triangulated, smallest angle {angle:g} deg", sparse)]
        if angle == 1.5:
            rows.append(("triangulated 1.5 deg and stereo between", with_stereo_depth(sparse, images, Ks, poses)))
        for name, maps in rows:
            depth = np.stack([d for d, _ in maps])
            off = off_at_best_neighbour(depth, truth)
            cells = []
            for sel in surfaces.values():
                has = np.isfinite(depth) & sel
                cells.append(f"{100 * has.sum() / max(1, sel.sum()):12.2f} {100 * (off[has] > 0.05).mean():5.1f}")
            print(f"{name:<44} " + " ".join(cells) + f" {len(tri.points):7d}")
        print(f"   ({time.perf_counter() - t:.1f} s)")


if __name__ == "__main__":
    raise SystemExit(main())
