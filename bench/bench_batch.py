"""``opennerf batch`` on this machine: demo-sized bags with 1 and with 2 workers, and the per-job overhead of Ray.

    python bench/bench_batch.py [--bags 4] [--frames 72] [--size 200x150] [--iters 300] [--configs 1x2,2x1]
                                [--no-eval] [--overhead-iters 20] [--out DIR]

1. Generates ``--bags`` demo scenes (``opennerf make-scene``, seeds 0..N-1).
2. Ray's own cost (a local Ray of 2 CPUs started in this process, as batch starts it): start-up, an empty task's
   round trip on a warm worker and in a fresh worker with a runtime environment (what every batch job gets:
   ``max_calls=1`` and its thread variables), and one short replay of the first bag as a batch job (a Ray task in a
   fresh worker) against the same :func:`ros2_opennerf.batch.run_replay_job` called in this process.
3. ``opennerf batch`` (the real command, a subprocess) over all bags for each ``WORKERSxTHREADS`` config: the local
   Ray gets WORKERS x THREADS CPUs and each job THREADS CPUs and torch threads, so the workers do not fight over the
   cores. Prints wall time, per-job time and the speed-up over the first config.

The numbers move with whatever else runs on the machine: report the load (printed) with them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ros2_opennerf.batch import Job, run_replay_job, start_ray  # noqa: E402  (no ray import yet: see start_ray)


def cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", *args], cwd=str(REPO), env=env, text=True,
                          capture_output=True, **kwargs)


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.1f} (1 min) / {five:.1f} (5 min) on {os.cpu_count()} CPUs"


def make_bags(root: Path, count: int, frames: int, size: str) -> list[Path]:
    bags = []
    for seed in range(count):
        path = root / f"scene{seed}.mcap"
        proc = cli("make-scene", str(path), "--seed", str(seed), "--frames", str(frames), "--size", size, "--quiet")
        if proc.returncode:
            sys.exit(proc.stderr)
        bags.append(path)
    return bags


def ray_overhead(bag: Path, root: Path, replay_options: dict) -> dict:
    """Ray's start-up, empty round trips, and one replay as a batch job vs in this process (both one thread)."""
    t0 = time.perf_counter()
    start_ray(num_cpus=2)
    import ray

    started = time.perf_counter() - t0

    @ray.remote(num_cpus=1)
    def empty():
        return None

    ray.get(empty.remote())  # a worker exists from now on
    warm = []
    for _ in range(20):
        t = time.perf_counter()
        ray.get(empty.remote())
        warm.append(time.perf_counter() - t)
    fresh_empty = ray.remote(num_cpus=1, max_calls=1, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})(
        lambda: None)
    fresh = []
    for _ in range(5):
        t = time.perf_counter()
        ray.get(fresh_empty.remote())
        fresh.append(time.perf_counter() - t)

    print(f"  local Ray start (2 CPUs, no dashboard)            {started:8.2f} s")
    print(f"  empty task round trip, warm worker (median of 20) {1e3 * statistics.median(warm):8.1f} ms")
    print(f"  empty task, fresh worker + runtime env (median 5) {1e3 * statistics.median(fresh):8.1f} ms", flush=True)
    # Ray retries a job whose worker the kernel killed for memory (a shared machine): counted and printed.
    job_task = ray.remote(num_cpus=1, max_calls=1, max_retries=3,
                          runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})(run_replay_job)
    t, submitted_at = time.perf_counter(), time.time()
    as_task = ray.get(job_task.remote(Job(str(bag), "as_task"), str(root / "overhead"), replay_options, "bag", 1))
    task_wall = time.perf_counter() - t
    # From submission until the job function runs: scheduling, a fresh worker process, its runtime environment.
    # A retried job (worker killed) shows here as a long wait.
    to_start = as_task["started_at"] - submitted_at
    ray.shutdown()

    import torch  # noqa: F401  (imports done before timing, as in a warm process)

    import opennerf_core.engine  # noqa: F401
    import ros2_opennerf.commands.replay  # noqa: F401

    t = time.perf_counter()
    in_process = run_replay_job(Job(str(bag), "in_process"), str(root / "overhead"), replay_options, "bag", 1)
    process_wall = time.perf_counter() - t
    for record in (as_task, in_process):
        if record["status"] != "done":
            sys.exit(f"overhead replay failed: {record.get('error')} (log {record.get('log')})")
    return {"ray_start_s": started, "empty_warm_ms": 1e3 * statistics.median(warm),
            "empty_fresh_worker_ms": 1e3 * statistics.median(fresh), "replay_task_s": task_wall,
            "replay_in_process_s": process_wall, "task_train_s": as_task["train_seconds"], "to_start_s": to_start,
            "task_job_s": as_task["wall_seconds"], "in_process_job_s": in_process["wall_seconds"],
            "in_process_train_s": in_process["train_seconds"]}


