"""Held-out PSNR against training time: this project's field and nerfstudio's nerfacto on the demo scene without depth.

    python bench/bench_vs_nerfacto.py                  # everything (~1 h 15 min on 2 cores, most of it nerfacto)
    python bench/bench_vs_nerfacto.py --reuse-nerfacto # our side only; nerfacto's stored results
    python bench/bench_vs_nerfacto.py --only-nerfacto & python bench/bench_vs_nerfacto.py --only-ours  # a core each
    python bench/bench_vs_nerfacto.py --report         # the table from both sides' stored results
    python bench/bench_vs_nerfacto.py --nerfacto-steps 50,100,250,500 --ours-budgets 30,60,120,240,480

1. The demo scene is written as ``opennerf make-scene --no-depth`` writes it (72 frames, 200x150, RGB + TF poses).
2. It is exported from the bag (the project's bag reader) as a nerfstudio dataset: ``images/frame_NNNNN.png`` and
   ``transforms.json`` with the held-out split replay uses (every 8th frame, as ``val_filenames`` /
   ``test_filenames``). Poses go from the optical frame (x right, y down, z forward) to nerfstudio's OpenGL camera
   (x right, y up, z back): ``c2w @ diag(1, -1, -1, 1)``. Pixel centres: ROS / OpenCV put the centre of pixel column
   u at u (K's cx is the centre of column cx), nerfstudio at u + 0.5 (``Cameras.get_image_coords(pixel_offset=0.5)``,
   the COLMAP convention), so the exported cx, cy are K's + 0.5.
3. nerfacto trains in nerfstudio's own venv (``--nerfstudio-venv``: nerfstudio 1.1.5, torch 2.14.1, torchvision
   0.29.1; outside the repository and CI) on the CPU with one torch thread, its defaults otherwise (4096 rays per
   step, camera optimiser on), saving a checkpoint every ``--nerfacto-save-every`` steps. Its training time at step
   N is counted from the end of step 0 to the end of step N (tensorboard log events), so start-up is left out: in CPU
   seconds of ns-train's process tree (sampled from /proc every 2 s; its data manager is a child process) and in wall
   seconds. Each kept checkpoint renders the held-out views (``bench/nerfacto_helper.py``); LPIPS gets an AlexNet
   with random weights (none can be downloaded) and is not reported.
4. Our field: what ``opennerf replay BAG --eval`` does on the same bag (``bench/timed_replay.py``), scored at several
   training-time budgets with one torch thread.
Both sides' rendered views are scored by the same functions (``opennerf_core.image_quality``: PSNR, SSIM), against
the same images. The goal of issue 9: our field reaches nerfacto's PSNR at its 250th step in at most a third of
nerfacto's time to that step.

Nerfacto's results are stored in ``WORK/nerfacto_results.json``; ``--reuse-nerfacto`` reads them and re-measures our
side only (the field changes; nerfacto does not). Our side's results go to ``WORK/ours_results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from timed_replay import HOLDOUT_EVERY, read_bag, train_and_score, write_demo_bag  # noqa: E402

from opennerf_core.image_quality import psnr, ssim  # noqa: E402
from opennerf_core.outputs import write_json, write_png  # noqa: E402
from opennerf_core.types import Frame  # noqa: E402

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplied onto an optical-frame c2w: the same camera with y up and z backward (nerfstudio, OpenGL)."""
PIXEL_CENTRE_SHIFT = 0.5
"""nerfstudio's principal point minus OpenCV's for the same camera (pixel centres at u + 0.5 against u)."""
HELPER = Path(__file__).resolve().parent / "nerfacto_helper.py"
CPU_SAMPLE_EVERY_S = 2.0
"""How often ns-train's CPU seconds are sampled (interpolated at its logged steps)."""


def frame_name(frame: Frame) -> str:
    return f"frame_{frame.index:05d}"


