"""Parallel queries: 10 planner processes ask 100 queries each (a 256x192 relevancy image and the cloud, a new view
every query) while `opennerf play` streams a 640x480 bag at 30 Hz (looped) into the node, which keeps training.
Prints whether all were answered, the round-trip p50/p99 over all of them, and the training steps meanwhile.

    python bench/bench_query_clients.py [--clients 10] [--queries 100]

The planners are bench/bench_node.py's (``client_main``); the node runs in this process, spun by a
MultiThreadedExecutor with ``node.executor_threads()`` threads (its Query service is in a reentrant group).
ROS_DOMAIN_ID 77, localhost only.
"""

from __future__ import annotations

import argparse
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
from bench.bench_node import client_main, percentiles, rss_mb, table  # noqa: E402
from bench.bench_soak import write_bag  # noqa: E402
from tests.helpers_ros import Spinner, isolate_ros, wait_for  # noqa: E402

isolate_ros(77)  # after bench_node's import, which sets its own domain


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=10, help="planner processes (default 10)")
    ap.add_argument("--queries", type=int, default=100, help="queries per planner (default 100)")
    ap.add_argument("--frames", type=int, default=300, help="frames per pass of the played bag (default 300)")
    ap.add_argument("--field-resolution", type=int, default=64, help="the node's field and embed resolution "
                    "(default 64; the default 128 needs ~5 GiB)")
    ap.add_argument("--client", metavar="VIEWS_NPZ", help=argparse.SUPPRESS)  # one planner process (internal)
    args = ap.parse_args()
    if args.client:
        return client_main(args.client, args.queries)

    import rclpy
    from rclpy.parameter import Parameter

    from opennerf_core.geometry import scale_intrinsics
    from opennerf_core.scenes import SceneConfig, generate_frames
    from ros2_opennerf.node import OpenNerfNode

    tmp = tempfile.TemporaryDirectory(prefix="bench_clients_")
    bag = Path(tmp.name) / "clients.mcap"
    write_bag(bag, args.frames, rendered=30)
    frames, _ = generate_frames(SceneConfig(num_frames=12, width=640, height=480, rate_hz=30.0))
    frames = list(frames)
    views = Path(tmp.name) / "views.npz"
    np.savez(views, K=scale_intrinsics(frames[0].K, 256 / 640, 192 / 480),
             poses=np.stack([f.pose_c2w for f in frames]))

    rclpy.init()
    node = OpenNerfNode(parameter_overrides=[
        Parameter("min_keyframes", value=8), Parameter("max_keyframes", value=60), Parameter("ready_steps", value=20),
        Parameter("keyframe_queue_size", value=16), Parameter("max_pending_images", value=64),
        Parameter("sensor_queue_depth", value=60), Parameter("torch_threads", value=1),
        Parameter("worker_nice", value=0), Parameter("query_threads", value=args.clients),
        # A keyframe at most every second: the 2D stage then leaves the CPU to training between keyframes (every
        # frame of the orbit moves enough to be one, and the 2D stage goes ahead of training).
        Parameter("keyframe_min_interval_s", value=1.0), Parameter("field_resolution", value=args.field_resolution),
        Parameter("embed_resolution", value=args.field_resolution)])
    spinner = Spinner(num_threads=node.executor_threads())
    spinner.add(node)
    env = os.environ.copy()
    player = subprocess.Popen([sys.executable, "-m", "ros2_opennerf.cli", "play", str(bag), "--loop", "0", "--wait",
                               "20", "--quiet"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        print("waiting for the node to be ready (training started, ready_steps 20) ...", flush=True)
        wait_for(lambda: node.ready, 3600.0, step=1.0, what="the node to be ready")
        steps0, kf0, t0 = node.engine.step_count, len(node.engine.store), time.monotonic()
        node.query_seconds.clear()
        planners = [subprocess.Popen([sys.executable, __file__, "--client", str(views), "--queries",
                                      str(args.queries)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True) for _ in range(args.clients)]
        outs = [p.communicate(timeout=3600) for p in planners]
        wall = time.monotonic() - t0
        steps, keyframes = node.engine.step_count - steps0, len(node.engine.store)
        received = node.status()["frames_received"]
    finally:
        player.send_signal(signal.SIGINT)
        try:
            player.wait(timeout=30)
        except subprocess.TimeoutExpired:
            player.kill()
    times, failures = [], []
    for p, (out, err) in zip(planners, outs, strict=True):
        if p.returncode != 0:
            failures.append(err.strip().splitlines()[-1] if err.strip() else f"exit {p.returncode}")
            continue
        times += json.loads(out.strip().splitlines()[-1])["times"]
    p50, p99 = percentiles(times)
    a50, a99 = percentiles(a for a, _ in node.query_seconds)
    asked = args.clients * args.queries
    table(f"{args.clients} planner processes x {args.queries} queries while a 640x480 bag streams at 30 Hz "
          f"(field {args.field_resolution})", [
        ("answered", f"{len(times)} of {asked}" + (f" (failed planners: {failures})" if failures else "")),
        ("round trip p50 / p99", f"{p50:.1f} ms / {p99:.1f} ms"),
        ("engine answer p50 / p99 (in the node)", f"{a50:.1f} ms / {a99:.1f} ms"),
        ("throughput", f"{len(times) / wall:.1f} queries/s over {wall:.1f} s"),
        ("training steps meanwhile", f"{steps} ({steps / wall:.2f}/s)"),
        ("keyframes before / after", f"{kf0} / {keyframes} (images received {received})"),
        ("resident set size", f"{rss_mb():.0f} MiB"),
    ])
    spinner.shutdown()
    node.shutdown()
    rclpy.try_shutdown()
    tmp.cleanup()
    return 0 if len(times) == asked and steps > 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
