"""Structure from motion with pycolmap on this CPU: time per frame by stage (so a user knows what a 1000-frame bag
costs), pose accuracy on the generated demo scene (every frame registered? ATE after Sim(3) against the true poses,
relative rotation error, scale error with depth) and on real images (nvblox's 5 3DMatch RGB-D frames through
`opennerf poses`, against their given poses).

    python bench/bench_sfm.py [--frames 24,72] [--sizes 200x150,640x480] [--matching sequential,exhaustive]
                              [--no-real] [--demo-bag] [--compressed] [--replay]

``--demo-bag``: the demo scene written by ``make-scene --no-poses`` (72 frames, no /tf, no pose topic) through
``opennerf poses`` with and without its depth topic (``--compressed``: its images as JPEG). ``--replay`` also
replays it with its true poses and with ``--poses colmap``, with and without pose refinement (AUPRC, held-out PSNR
and the written trajectory's ATE of each; ~7 minutes each on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REAL_3DMATCH = next((p for p in (REPO.parent / "shared/data/real/nvblox-3dmatch",
                                 Path("/work/shared/data/real/nvblox-3dmatch")) if p.is_dir()), None)


def _ate_row(poses, truth):
    from opennerf_core.sfm import align_trajectory, relative_rotation_errors_deg, trajectory_extent

    a = align_trajectory(poses, truth)
    extent = trajectory_extent(truth)
    rel = relative_rotation_errors_deg(poses, truth) if len(poses) > 1 else np.zeros(1)
    return a, extent, rel


def bench_generated(frames_list, sizes, matchings, workdir: Path) -> None:
    from opennerf_core.scenes import SceneConfig, generate_frames
    from opennerf_core.sfm import SfmOptions, run_sfm

    print("\n## Generated demo scene (72-frame orbit, 5 degrees apart; the first N frames), K given (CameraInfo)")
    print(f"{'frames':>6} {'size':>8} {'matching':>17} {'reg':>7} {'extract':>9} {'match':>9} {'map':>9} "
          f"{'total':>9} {'ATE %ext':>9} {'rel rot max':>11} {'points':>7}")
    print(f"{'':>6} {'':>8} {'':>17} {'':>7} {'ms/frame':>9} {'ms/frame':>9} {'ms/frame':>9} {'s':>9}")
    for size in sizes:
        w, h = (int(v) for v in size.split("x"))
        all_frames = list(generate_frames(SceneConfig(num_frames=72, width=w, height=h))[0])
        for n in frames_list:
            frames = all_frames[:n]
            truth = np.stack([f.pose_c2w for f in frames])
            for matching in matchings:
                t0 = time.monotonic()
                try:
                    res = run_sfm([f.rgb for f in frames], frames[0].K, SfmOptions(matching=matching),
                                  workdir=workdir / f"gen_{n}_{size}_{matching}", progress=False)
                except ValueError as exc:
                    print(f"{n:>6} {size:>8} {matching:>17} failed: {exc}")
                    continue
                total = time.monotonic() - t0
                reg = res.registered
                a, extent, rel = _ate_row(res.poses_c2w[reg], truth[reg])
                ms = {k: 1000 * v / n for k, v in res.timings.items()}
                print(f"{n:>6} {size:>8} {res.matching:>17} {int(reg.sum()):>3}/{n:<3} {ms['extraction']:>9.0f} "
                      f"{ms['matching']:>9.0f} {ms['mapping']:>9.0f} {total:>9.1f} "
                      f"{100 * a.ate_rmse / extent:>9.2f} {rel.max():>11.2f} {len(res.points):>7}", flush=True)


def run_poses_cli(source: Path, out: Path, extra=()) -> dict:
    cmd = [sys.executable, "-m", "ros2_opennerf.cli", "poses", str(source), "--out", str(out), "--quiet", *extra]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    wall = time.monotonic() - t0
    lines = proc.stdout.splitlines() + [ln for ln in proc.stderr.splitlines() if ln.startswith("opennerf")]
    print("\n".join("    " + ln for ln in lines))
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1:], "wall_s": wall}
    summary = json.loads((out / "poses.json").read_text())
    summary["wall_s"] = wall
    return summary


def bench_real(workdir: Path) -> None:
    print("\n## Real images: nvblox 3DMatch (5 RGB-D frames 640x480, given poses and intrinsics) via `opennerf poses`")
    if REAL_3DMATCH is None:
        print("    (not found: shared/data/real/nvblox-3dmatch)")
        return
    from opennerf_core.sfm import read_tum
    from ros2_opennerf.sources import open_folder

    seq = REAL_3DMATCH / "seq-01"
    s = run_poses_cli(seq, workdir / "3dmatch")
    if "error" in s:
        print(f"    failed: {s['error']}")
        return
    src = open_folder(seq)
    _, poses = read_tum(workdir / "3dmatch" / "trajectory.tum")
    truth = np.stack([f.pose_c2w for f, r in zip(src.frames, range(len(src.frames)), strict=True)
                      if r not in s["dropped"]])
    a, extent, rel = _ate_row(poses, truth)
    print(f"    registered {s['registered']}/{s['frames']}; ATE {100 * a.ate_rmse:.1f} cm after Sim(3) "
          f"({100 * a.ate_rmse / extent:.2f}% of the {extent:.2f} m extent); scale from depth: the Sim(3) scale to the "
          f"given poses is {a.scale:.4f} (scale error {100 * abs(a.scale - 1):.1f}%); rotation error after alignment "
          f"max {a.rotation_errors_deg.max():.2f} deg; wall {s['wall_s']:.1f} s (timings {s['timings_s']})")


def bench_demo_bag(workdir: Path, replay: bool, compressed: bool = False) -> None:
    how = "--no-poses --compressed" if compressed else "--no-poses"
    print(f"\n## The demo scene without poses (`make-scene {how}`, 72 frames 200x150) via `opennerf poses`")
    from opennerf_core.scenes import SceneConfig, generate_frames
    from opennerf_core.sfm import read_tum

    bag = workdir / "demo_no_poses.mcap"
    proc = subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", "make-scene", str(bag), *how.split(),
                           "--quiet"], capture_output=True, text=True, cwd=REPO)
    if proc.returncode != 0:
        print(f"    make-scene {how} failed: {proc.stderr.strip()[-300:]}")
        return
    truth = np.stack([f.pose_c2w for f in generate_frames(SceneConfig())[0]])
    for label, extra in (("with depth", ()), ("without depth", ("--depth-topic", ""))):
        for matching in ("auto", "sequential"):
            out = workdir / f"demo_{label.replace(' ', '_')}_{matching}"
            s = run_poses_cli(bag, out, (*extra, "--sfm-matching", matching))
            if "error" in s:
                print(f"    {label}, {matching}: failed: {s['error']}")
                continue
            stamps, poses = read_tum(out / "trajectory.tum")
            keep = [i for i in range(len(truth)) if i not in s["dropped"]]
            a, extent, rel = _ate_row(poses, truth[keep])
            scale = f"scale error {100 * abs(a.scale - 1):.2f}%" if label == "with depth" else "scale arbitrary"
            print(f"    {label}, {s['matching']}: registered {s['registered']}/72, ATE "
                  f"{100 * a.ate_rmse / extent:.2f}% of the extent ({extent:.2f} m), relative rotation error max "
                  f"{rel.max():.2f} deg, {scale}, wall {s['wall_s']:.0f} s")
    if replay:
        print("\n    replay --eval with --poses colmap against the true poses (make-scene with poses):")
        posed_bag = workdir / "demo.mcap"
        subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", "make-scene", str(posed_bag), "--quiet"],
                       check=True, cwd=REPO, capture_output=True)
        runs = (("true poses", posed_bag, ()),
                ("--poses colmap", bag, ("--poses", "colmap")),
                ("--poses colmap --refine-poses on", bag, ("--poses", "colmap", "--refine-poses", "on")))
        for label, source, extra in runs:
            out = workdir / f"replay_{len(label)}_{label.split()[0].strip('-')}"
            t0 = time.monotonic()
            proc = subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", "replay", str(source), "--eval",
                                   "--out", str(out), "--quiet", *extra], capture_output=True, text=True, cwd=REPO)
            if proc.returncode != 0:
                print(f"    {label}: failed: {proc.stderr.strip()[-300:]}")
                continue
            metrics = json.loads((out / "metrics.json").read_text())
            mean, views = metrics["mean"], metrics.get("views", {})
            _, poses = read_tum(out / "trajectory.tum")
            a, extent, _ = _ate_row(poses, truth) if len(poses) == len(truth) else (None, 1.0, None)
            ate = f", trajectory ATE {100 * a.ate_rmse / extent:.2f}%" if a is not None else ""
            print(f"    {label}: mean object AUPRC {100 * mean.get('auprc', float('nan')):.1f}, FPR95 "
                  f"{100 * mean.get('fpr95', float('nan')):.1f}, held-out PSNR {views.get('psnr', float('nan')):.2f}"
                  f"{ate} ({time.monotonic() - t0:.0f} s)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", default="24,72", help="frame counts of the generated sequence")
    p.add_argument("--sizes", default="200x150,640x480", help="image sizes WxH")
    p.add_argument("--matching", default="sequential,exhaustive", help="matching methods")
    p.add_argument("--no-generated", action="store_true")
    p.add_argument("--no-real", action="store_true")
    p.add_argument("--demo-bag", action="store_true", help="the demo scene written without poses")
    p.add_argument("--compressed", action="store_true",
                   help="with --demo-bag: its images as JPEG (sensor_msgs/CompressedImage), as many cameras send them")
    p.add_argument("--replay", action="store_true", help="with --demo-bag: replay it with --poses colmap (slow)")
    p.add_argument("--workdir", default=None, help="keep the models here (default: a temporary folder)")
    args = p.parse_args()
    import os

    print(f"bench_sfm: pycolmap SfM on {os.cpu_count()} CPU cores (numbers move with other load on the machine)")
    with tempfile.TemporaryDirectory(prefix="bench_sfm_") as tmp:
        work = Path(args.workdir or tmp)
        work.mkdir(parents=True, exist_ok=True)
        if not args.no_generated:
            bench_generated([int(v) for v in args.frames.split(",")], args.sizes.split(","),
                            args.matching.split(","), work)
        if not args.no_real:
            bench_real(work)
        if args.demo_bag:
            bench_demo_bag(work, args.replay, args.compressed)
    print("\nA 1000-frame bag: extraction and sequential matching grow linearly with the frames (ms/frame above); "
          "incremental mapping grows faster (its bundle adjustments cover more images as the model grows).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