def export_nerfstudio(frames: list[Frame], out: Path) -> Path:
    """Write ``out/images/*.png`` and ``out/transforms.json`` (one shared pinhole camera); return the json's path."""
    if not frames:
        raise ValueError("export_nerfstudio: no frames")
    K = frames[0].K
    if any(not np.allclose(f.K, K) or (f.width, f.height) != (frames[0].width, frames[0].height) for f in frames):
        raise ValueError("export_nerfstudio: the frames do not share one camera (K and size)")
    images = out / "images"
    images.mkdir(parents=True, exist_ok=True)
    entries, held = [], []
    for f in sorted(frames, key=lambda f: f.index):
        rel = f"images/{frame_name(f)}.png"
        write_png(out / rel, f.rgb)
        c2w = np.asarray(f.pose_c2w, np.float64) @ OPENCV_TO_OPENGL
        entries.append({"file_path": rel, "transform_matrix": c2w.tolist()})
        if f.index % HOLDOUT_EVERY == 0:
            held.append(rel)
    train = [e["file_path"] for e in entries if e["file_path"] not in held]
    meta = {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]) + PIXEL_CENTRE_SHIFT, "cy": float(K[1, 2]) + PIXEL_CENTRE_SHIFT,
        "w": int(frames[0].width), "h": int(frames[0].height),
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": entries,
        "train_filenames": train, "val_filenames": held, "test_filenames": held,
    }
    path = out / "transforms.json"
    path.write_text(json.dumps(meta, indent=1))
    return path


def nerfacto_env(work: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TORCH_HOME": str(work / "torch_home"),
                "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD": "1", "CUDA_VISIBLE_DEVICES": "", "WANDB_MODE": "disabled"})
    return env


def train_nerfacto(venv: Path, data: Path, work: Path, max_step: int, log, save_every: int = 50) -> Path:
    """Run ns-train nerfacto to ``max_step``; return its config.yml."""
    ns_train = venv / "bin" / "ns-train"
    if not ns_train.exists():
        raise SystemExit(f"{ns_train}: not found; install nerfstudio into its own venv first (see bench/README.md)")
    env = nerfacto_env(work)
    subprocess.run([str(venv / "bin" / "python"), str(HELPER), "alexnet", env["TORCH_HOME"]], env=env, check=True)
    out = work / "nerfacto_runs"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [str(ns_train), "nerfacto", "--data", str(data), "--output-dir", str(out), "--experiment-name", "scene",
           "--timestamp", "run", "--max-num-iterations", str(max_step + 1), "--steps-per-save", str(save_every),
           "--save-only-latest-checkpoint", "False", "--vis", "tensorboard", "--machine.device-type", "cpu",
           "--mixed-precision", "False", "--steps-per-eval-batch", "0", "--steps-per-eval-image", "0",
           "--steps-per-eval-all-images", "0", "--pipeline.model.implementation", "torch"]
    log("nerfacto: " + " ".join(cmd))
    started = time.perf_counter()
    samples = work / "nerfacto_cpu_samples.txt"
    with open(work / "nerfacto_train.log", "w") as logfile, open(samples, "w") as sample_file:
        proc = subprocess.Popen(cmd, env=env, stdout=logfile, stderr=subprocess.STDOUT)
        while proc.poll() is None:
            sample_file.write(f"{time.time():.3f} {tree_cpu_seconds(proc.pid):.2f}\n")
            sample_file.flush()
            time.sleep(CPU_SAMPLE_EVERY_S)
    if proc.returncode != 0:
        raise SystemExit(f"ns-train exited with {proc.returncode}; see {work / 'nerfacto_train.log'}")
    log(f"nerfacto: trained to step {max_step} in {time.perf_counter() - started:.0f} s of wall time (log: "
        f"{work / 'nerfacto_train.log'})")
    config = out / "scene" / "nerfacto" / "run" / "config.yml"
    if not config.exists():
        raise SystemExit(f"{config}: ns-train wrote no config; see {work / 'nerfacto_train.log'}")
    return config


def tree_cpu_seconds(pid: int) -> float:
    """utime + stime of a process and all its living descendants (nerfstudio's data manager is a child process)."""
    tick = os.sysconf("SC_CLK_TCK")
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                parents[int(entry)] = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        children = [p for p, pp in parents.items() if pp == parent and p not in tree]
        tree.update(children)
        frontier.extend(children)
    total = 0.0
    for p in tree:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            continue
    return total


