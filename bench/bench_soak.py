"""Soak: the node at its keyframe cap for a long run, while `opennerf play --loop 0` streams a 640x480 bag at 30 Hz
round and round and a planner asks a query every few seconds. Resident memory of the node's process is sampled;
the verdict is whether it stays flat within 5 % over the last 20 minutes (printed as a table; a PNG plot as well
when matplotlib is installed).

    python bench/bench_soak.py --minutes 32 [--cap 24] [--compressed] [--no-depth] [--plot soak.png]

The node runs as its own process (``python -m ros2_opennerf.node``), as on a robot; so does the player. ROS_DOMAIN_ID
71, localhost only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_node import table  # noqa: E402
from tests.helpers_ros import isolate_ros  # noqa: E402

isolate_ros(71)

WINDOW_MIN = 20.0
"""Minutes at the end of the run over which memory must be flat."""
TOLERANCE = 0.05
"""Flat: (max - min) / min of the resident set size over the window at most this."""


def process_memory_mb(pid: int) -> dict[str, float]:
    """VmRSS and its parts (RssAnon: the process's own heap; RssFile: mapped files; RssShmem: shared memory, such
    as the middleware's shared-memory transport segments), MiB."""
    out = dict.fromkeys(("VmRSS", "RssAnon", "RssFile", "RssShmem"), float("nan"))
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key = line.split(":")[0]
            if key in out:
                out[key] = int(line.split()[1]) / 1024
    return out


def write_bag(path: Path, frames_in_bag: int, rendered: int = 60, compressed: bool = False,
              depth: bool = True) -> None:
    """``frames_in_bag`` 640x480 frames at 30 Hz: ``rendered`` views of the demo orbit, then again 1 cm higher;
    ``compressed``: JPEG images; ``depth=False``: no depth topic (the field's surfaces come from triangulation and
    its own rendered depth)."""
    from opennerf_core.scenes import SceneConfig, generate_frames
    from ros2_opennerf.bag_writer import write_scene_bag

    rendered = min(frames_in_bag, rendered)
    print(f"rendering {rendered} frames of 640x480 ...", flush=True)
    frames, labels = generate_frames(SceneConfig(num_frames=rendered, width=640, height=480, rate_hz=30.0))
    frames = list(frames)

    def laps():
        # The rendered orbit again, each lap 1 cm higher, so one pass of the bag holds distinct keyframes.
        for i in range(frames_in_bag):
            f = frames[i % len(frames)]
            pose = f.pose_c2w.copy()
            pose[2, 3] += 0.01 * (i // len(frames))
            yield dataclasses.replace(f, index=i, pose_c2w=pose)

    write_scene_bag(path, laps(), labels, rate_hz=30.0, progress=False, compressed=compressed, depth=depth)


def flatness(samples: list[dict], window_s: float) -> tuple[float, float, float, int]:
    """(min, max, (max - min) / min) of the RSS over the last ``window_s`` seconds, and the samples in it."""
    end = samples[-1]["t"]
    rss = np.array([s["rss_mb"] for s in samples if s["t"] >= end - window_s])
    return float(rss.min()), float(rss.max()), float((rss.max() - rss.min()) / rss.min()), int(rss.size)


def plot(samples: list[dict], path: str, window_s: float) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    t = np.array([s["t"] for s in samples]) / 60
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, [s["rss_mb"] for s in samples], label="node RSS (MiB)")
    ax.axvspan(t[-1] - window_s / 60, t[-1], alpha=0.15, label="flatness window")
    ax2 = ax.twinx()
    ax2.plot(t, [s["keyframes"] for s in samples], color="tab:orange", label="keyframes")
    ax.set_xlabel("minutes")
    ax.set_ylabel("MiB")
    ax2.set_ylabel("keyframes")
    fig.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=32.0, help="length of the run (default 32; at least 30)")
    ap.add_argument("--cap", type=int, default=24, help="the node's max_keyframes (default 24)")
    ap.add_argument("--field-resolution", type=int, default=64, help="the node's field and embed resolution "
                    "(default 64: the default 128 needs ~5 GiB, more than a shared machine may have)")
    ap.add_argument("--train-max-width", type=int, default=160, help="the node's train_max_width (default 160)")
    ap.add_argument("--worker-nice", type=int, default=0,
                    help="the node's worker_nice (default 0: on a CPU shared with other work, niced workers starve)")
    ap.add_argument("--map-cap-mb", type=float, default=1024.0,
                    help="the node's max_map_memory_mb (default 1024, where the map levels off near 400 MB: each "
                         "lap of the bag is 1 cm higher, as a drifting pose would be, and one pass of the bag holds 5 "
                         "laps; a smaller cap, e.g. 384, keeps the map evicting all run long)")
    ap.add_argument("--arena-max", type=int, default=2,
                    help="the node's malloc_arena_max (default 2, the node's default; 0: glibc's 8 per core)")
    ap.add_argument("--heap-trim-s", type=float, default=0.0,
                    help="the node's heap_trim_period_s (default 0, the node's default: never trim)")
    ap.add_argument("--frames", type=int, default=300, help="frames per pass of the bag (default 300, 10 s)")
    ap.add_argument("--compressed", action="store_true", help="JPEG images (sensor_msgs/CompressedImage)")
    ap.add_argument("--no-depth", action="store_true", help="a bag without a depth topic (RGB only)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="seconds between samples (default 10)")
    ap.add_argument("--query-s", type=float, default=5.0, help="seconds between the planner's queries (default 5)")
    ap.add_argument("--plot", default="", help="also write a PNG plot here (needs matplotlib)")
    ap.add_argument("--node-log", default="", help="write the node's log here (default: a temporary file)")
    args = ap.parse_args()

    import rclpy
    from std_msgs.msg import String

    from opennerf_interfaces.srv import Query

    tmp = tempfile.TemporaryDirectory(prefix="bench_soak_")
    bag = Path(tmp.name) / "soak.mcap"
    write_bag(bag, args.frames, compressed=args.compressed, depth=not args.no_depth)
    env = os.environ.copy()
    params = dict(min_keyframes=8, max_keyframes=args.cap, keyframe_queue_size=16, max_pending_images=64,
                  sensor_queue_depth=60, ready_steps=20, torch_threads=1, worker_nice=args.worker_nice,
                  field_resolution=args.field_resolution, embed_resolution=args.field_resolution,
                  train_max_width=args.train_max_width, max_map_memory_mb=args.map_cap_mb,
                  malloc_arena_max=args.arena_max, heap_trim_period_s=args.heap_trim_s)
    cmd = [sys.executable, "-m", "ros2_opennerf.node", "--ros-args"]
    for k, v in params.items():
        cmd += ["-p", f"{k}:={v}"]
    log_path = Path(args.node_log or Path(tmp.name) / "node.log")
    node_log = open(log_path, "w")  # noqa: SIM115 - closed at the end
    node = subprocess.Popen(cmd, env=env, stdout=node_log, stderr=subprocess.STDOUT, text=True)
    player = None
    rclpy.init()
    harness = rclpy.create_node("soak_harness")
    latest: dict = {}
    harness.create_subscription(String, "/opennerf/status", lambda m: latest.update(json.loads(m.data)), 10)
    client = harness.create_client(Query, "/opennerf/query")
    samples: list[dict] = []
    answered = failed = 0
    try:
        if not client.wait_for_service(timeout_sec=120.0):
            raise SystemExit("the node's /opennerf/query did not come up")
        player = subprocess.Popen([sys.executable, "-m", "ros2_opennerf.cli", "play", str(bag), "--loop", "0",
                                   "--wait", "20", "--quiet"], env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)
        t0 = time.monotonic()
        next_sample = next_query = t0
        texts = ["mug", "bowl", "book", "traffic cone", "soccer ball"]
        print(f"soak: {args.minutes:g} minutes, keyframe cap {args.cap}; a sample every {args.sample_s:g} s",
              flush=True)
        print(f"{'min':>6} {'RSS MiB':>8} {'anon':>6} {'shmem':>6} {'map MiB':>8} {'reserved':>8} {'cloud':>7} "
              f"{'keyframes':>9} {'dropped':>8} {'steps':>7} {'queries':>7} {'rejected':>8}", flush=True)
        while time.monotonic() - t0 < args.minutes * 60:
            rclpy.spin_once(harness, timeout_sec=0.2)
            now = time.monotonic()
            if node.poll() is not None:
                raise SystemExit(f"the node exited with {node.returncode}:\n{log_path.read_text()[-3000:]}")
            if player.poll() is not None:
                raise SystemExit(f"opennerf play exited with {player.returncode}:\n{player.stderr.read()[-3000:]}")
            asked = False  # whether this iteration's sample follows a query's answer at once
            if now >= next_query and latest.get("ready"):
                next_query, asked = now + args.query_s, True
                future = client.call_async(Query.Request(text=texts[answered % len(texts)], render_image=True))
                rclpy.spin_until_future_complete(harness, future, timeout_sec=60.0)
                res = future.result()
                answered, failed = (answered + 1, failed) if res is not None and res.success else (answered,
                                                                                                   failed + 1)
            if now >= next_sample:
                next_sample = now + args.sample_s
                mem = process_memory_mb(node.pid)
                s = dict(t=now - t0, rss_mb=mem["VmRSS"], anon_mb=mem["RssAnon"], shmem_mb=mem["RssShmem"],
                         after_query=asked, map_mb=latest.get("map_memory_mb", 0.0),
                         reserved_mb=latest.get("map_reserved_mb", 0.0), cloud=latest.get("map_points", 0),
                         keyframes=latest.get("keyframes", 0),
                         dropped=latest.get("keyframes_dropped", 0), steps=latest.get("training_steps", 0),
                         queries=answered, rejected=sum(latest.get("rejected", {}).values()))
                samples.append(s)
                print(f"{s['t'] / 60:6.1f} {s['rss_mb']:8.0f} {s['anon_mb']:6.0f} {s['shmem_mb']:6.0f} "
                      f"{s['map_mb']:8.0f} {s['reserved_mb']:8.0f} {s['cloud']:7d} {s['keyframes']:9d} "
                      f"{s['dropped']:8d} {s['steps']:7d} {s['queries']:7d} {s['rejected']:8d}"
                      + (" q" if asked else ""), flush=True)
    finally:
        for proc in (player, node):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
        harness.destroy_node()
        rclpy.try_shutdown()
        node_log.close()
        if not args.node_log:
            tmp.cleanup()

    window = min(WINDOW_MIN * 60, samples[-1]["t"])
    lo, hi, spread, n = flatness(samples, window)
    at_cap = [s for s in samples if s["t"] >= samples[-1]["t"] - window]
    rows = [
        ("run", f"{samples[-1]['t'] / 60:.1f} min, keyframe cap {args.cap}, map cap {args.map_cap_mb:g} MB, 640x480 "
                f"{'JPEG' if args.compressed else 'raw'} images {'without' if args.no_depth else 'with'} depth "
                f"at 30 Hz looped, field {args.field_resolution}, keyframes at {args.train_max_width} px wide, "
                f"malloc arenas {args.arena_max or 'glibc default'}, heap trim every "
                f"{f'{args.heap_trim_s:g} s' if args.heap_trim_s > 0 else '(never)'}"),
        ("map / reserved MiB over the window (min - max)",
         f"{min(s['map_mb'] for s in at_cap):.0f} - {max(s['map_mb'] for s in at_cap):.0f} / "
         f"{min(s['reserved_mb'] for s in at_cap):.0f} - {max(s['reserved_mb'] for s in at_cap):.0f}"),
        ("keyframes over the window (min / max)", f"{min(s['keyframes'] for s in at_cap)} / "
                                                  f"{max(s['keyframes'] for s in at_cap)}"),
        ("training steps over the window", f"{at_cap[0]['steps']} -> {at_cap[-1]['steps']}"),
        ("queries answered / failed", f"{answered} / {failed}"),
        ("inputs rejected (reason: count, last status)", json.dumps(latest.get("rejected", {}))),
        (f"RSS over the last {window / 60:.0f} min ({n} samples)", f"min {lo:.0f} MiB, max {hi:.0f} MiB, "
                                                                   f"spread {100 * spread:.1f} %"),
        ("RSS 5th - 95th percentile over the window", "{:.0f} - {:.0f} MiB".format(
            *np.percentile([s["rss_mb"] for s in at_cap], [5, 95]))),
        ("RSS first / last sample of the window", f"{at_cap[0]['rss_mb']:.0f} / {at_cap[-1]['rss_mb']:.0f} MiB"),
        ("verdict", f"{'flat' if spread <= TOLERANCE else 'NOT flat'} (tolerance {100 * TOLERANCE:.0f} %)"),
    ]
    table("soak at the keyframe cap", rows)
    if args.plot:
        print(f"plot: {args.plot}" if plot(samples, args.plot, window) else "plot: matplotlib is not installed")
    return 0 if spread <= TOLERANCE else 1


if __name__ == "__main__":
    raise SystemExit(main())
