"""Benchmarks of the live node, printed as tables (run: python bench/bench_node.py [--keyframes 300]).

1. callback latency p50/p99: 640x480 rgb8 images (with camera_info, pose, depth, gt ids) published at 30 Hz;
2. query latency p50/p99 while training runs, for a 256x192 relevancy image and its cloud (target p99 <= 100 ms);
3. keyframes per second through the 2D stage (simulated backend);
4. resident memory after N keyframes (default 300; frames are 640x480, kept at train_max_width 320).
ROS_DOMAIN_ID 53, localhost only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.helpers_ros import ScenePublisher, Spinner, call, isolate_ros, wait_for  # noqa: E402

isolate_ros(53)

import rclpy  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402


def percentiles(values) -> tuple[float, float]:
    a = np.asarray(list(values), dtype=np.float64) * 1e3
    return (float(np.percentile(a, 50)), float(np.percentile(a, 99))) if a.size else (float("nan"), float("nan"))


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=int, default=300, help="keyframes for the memory figure (default 300)")
    ap.add_argument("--queries", type=int, default=50, help="queries timed while training runs")
    ap.add_argument("--torch-threads", type=int, default=1, help="the node's torch_threads (default 1)")
    args = ap.parse_args()

    from opennerf_core.scenes import SceneConfig, generate_frames
    from opennerf_interfaces.srv import Query
    from ros2_opennerf.node import OpenNerfNode

    rclpy.init()
    spinner = Spinner()
    n = args.keyframes
    node = spinner.add(OpenNerfNode(parameter_overrides=[
        Parameter("min_keyframes", value=8), Parameter("max_keyframes", value=max(n, 2)),
        Parameter("keyframe_queue_size", value=max(n, 16)), Parameter("max_pending_images", value=64),
        Parameter("sensor_queue_depth", value=60), Parameter("ready_steps", value=20),
        Parameter("keyframe_min_translation", value=0.0), Parameter("keyframe_min_rotation_deg", value=0.0),
        # One of this machine's two cores trains; the other is left to ROS, the 2D stage and queries.
        Parameter("torch_threads", value=args.torch_threads)]))
    harness = spinner.add(rclpy.create_node("bench_harness"))
    pub = ScenePublisher(harness)
    client = harness.create_client(Query, "/opennerf/query")
    print(f"rendering {min(n, 60)} frames of 640x480 ...", flush=True)
    frames, labels = generate_frames(SceneConfig(num_frames=min(n, 60), width=640, height=480, rate_hz=30.0))
    frames = list(frames)
    wait_for(lambda: node._image_sub is not None and node._pose_sub is not None, 30.0, what="discovery")
    pub.publish_labels(labels)

    # 1 + 3: publish at 30 Hz, re-using the rendered frames with new stamps and a small pose offset each lap, until
    # n keyframes were selected (at 30 Hz on a small CPU some messages are dropped or left unmatched: the table says
    # how many) or 3n frames were sent.
    t_start = time.monotonic()
    period = 1 / 30
    sent = 0
    while node.counters["keyframes_selected"] < n and sent < 3 * n:
        f = frames[sent % len(frames)]
        lap = sent // len(frames)
        pose = f.pose_c2w.copy()
        pose[2, 3] += 0.01 * lap
        stamp = f.stamp_ns + int(lap * len(frames) * period * 1e9)
        pub.publish_frame(dataclasses.replace(f, stamp_ns=stamp, pose_c2w=pose))
        sent += 1
        delay = t_start + sent * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    t_publish = time.monotonic() - t_start
    pub.publish_pose(pose, stamp + 3_000_000_000)  # decides the last images
    t_2d = time.monotonic()

    def drained() -> bool:
        c = node.counters
        done = len(node.engine.store) + c["keyframes_dropped_behind"] + c["keyframes_dropped_at_cap"]
        return node._keyframes.empty() and done >= c["keyframes_selected"]

    wait_for(drained, 3600.0, step=1.0, what="the 2D stage")
    t_2d = time.monotonic() - t_2d
    status = node.status()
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
    ])
    table(f"memory after {len(node.engine.store)} keyframes", [
        ("resident set size", f"{rss_mb():.0f} MiB"),
        ("keyframe buffer (arrays)", f"{node.buffer.nbytes / 2**20:.0f} MiB"),
    ])

    # 2: queries while training runs.
    wait_for(lambda: node.engine.step_count > 0, 600.0, step=0.5, what="training to start")
    import msg_adapters
    from opennerf_core.geometry import scale_intrinsics

    K = scale_intrinsics(frames[0].K, 256 / 640, 192 / 480)
    req = Query.Request(text="mug", render_image=True,
                        camera=msg_adapters.intrinsics_to_camera_info(K, 256, 192),
                        view_pose=msg_adapters.matrix_to_pose(frames[0].pose_c2w))
    node.set_parameters([Parameter("snapshot_max_age_steps", value=25)])
    times, steps0 = [], node.engine.step_count
    for _ in range(args.queries):
        t0 = time.perf_counter()
        res = call(client, req)
        times.append(time.perf_counter() - t0)
        assert res.success, res.message
    q50, q99 = percentiles(times)
    table("query while training (256x192 relevancy image + cloud, service round trip)", [
        ("p50 / p99", f"{q50:.1f} ms / {q99:.1f} ms (target p99 <= 100 ms)"),
        ("training steps during the queries", f"{node.engine.step_count - steps0}"),
        ("points returned (last)", f"{res.num_points}"),
    ])
    spinner.shutdown()
    node.shutdown()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