def run_config(bags: list[Path], out: Path, workers: int, threads: int, replay_args: list[str]) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    proc = cli("batch", *map(str, bags), "--out", str(out), "--num-cpus", str(workers * threads),
               "--cpus-per-job", str(threads), "--retries", "2", "--quiet", *replay_args)
    wall = time.perf_counter() - t
    if proc.returncode:
        sys.exit(f"batch {workers}x{threads} failed (rc {proc.returncode}):\n"
                 f"{proc.stdout[-3000:]}{proc.stderr[-3000:]}")
    records = json.loads((out / "summary.json").read_text())["sources"]
    auprc = [r["metrics"]["mean"]["auprc"] for r in records if r.get("metrics")]
    return {"workers": workers, "threads": threads, "wall_s": wall, "attempts": sum(r["attempts"] for r in records),
            "job_s": statistics.mean(r["wall_seconds"] for r in records),
            "train_s": statistics.mean(r["train_seconds"] for r in records),
            "auprc": statistics.mean(auprc) if auprc else float("nan"), "load": load()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bags", type=int, default=4)
    parser.add_argument("--frames", type=int, default=72, help="frames per bag (the demo's 72)")
    parser.add_argument("--size", default="200x150", help="image size (the demo's 200x150)")
    parser.add_argument("--iters", type=int, default=300, help="training steps per bag (the demo's 300)")
    parser.add_argument("--no-eval", action="store_true", help="skip rendering and scoring the held-out views")
    parser.add_argument("--configs", default="1x2,2x1", help="WORKERSxTHREADS, comma-separated")
    parser.add_argument("--overhead-iters", type=int, default=20, help="training steps of the overhead replay")
    parser.add_argument("--skip-overhead", action="store_true")
    parser.add_argument("--out", default=None, help="keep everything here (default: a temporary directory)")
    args = parser.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_LOCALHOST_ONLY", "1")

    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_batch_"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"bench_batch: {args.bags} bags of {args.frames} frames {args.size}, {args.iters} steps"
          f"{'' if args.no_eval else ', --eval'}; {load()}; work in {root}", flush=True)
    bags = make_bags(root, args.bags, args.frames, args.size)
    replay_args = ["--iters", str(args.iters)] + ([] if args.no_eval else ["--eval"])

    if not args.skip_overhead:
        from ros2_opennerf.commands import replay

        p = argparse.ArgumentParser()
        replay.add_parser(p)
        options = vars(p.parse_args([str(bags[0]), "--iters", str(args.overhead_iters), "--query", "mug"]))
        for dest in ("bag", "out", "quiet"):
            options.pop(dest)
        print(f"\nRay's own cost ({load()}):", flush=True)
        o = ray_overhead(bags[0], root, options)
        print(f"  replay job ({args.overhead_iters} steps) as a Ray task            {o['replay_task_s']:8.2f} s "
              f"(training {o['task_train_s']:.1f} s)")
        print(f"    of which submission -> job running (fresh worker) {o['to_start_s']:8.2f} s; job itself "
              f"{o['task_job_s']:.1f} s (imports included)")
        print(f"  the same job in this process (imports warm)        {o['replay_in_process_s']:8.2f} s "
              f"(training {o['in_process_train_s']:.1f} s); {load()}")
        overhead = o["replay_task_s"] - o["replay_in_process_s"]
        print(f"  per-job overhead of a batch job                   {overhead:8.2f} s", flush=True)

    rows = []
    for config in filter(None, args.configs.split(",")):
        workers, threads = (int(x) for x in config.lower().split("x"))
        print(f"\nbatch {workers} worker(s) x {threads} thread(s) ...", flush=True)
        rows.append(run_config(bags, root / f"batch_{workers}x{threads}", workers, threads, replay_args))
        r = rows[-1]
        print(f"  wall {r['wall_s']:.1f} s, per job {r['job_s']:.1f} s, training {r['train_s']:.1f} s; {r['load']}",
              flush=True)

    if not rows:
        return
    base = rows[0]["wall_s"]
    print(f"\n{args.bags} bags, opennerf batch on this machine ({os.cpu_count()} CPUs):")
    print(f"{'workers':>8} {'threads':>8} {'wall s':>8} {'job s':>8} {'train s':>8} {'speed-up':>9} {'AUPRC %':>8} "
          f"{'attempts':>9}")
    for r in rows:
        print(f"{r['workers']:>8} {r['threads']:>8} {r['wall_s']:>8.1f} {r['job_s']:>8.1f} {r['train_s']:>8.1f} "
              f"{base / r['wall_s']:>8.2f}x {100 * r['auprc']:>8.1f} {r['attempts']:>9}")
    print("(attempts above the number of bags: jobs were retried, e.g. killed for memory; their time is in the wall)")
    if not args.out:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
