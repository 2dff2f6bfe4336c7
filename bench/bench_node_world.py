"""The live node in a growing world, driven by `opennerf play` from another process (ROS_DOMAIN_ID 54, localhost).

    python bench/bench_node_world.py explore               # explore bag (table, 4.5 m walk, desk), with depth
    python bench/bench_node_world.py explore --no-depth    # the same bag without its depth topic
    python bench/bench_node_world.py table [--no-depth]    # the demo's table-top bag, 72 frames
    python bench/bench_node_world.py memory [--no-depth]    # the explore layout 4 times along a 31 m corridor

``explore``: after the bag ends, every ``--every`` seconds for ``--minutes``, the node is asked for each desk object
(which the camera sees only in the second half of the bag) and for each first-table object; printed: found and the
distance of the answer's centroid from the object's true centroid (the mean of its surface points in every frame,
back-projected from the renderer's depth and ids), target <= 10 cm within 2 minutes of the bag's end.

``table``: the same for the demo's table-top bag and its 9 objects on the table, asked for 3 minutes after the bag
ends, an answer right within 4 cm (issue 9: without a depth topic, as right as with it within 3 minutes).

``memory``: the node's resident memory and map memory against the distance the camera has travelled, with
``max_map_memory_mb`` set low enough that the cap is reached; the map levels off at the cap while the robot drives
on. Queries (a 256x192 relevancy image and cloud of the latest view) are timed in the node's process while the
bag plays, through the Query service's callback (its snapshot policy, the answer, the response's messages and the
topics it publishes; not the DDS transport); target p99 <= 100 ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.helpers_ros import Spinner, isolate_ros, wait_for  # noqa: E402

isolate_ros(54)

import rclpy  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def true_centroids(frames) -> dict[int, np.ndarray]:
    """Object id -> mean of its surface points over every frame (back-projected ground-truth depth and ids)."""
    from opennerf_core.geometry import backproject_depth

    sums: dict[int, np.ndarray] = {}
    counts: dict[int, int] = {}
    for f in frames:
        pts, pix = backproject_depth(f.depth, f.K, f.pose_c2w, stride=2)
        ids = f.gt_objects[pix[:, 0], pix[:, 1]]
        for gid in np.unique(ids):
            if gid == 0:
                continue
            sel = ids == gid
            sums[int(gid)] = sums.get(int(gid), 0) + pts[sel].sum(axis=0)
            counts[int(gid)] = counts.get(int(gid), 0) + int(sel.sum())
    return {g: sums[g] / counts[g] for g in sums}


def start_node(overrides: list[Parameter]):
    from ros2_opennerf.node import OpenNerfNode

    spinner = Spinner()
    node = spinner.add(OpenNerfNode(parameter_overrides=[
        Parameter("min_keyframes", value=8), Parameter("max_pending_images", value=64),
        Parameter("sensor_queue_depth", value=60), Parameter("ready_steps", value=20),
        Parameter("torch_threads", value=1), *overrides]))
    return spinner, node


def play(bag: Path, rate: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ros2_opennerf.cli", "play", str(bag), "--rate", str(rate),
                             "--wait", "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ.copy())


def object_groups(layout: str, labels) -> dict[str, list[tuple[int, str]]]:
    """The objects asked for, by group: explore's desk objects and first-table objects; the table's objects."""
    from opennerf_core.scene.desk import DESK_OBJECTS

    objects = [(g, n) for g, n in sorted(labels.objects.items())
               if n not in ("desk", "table", "floor", "wall", "ceiling")]
    if layout == "table":
        return {"table": objects}
    return {"desk": [(g, n) for g, n in objects if n in DESK_OBJECTS],
            "first table": [(g, n) for g, n in objects if n not in DESK_OBJECTS]}


def run_world(args) -> dict:
    from opennerf_core.scenes import SceneConfig, generate_frames
    from ros2_opennerf.bag_writer import write_scene_bag

    layout = "table" if args.what == "table" else "explore"
    frames, labels = generate_frames(SceneConfig(layout=layout, num_frames=args.frames))
    frames = list(frames)
    truth = true_centroids(frames)
    within = args.within_cm / 100.0
    tmp = tempfile.TemporaryDirectory(prefix="bench_node_world_")
    bag = Path(tmp.name) / f"{layout}.mcap"
    bag_frames = frames if not args.no_depth else [dataclasses.replace(f, depth=None) for f in frames]
    write_scene_bag(bag, iter(bag_frames), labels, rate_hz=10.0, progress=False)
    overrides = [Parameter("depth_topic", value="")] if args.no_depth else []
    spinner, node = start_node(overrides)
    t0 = time.monotonic()
    player = play(bag, 1.0)
    out, err = player.communicate()
    if player.returncode != 0:
        raise SystemExit(f"opennerf play failed ({player.returncode}): {err[-2000:]}")
    t_end = time.monotonic()
    print(f"{layout} bag ({'no depth' if args.no_depth else 'with depth'}) played in {t_end - t0:.1f} s; "
          f"{node.status()['keyframes']} keyframes so far", flush=True)
    groups = object_groups(layout, labels)
    rows = []
    deadline = t_end + 60.0 * args.minutes
    while time.monotonic() < deadline:
        wait = t_end + args.every * (len(rows) + 1) - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        when = time.monotonic() - t_end
        answers = {}
        for group, objects in groups.items():
            for gid, name in objects:
                r = node.engine.query(name, render_image=False)
                err_m = float(np.linalg.norm(r.centroid - truth[gid])) if r.found and gid in truth else float("nan")
                answers[name] = {"found": bool(r.found), "error_m": err_m, "group": group}
        counts = {g: sum(a["found"] and a["error_m"] <= within for a in answers.values() if a["group"] == g)
                  for g in groups}
        st = node.status()
        rows.append({"after_s": when, "within_m": within, "right": counts, "answers": answers,
                     "steps": st["training_steps"], "keyframes": st["keyframes"]})
        right = ", ".join(f"{g} {counts[g]}/{len(groups[g])}" for g in groups)
        print(f"+{when:5.0f} s after the bag: {right} within {args.within_cm:g} cm; "
              f"{st['training_steps']} steps, {st['keyframes']} keyframes, map "
              f"{node.engine.map.memory_bytes() / 2**20:.0f} MB", flush=True)
    by_stamp = {f.stamp_ns: f.pose_c2w for f in frames}
    kept = [(kf.frame.pose_c2w, by_stamp.get(kf.frame.stamp_ns)) for kf in node.engine.store.keyframes]
    errors = [(np.linalg.norm(p[:3, 3] - q[:3, 3]),
               np.degrees(Rotation.from_matrix(p[:3, :3].T @ q[:3, :3]).magnitude())) for p, q in kept if q is not None]
    if errors:
        t_err, r_err = np.max(errors, axis=0)
        print(f"keyframe poses against the bag's: {len(errors)} of {len(kept)} matched by stamp, at most "
              f"{100 * t_err:.2f} cm and {r_err:.3f} deg off")
    if args.checkpoint:
        node.engine.save_checkpoint(args.checkpoint)
        print(f"the node's checkpoint: {args.checkpoint}")
    last = rows[-1]["answers"] if rows else {}
    for name, a in last.items():
        print(f"   {a['group']:12s} {name:14s} found={a['found']!s:5s} error {100 * a['error_m']:.1f} cm")
    spinner.shutdown()
    node.shutdown()
    tmp.cleanup()
    return {"layout": layout, "depth": not args.no_depth, "rows": rows}


def run_memory(args) -> dict:
    from opennerf_core.scenes import SceneConfig, generate_frames
    from ros2_opennerf.bag_writer import write_scene_bag

    frames, labels = generate_frames(SceneConfig(layout="explore", repeat=args.repeat, num_frames=args.frames))
    frames = list(frames)
    tmp = tempfile.TemporaryDirectory(prefix="bench_node_memory_")
    bag = Path(tmp.name) / "corridor.mcap"
    bag_frames = frames if not args.no_depth else [dataclasses.replace(f, depth=None) for f in frames]
    write_scene_bag(bag, iter(bag_frames), labels, rate_hz=10.0, progress=False)
    centres = np.stack([f.pose_c2w[:3, 3] for f in frames])
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    spinner, node = start_node([Parameter("max_map_memory_mb", value=float(args.cap_mb)),
                                Parameter("keyframe_queue_size", value=len(frames)),
                                *([] if args.mmap_threshold_mb is None else
                                  [Parameter("malloc_mmap_threshold_mb", value=float(args.mmap_threshold_mb))]),
                                *([Parameter("depth_topic", value="")] if args.no_depth else [])])
    samples, query_s, stop = [], [], threading.Event()

    def sample() -> None:
        import msg_adapters
        from opennerf_core.geometry import scale_intrinsics
        from opennerf_interfaces.srv import Query

        while not stop.is_set():
            store = node.engine.store
            if len(store):
                pos = store.keyframes[-1].frame.pose_c2w[:3, 3]
                dist = float(travelled[int(np.argmin(np.linalg.norm(centres - pos, axis=1)))])
                samples.append((dist, rss_mb(), node.engine.map.memory_bytes() / 2**20, len(node.engine.cloud)))
                if node.engine.model is not None:
                    f = store.keyframes[-1].frame
                    K = scale_intrinsics(f.K, 256 / f.width, 192 / f.height)
                    # The Query service's own callback: its snapshot policy (snapshot_max_age_steps), the answer,
                    # the response's messages and the ~/ topics it publishes; only the DDS transport is left out.
                    req = Query.Request(text="laptop", render_image=True,
                                        camera=msg_adapters.intrinsics_to_camera_info(K, 256, 192),
                                        view_pose=msg_adapters.matrix_to_pose(f.pose_c2w))
                    t = time.perf_counter()
                    response = node._on_query(req, Query.Response())
                    query_s.append(time.perf_counter() - t)
                    if not response.success:
                        raise SystemExit(f"bench: the node refused the query: {response.message}")
            stop.wait(1.0)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    started = time.monotonic()
    player = play(bag, 1.0)
    _, err = player.communicate()
    if player.returncode != 0:
        raise SystemExit(f"opennerf play failed ({player.returncode}): {err[-2000:]}")

    def drained() -> bool:
        c = node.counters
        done = len(node.engine.store) + c["keyframes_dropped_behind"] + c["keyframes_dropped_at_cap"]
        return node._keyframes.empty() and done >= c["keyframes_selected"]

    wait_for(drained, 3600.0, step=1.0, what="the 2D stage")
    time.sleep(5.0)
    stop.set()
    th.join()
    mmap = f", mmap threshold {node._params['malloc_mmap_threshold_mb']:g} MiB"
    print(f"\nmemory against distance travelled ({'no depth, ' if args.no_depth else ''}corridor "
          f"{travelled[-1]:.1f} m of path, cap "
          f"{args.cap_mb:.0f} MB{mmap}, {node.engine.map.evicted_blocks} blocks evicted)")
    print(f"{'distance m':>10s} {'RSS MiB':>9s} {'map MB':>8s} {'cloud pts':>10s}")
    step = max(1, len(samples) // 25)
    for dist, rss, mb, pts in samples[::step] + samples[-1:]:
        print(f"{dist:10.1f} {rss:9.0f} {mb:8.0f} {pts:10d}")
    elapsed = time.monotonic() - started
    print(f"{node.engine.step_count} training steps and {len(node.engine.store)} keyframes kept in {elapsed:.0f} s "
          f"from the bag's start to the 2D stage's end")
    q = np.asarray(query_s) * 1e3
    if q.size:
        print(f"query service callback (latest view, 256x192 image + cloud) while driving: "
              f"p50 {np.percentile(q, 50):.1f} ms, "
              f"p99 {np.percentile(q, 99):.1f} ms over {q.size} queries (target p99 <= 100 ms)")
    result = {"samples": samples, "query_ms": q.tolist(), "cap_mb": args.cap_mb,
              "evictions": node.engine.map.evictions[-5:], "path_m": float(travelled[-1]),
              "steps": node.engine.step_count, "seconds": elapsed,
              "mmap_threshold_mb": node._params["malloc_mmap_threshold_mb"]}
    spinner.shutdown()
    node.shutdown()
    tmp.cleanup()
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=("explore", "table", "memory"))
    p.add_argument("--no-depth", action="store_true", help="the bag without its depth topic")
    p.add_argument("--frames", type=int, default=0, help="frames of the bag (0: explore 120, table 72, memory 480)")
    p.add_argument("--minutes", type=float, default=0.0,
                   help="explore, table: ask for this long after the bag ends (0: explore 2, table 3)")
    p.add_argument("--every", type=float, default=20.0, help="explore, table: seconds between two rounds")
    p.add_argument("--within-cm", type=float, default=0.0,
                   help="an answer is right when its centroid is this near the object's (0: explore 10, table 4)")
    p.add_argument("--repeat", type=int, default=4, help="memory: copies of the explore layout (9 m apart)")
    p.add_argument("--cap-mb", type=float, default=1024.0, help="memory: the node's max_map_memory_mb")
    p.add_argument("--mmap-threshold-mb", type=float, default=None,
                   help="memory: the node's malloc_mmap_threshold_mb (default: the node's; 0: glibc's dynamic one)")
    p.add_argument("--checkpoint", default=None, help="explore, table: save the node's engine here at the end")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    defaults = {"explore": (120, 2.0, 10.0), "table": (72, 3.0, 4.0), "memory": (120 * args.repeat, 0.0, 0.0)}
    frames, minutes, within = defaults[args.what]
    args.frames, args.minutes = args.frames or frames, args.minutes or minutes
    args.within_cm = args.within_cm or within
    rclpy.init()
    try:
        result = run_memory(args) if args.what == "memory" else run_world(args)
    finally:
        rclpy.try_shutdown()
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