def cpu_at(samples: Path, wall_times: list[float]) -> list[float | None]:
    """The sampled CPU seconds interpolated at the given wall times (None outside the samples)."""
    if not samples.exists():
        return [None] * len(wall_times)
    rows = np.array([[float(v) for v in line.split()] for line in samples.read_text().splitlines() if line.strip()])
    if len(rows) < 2:
        return [None] * len(wall_times)
    return [float(np.interp(t, rows[:, 0], rows[:, 1])) if rows[0, 0] <= t <= rows[-1, 0] else None
            for t in wall_times]


def nerfacto_results(venv: Path, config: Path, held: list[Frame], work: Path, steps: list[int], log) -> dict:
    """Score each checkpoint in ``steps`` that exists. ``train_s`` is CPU seconds of ns-train's process tree from
    the end of step 0 to the end of step N when it was sampled (else wall seconds), ``train_wall_s`` wall seconds."""
    env = nerfacto_env(work)
    run_dir = config.parent
    times_path = work / "nerfacto_step_times.json"
    subprocess.run([str(venv / "bin" / "python"), str(HELPER), "times", str(run_dir), str(times_path)], env=env,
                   check=True)
    times = json.loads(times_path.read_text())
    wall = dict(zip(times["steps"], times["wall_time"]))
    if 0 not in wall:
        raise SystemExit(f"{times_path}: no step 0 in nerfacto's events")
    cpu = dict(zip(times["steps"], cpu_at(work / "nerfacto_cpu_samples.txt", times["wall_time"])))
    saved = {int(p.stem.split("-")[1]) for p in (run_dir / "nerfstudio_models").glob("step-*.ckpt")}
    missing = [s for s in steps if s not in saved or s not in wall]
    if missing:
        log(f"nerfacto: no checkpoint or log event for steps {missing} (trained to {max(wall)}); scoring the rest")
    points = []
    for step in (s for s in steps if s not in missing):
        render_dir = work / "nerfacto_views" / f"step{step:06d}"
        t = time.perf_counter()
        subprocess.run([str(venv / "bin" / "python"), str(HELPER), "render", str(config), str(step), str(render_dir)],
                       env=env, check=True, stdout=subprocess.DEVNULL)
        own = json.loads((render_dir / "metrics.json").read_text())["per_image"]
        per_view = score_renders(render_dir, held)
        for v in per_view:
            v["nerfstudio_psnr"] = own.get(v["name"], {}).get("psnr")
            v["nerfstudio_ssim"] = own.get(v["name"], {}).get("ssim")
        cpu_s = cpu[step] - cpu[0] if cpu[step] is not None and cpu[0] is not None else None
        wall_s = wall[step] - wall[0]
        point = {"steps": step, "clock": "wall" if cpu_s is None else "cpu",
                 "train_s": round(wall_s if cpu_s is None else cpu_s, 1),
                 "train_cpu_s": None if cpu_s is None else round(cpu_s, 1), "train_wall_s": round(wall_s, 1),
                 "views": mean_of(per_view), "per_view": per_view}
        points.append(point)
        own_psnr = np.mean([v["nerfstudio_psnr"] for v in per_view])
        log(f"nerfacto step {step}: {point['train_s']:.0f} s, PSNR {point['views']['psnr']:.2f}, SSIM "
            f"{point['views']['ssim']:.3f} (nerfstudio's own PSNR {own_psnr:.2f}; rendering "
            f"{time.perf_counter() - t:.0f} s)")
    last = max(s for s in wall if cpu.get(s) is not None) if any(v is not None for v in cpu.values()) else None
    cpu_per_step = (cpu[last] - cpu[0]) / last if last else None
    return {"points": points, "rays_per_step": 4096, "trained_to_step": max(wall), "config": str(config),
            "cpu_s_per_step": cpu_per_step, "rays_per_cpu_s": 4096 / cpu_per_step if cpu_per_step else None,
            "wall_s_per_step_median": float(np.median(times["iter_seconds"][1:] or times["iter_seconds"]))}


