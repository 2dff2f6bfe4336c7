"""Benchmarks of the live node, printed as tables (run: python bench/bench_node.py [--keyframes 300]).

1. callback latency p50/p99: 640x480 rgb8 images (with camera_info, pose, depth, gt ids) at 30 Hz, played from a bag
   by `opennerf play` in another process (as a camera driver publishes), and how many of them the node received;
2. query latency p50/p99 while training runs, for a 256x192 relevancy image and its cloud (target p99 <= 100 ms),
   asked by a planner in another process;
3. keyframes per second through the 2D stage (simulated backend);
4. resident memory after N keyframes (default 300; frames are 640x480, kept at train_max_width 320).
ROS_DOMAIN_ID 53, localhost only.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.helpers_ros import Spinner, isolate_ros, wait_for  # noqa: E402

isolate_ros(53)

import rclpy  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402


def percentiles(values) -> tuple[float, float]:
    a = np.asarray(list(values), dtype=np.float64) * 1e3
    return (float(np.percentile(a, 50)), float(np.percentile(a, 99))) if a.size else (float("nan"), float("nan"))


def cpu_steal() -> tuple[float, float]:
    """(total, stolen) CPU seconds of this machine so far (/proc/stat; the hypervisor's share in a VM)."""
    try:
        fields = [float(x) for x in open("/proc/stat").readline().split()[1:]]
    except OSError:
        return 0.0, 0.0
    hz = os.sysconf("SC_CLK_TCK")
    return sum(fields[:8]) / hz, (fields[7] if len(fields) > 7 else 0.0) / hz


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def table(title: str, rows: list[tuple[str, str]]) -> None:
    width = max(len(r[0]) for r in rows)
    print(f"\n{title}\n" + "-" * (width + 24))
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


TEXTS = ["mug", "bowl", "book", "traffic cone", "soccer ball", "toy car", "apple", "donut"]


def client_main(views_file: str, queries: int) -> int:
    """A planner in its own process: ``queries`` Query calls (texts cycle, view i from the .npz: K [3, 3] of a
    256x192 camera and poses [M, 4, 4]); prints one JSON line with each call's round-trip seconds."""
    import msg_adapters
    from opennerf_interfaces.srv import Query

    data = np.load(views_file)
    K, poses = data["K"], data["poses"]
    rclpy.init()
    node = rclpy.create_node("bench_planner")
    client = node.create_client(Query, "/opennerf/query")
    if not client.wait_for_service(timeout_sec=60.0):
        raise SystemExit("bench planner: /opennerf/query is not available")
    camera = msg_adapters.intrinsics_to_camera_info(K, 256, 192)
    times, last = [], None
    for i in range(queries):
        req = Query.Request(text=TEXTS[i % len(TEXTS)], render_image=True, camera=camera,
                            view_pose=msg_adapters.matrix_to_pose(poses[i % len(poses)]))
        t0 = time.perf_counter()
        future = client.call_async(req)
        rclpy.spin_until_future_complete(node, future, timeout_sec=60.0)
        times.append(time.perf_counter() - t0)
        last = future.result()
        if last is None or not last.success:
            raise SystemExit(f"bench planner: query {i} failed: {last.message if last else 'no response'}")
    print(json.dumps({"times": times, "num_points": int(last.num_points)}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=int, default=300, help="keyframes for the memory figure (default 300)")
    ap.add_argument("--queries", type=int, default=200, help="queries timed per case while training runs")
    ap.add_argument("--frames", type=int, default=0, help="frames in the played bag (default: --keyframes)")
    ap.add_argument("--torch-threads", type=int, default=1, help="the node's torch_threads (default 1)")
    ap.add_argument("--switch-interval-ms", type=float, default=0.5,
                    help="the node's python_switch_interval_ms (default 0.5; 0: Python's 5 ms)")
    ap.add_argument("--client", metavar="VIEWS_NPZ", help=argparse.SUPPRESS)  # the planner process (internal)
    args = ap.parse_args()
    if args.client:
        return client_main(args.client, args.queries)

    from opennerf_core.scenes import SceneConfig, generate_frames
    from ros2_opennerf.bag_writer import write_scene_bag
    from ros2_opennerf.node import OpenNerfNode

    n = args.keyframes
    n_frames = args.frames or n
    print(f"rendering {min(n_frames, 60)} frames of 640x480 ...", flush=True)
    frames, labels = generate_frames(SceneConfig(num_frames=min(n_frames, 60), width=640, height=480, rate_hz=30.0))
    frames = list(frames)

    def laps():
        """The rendered frames again and again, each lap 1 cm higher (so every frame is a new keyframe)."""
        for i in range(n_frames):
            f = frames[i % len(frames)]
            pose = f.pose_c2w.copy()
            pose[2, 3] += 0.01 * (i // len(frames))
            yield dataclasses.replace(f, index=i, pose_c2w=pose)

    tmp = tempfile.TemporaryDirectory(prefix="bench_node_")
    bag = Path(tmp.name) / "bench.mcap"
    print(f"writing {n_frames} frames at 30 Hz to {bag} ...", flush=True)
    write_scene_bag(bag, laps(), labels, rate_hz=30.0, progress=False)

    rclpy.init()
    spinner = Spinner()
    node = spinner.add(OpenNerfNode(parameter_overrides=[
        Parameter("min_keyframes", value=8), Parameter("max_keyframes", value=max(n, 2)),
        Parameter("keyframe_queue_size", value=max(n_frames, 16)), Parameter("max_pending_images", value=64),
        Parameter("sensor_queue_depth", value=60), Parameter("ready_steps", value=20),
        Parameter("keyframe_min_translation", value=0.0), Parameter("keyframe_min_rotation_deg", value=0.0),
        # One of this machine's two cores trains; the other is left to ROS, the 2D stage and queries.
        Parameter("torch_threads", value=args.torch_threads),
        Parameter("python_switch_interval_ms", value=float(args.switch_interval_ms))]))

    # 1 + 3: a separate process plays the bag in real time (as a camera driver would publish: its own process, so
    # the node's process holds only the node).
    print("playing the bag with `opennerf play` (another process) ...", flush=True)
    t_start = time.monotonic()
    player = subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", "play", str(bag), "--rate", "1.0",
                             "--wait", "20"], capture_output=True, text=True, env=os.environ.copy(), check=False)
    t_publish = time.monotonic() - t_start
    if player.returncode != 0:
        print(player.stdout, player.stderr, file=sys.stderr)
        raise SystemExit(f"opennerf play failed with exit code {player.returncode}")

    def drained() -> bool:
        c = node.counters
        done = len(node.engine.store) + c["keyframes_dropped_behind"] + c["keyframes_dropped_at_cap"]
        return node._keyframes.empty() and done >= c["keyframes_selected"]

    t_2d = time.monotonic()
    wait_for(drained, 3600.0, step=1.0, what="the 2D stage")
    t_2d = time.monotonic() - t_2d
    status = node.status()
    sent = n_frames
    cb50, cb99 = percentiles(node.callback_seconds)
    kf = np.asarray(node.keyframe_seconds)
    table("ingestion (640x480 rgb8 + depth + gt ids at 30 Hz)", [
        ("frames sent / received / assembled", f"{sent} / {status['frames_received']} / "
                                               f"{status['frames_assembled']} in {t_publish:.1f} s"),
        ("left unmatched (reason: count)", json.dumps(status["dropped"])),
        ("keyframes selected / dropped behind", f"{status['keyframes_selected']} / "
                                                f"{node.counters['keyframes_dropped_behind']}"),
        ("image callback p50 / p99", f"{cb50:.2f} ms / {cb99:.2f} ms ({len(node.callback_seconds)} images)"),
        ("keyframes through the 2D stage", f"{len(kf)}"),
        ("2D stage per keyframe (mean)", f"{kf.mean() * 1e3:.0f} ms -> {1 / kf.mean():.2f} keyframes/s"),
        ("2D stage still busy after the bag ended", f"{t_2d:.1f} s"),
    ])
    table(f"memory after {len(node.engine.store)} keyframes", [
        ("resident set size", f"{rss_mb():.0f} MiB"),
        ("keyframe buffer (arrays)", f"{node.buffer.nbytes / 2**20:.0f} MiB"),
    ])

    # 2: queries while training runs.
    wait_for(lambda: node.engine.step_count > 0, 600.0, step=0.5, what="training to start")
    from opennerf_core.geometry import scale_intrinsics

    K = scale_intrinsics(frames[0].K, 256 / 640, 192 / 480)

    def timed_queries(poses: np.ndarray) -> tuple[list[float], int, int, list[tuple[float, float]]]:
        """The planner process asks; returns its round trips, the training steps meanwhile, the last cloud's size
        and the node's (answer, callback) seconds of each query."""
        views = Path(tmp.name) / "views.npz"
        np.savez(views, K=K, poses=np.asarray(poses))
        steps0 = node.engine.step_count
        node.query_seconds.clear()
        proc = subprocess.run([sys.executable, __file__, "--client", str(views), "--queries", str(args.queries)],
                              capture_output=True, text=True, env=os.environ.copy(), check=False)
        if proc.returncode != 0:
            raise SystemExit(f"the planner process failed:\n{proc.stderr[-3000:]}")
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        return out["times"], node.engine.step_count - steps0, out["num_points"], list(node.query_seconds)

    s0, t_idle = node.engine.step_count, time.monotonic()
    time.sleep(10.0)
    idle_rate = (node.engine.step_count - s0) / (time.monotonic() - t_idle)
    gc_pauses: list[float] = []
    gc_started: list[float] = []

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            gc_started[:] = [time.perf_counter()]
        elif gc_started:
            gc_pauses.append(time.perf_counter() - gc_started[0])

    gc.callbacks.append(on_gc)
    steal0 = cpu_steal()
    same, steps_same, _, inside_same = timed_queries(np.stack([frames[0].pose_c2w]))
    moving, steps_moving, returned, inside_moving = timed_queries(
        np.stack([frames[(7 * i + 3) % len(frames)].pose_c2w for i in range(len(frames))]))
    gc.callbacks.remove(on_gc)
    steal1 = cpu_steal()
    rows = [("training steps per second without queries", f"{idle_rate:.2f}")]
    for name, times, steps, parts in (("one view, texts vary", same, steps_same, inside_same),
                                      ("a new view every query", moving, steps_moving, inside_moving)):
        q50, q99 = percentiles(times)
        slowest = ", ".join(f"{t * 1e3:.0f}" for t in sorted(times)[-3:][::-1])
        rate = steps / max(sum(times), 1e-9)
        rows.append((f"{name}: p50 / p99", f"{q50:.1f} ms / {q99:.1f} ms (slowest {slowest} ms; {steps} training "
                                           f"steps meanwhile, {rate:.2f}/s)"))
        a50, a99 = percentiles(p[0] for p in parts)
        c50, c99 = percentiles(p[1] for p in parts)
        rows.append(("  of it: engine answer / whole callback", f"p50 {a50:.1f} / {c50:.1f} ms, p99 {a99:.1f} / "
                                                              f"{c99:.1f} ms"))
    total, stolen = (b - a for a, b in zip(steal0, steal1))
    rows.append(("CPU time stolen by the hypervisor while querying", f"{100 * stolen / max(total, 1e-9):.2f} %"))
    rows.append(("Python GC pauses while querying", f"{len(gc_pauses)}, longest "
                                                    f"{max(gc_pauses, default=0.0) * 1e3:.1f} ms"))
    rows += [("target", "p99 <= 100 ms"), ("surface points / returned (last)",
                                           f"{len(node.engine.snapshot().points)} / {returned}")]
    table("query while training (256x192 relevancy image + cloud, round trip from a planner process)", rows)
    spinner.shutdown()
    node.shutdown()
    rclpy.try_shutdown()
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