def score_renders(render_dir: Path, held: list[Frame]) -> list[dict]:
    from PIL import Image

    out = []
    for f in held:
        path = render_dir / f"{frame_name(f)}.png"
        if not path.exists():
            raise SystemExit(f"{path}: nerfacto did not render held-out view {f.index}")
        rgb = np.asarray(Image.open(path).convert("RGB"))
        out.append({"index": f.index, "name": frame_name(f), "psnr": psnr(rgb, f.rgb), "ssim": ssim(rgb, f.rgb)})
    return out


def mean_of(per_view: list[dict]) -> dict:
    return {k: float(np.mean([v[k] for v in per_view])) for k in ("psnr", "ssim")}


def crossing_time(points: list[dict], target_psnr: float) -> float | None:
    """Training seconds at which PSNR first reaches ``target_psnr``, linearly between checkpoints (None: never)."""
    prev_t, prev_p = 0.0, None
    for p in points:
        t, value = p["train_s"], p["views"]["psnr"]
        if value >= target_psnr:
            if prev_p is None or value == prev_p:
                return t
            return prev_t + (t - prev_t) * (target_psnr - prev_p) / (value - prev_p)
        prev_t, prev_p = t, value
    return None


def print_report(ours: dict, nerfacto: dict, goal_step: int) -> None:
    print()
    print(f"held-out views: {ours['held_out']} of {ours['frames']} frames ({ours['size']}), scene without depth; "
          f"load average {ours['load_avg_start']:.2f} at our start, {ours['load_avg_end']:.2f} at our end")
    print("train s: the clock the goal is judged on (CPU seconds of the training steps where measured); wall s: "
          "their wall time on this shared machine")
    print(f"{'field':10s} {'steps':>6s} {'train s':>8s} {'clock':>5s} {'wall s':>7s} {'PSNR':>7s} {'SSIM':>6s}")
    for name, side in (("nerfacto", nerfacto), ("ours", ours)):
        for p in side["points"]:
            v = p["views"]
            print(f"{name:10s} {p['steps']:6d} {p['train_s']:8.0f} {p.get('clock', 'wall'):>5s} "
                  f"{p.get('train_wall_s', p['train_s']):7.0f} {v['psnr']:7.2f} {v['ssim']:6.3f}")
    if nerfacto.get("rays_per_cpu_s"):
        print(f"nerfacto: {nerfacto['cpu_s_per_step']:.1f} CPU s per step of 4096 rays "
              f"({nerfacto['rays_per_cpu_s']:.0f} rays per CPU second); trained to step {nerfacto['trained_to_step']}")
    if not nerfacto["points"]:
        print("no nerfacto results to compare with")
        return
    goal = next((p for p in nerfacto["points"] if p["steps"] == goal_step), None)
    if goal is None:
        print(f"goal: nerfacto has no checkpoint at step {goal_step}")
        return
    target, limit = goal["views"]["psnr"], goal["train_s"] / 3
    reached = crossing_time(ours["points"], target)
    verdict = ("not reached within our largest budget" if reached is None
               else f"reached after {reached:.0f} s of training")
    met = reached is not None and reached <= limit
    print(f"goal: nerfacto's PSNR at step {goal_step} is {target:.2f} after {goal['train_s']:.0f} s; ours {verdict}; "
          f"a third of nerfacto's time is {limit:.0f} s: {'MET' if met else 'NOT MET'}")


def parse_list(text: str, kind=float) -> list:
    try:
        values = sorted({kind(s) for s in text.split(",") if s.strip()})
    except ValueError:
        raise SystemExit(f"{text!r}: expected comma-separated numbers") from None
    if not values or values[0] <= 0:
        raise SystemExit(f"{text!r}: expected positive numbers")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", default="runs/bench_vs_nerfacto", help="where the bag, dataset and results go")
    parser.add_argument("--nerfstudio-venv", default="/work/nerfstudio-venv", help="nerfstudio's own venv")
    parser.add_argument("--nerfacto-steps", default="50,100,250,500", help="nerfacto checkpoints to evaluate")
    parser.add_argument("--goal-step", type=int, default=250, help="the nerfacto step the goal compares with")
    parser.add_argument("--nerfacto-save-every", type=int, default=50,
                        help="nerfacto's checkpoint interval (every evaluated step must be a multiple of it)")
    parser.add_argument("--ours-budgets", default="30,60,120,240,480", help="our training-time budgets, seconds")
    parser.add_argument("--reuse-nerfacto", action="store_true",
                        help="read WORK/nerfacto_results.json instead of training nerfacto again")
    parser.add_argument("--only-nerfacto", action="store_true", help="train and score nerfacto only")
    parser.add_argument("--only-ours", action="store_true",
                        help="our side only (while nerfacto trains elsewhere); compared with stored nerfacto results "
                        "when there are any")
    parser.add_argument("--report", action="store_true",
                        help="train nothing: print the table from WORK/nerfacto_results.json and "
                        "WORK/ours_results.json")
    parser.add_argument("--score-existing", action="store_true",
                        help="do not train nerfacto: score the checkpoints of the run already in WORK/nerfacto_runs")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                        help="our budgets in CPU seconds of the training steps (default) or wall seconds")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of our side (nerfacto gets 1)")
    parser.add_argument("--frames", type=int, default=72, help="frames of the demo scene")
    parser.add_argument("--size", default="200x150", help="image size of the demo scene")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    work = Path(args.work).resolve()
    if args.report:
        stored = [work / "ours_results.json", work / "nerfacto_results.json"]
        missing = [str(p) for p in stored if not p.exists()]
        if missing:
            raise SystemExit(f"--report: {', '.join(missing)} missing; run the bench (or --only-nerfacto and "
                             f"--only-ours) first")
        print_report(*(json.loads(p.read_text()) for p in stored), args.goal_step)
        return 0

    import torch

    torch.set_num_threads(args.threads)
    work.mkdir(parents=True, exist_ok=True)
    width, height = (int(v) for v in args.size.lower().split("x"))
    bag = write_demo_bag(work / f"scene_nodepth_{args.frames}_{width}x{height}_seed{args.seed}.mcap", args.frames,
                         (width, height), args.seed, depth=False)
    train, held, labels = read_bag(bag, use_depth=False)
    if any(f.depth is not None for f in train + held):
        raise SystemExit(f"{bag}: has depth; expected a bag written without it")

    def log(text: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)

    stored = work / "nerfacto_results.json"
    if args.only_ours:
        nerfacto = json.loads(stored.read_text()) if stored.exists() else {"points": []}
    elif args.reuse_nerfacto:
        if not stored.exists():
            raise SystemExit(f"{stored}: no stored nerfacto results; run without --reuse-nerfacto first")
        nerfacto = json.loads(stored.read_text())
    else:
        venv = Path(args.nerfstudio_venv)
        steps = parse_list(args.nerfacto_steps, int)
        if args.score_existing:
            config = work / "nerfacto_runs" / "scene" / "nerfacto" / "run" / "config.yml"
            if not config.exists():
                raise SystemExit(f"{config}: no nerfacto run to score")
        else:
            data = work / "nerfstudio_data"
            shutil.rmtree(data, ignore_errors=True)
            export_nerfstudio(train + held, data)
            log(f"exported {len(train) + len(held)} frames to {data}")
            bad = [step for step in steps if step % args.nerfacto_save_every]
            if bad:
                raise SystemExit(f"--nerfacto-steps {bad}: not multiples of --nerfacto-save-every")
            config = train_nerfacto(venv, data, work, max(steps), log, args.nerfacto_save_every)
        nerfacto = nerfacto_results(venv, config, held, work, steps, log)
        write_json(stored, nerfacto)
    if args.only_nerfacto:
        return 0

    load_start = os.getloadavg()[0]
    points = train_and_score(train, held, labels, parse_list(args.ours_budgets), seed=args.seed, queries=False,
                             log=log, tag="ours: ", clock=args.clock)
    ours = {"points": points, "frames": len(train) + len(held), "held_out": len(held), "size": args.size,
            "threads": args.threads, "load_avg_start": load_start, "load_avg_end": os.getloadavg()[0]}
    write_json(work / "ours_results.json", ours)
    print_report(ours, nerfacto, args.goal_step)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
