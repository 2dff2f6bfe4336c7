"""SIGKILL the real node while it answers ``~/save_checkpoint``, again and again: the previous checkpoint always loads.

    python bench/bench_checkpoint_kill_node.py                 # 20 kills (a node start each: minutes on a CPU)
    python bench/bench_checkpoint_kill_node.py --kills 3       # a smoke run

Builds a small checkpoint (the demo scene, the simulated backend), then for each round starts ``python -m
ros2_opennerf.node`` with ``load_checkpoint`` and ``checkpoint_path`` on the same file, calls ``~/save_checkpoint``
in a loop from this process, kills the node with SIGKILL at a random moment, and loads the file here: it must load
and answer a query exactly as the first checkpoint did. Prints one row per kill. ROS: localhost only, domain 60
(``--domain``). ``tests/test_checkpoint.py`` proves the same on forked writers in seconds; this is the node itself.
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def build_checkpoint(path: Path) -> None:
    from opennerf_core.engine import Engine, EngineConfig
    from opennerf_core.field import FieldConfig
    from opennerf_core.scenes import SceneConfig, generate_frames
    from opennerf_core.training import TrainerConfig

    frames, labels = generate_frames(SceneConfig(num_frames=4, width=64, height=48))
    frames = list(frames)
    field = FieldConfig(resolution=16, color_levels=(8, 16), embed_levels=(8, 16), block_voxels=4)
    engine = Engine(EngineConfig(field=field, trainer=TrainerConfig(rays_per_step=256), device="cpu"))
    engine.set_labels(labels)
    for f in frames:
        engine.add_keyframe(f)
    engine.train(5)
    engine.save_checkpoint(str(path))


def answer(path: Path, backend) -> tuple:
    from opennerf_core.engine import Engine

    r = Engine.load_checkpoint(str(path), config_overrides={"device": "cpu"}, backend=backend).query(
        "mug", level="object", render_image=False)
    return r.level_used, r.threshold, r.points.tobytes(), r.relevancy.tobytes()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--domain", type=int, default=60, help="ROS_DOMAIN_ID (localhost only)")
    ap.add_argument("--start-timeout", type=float, default=300.0, help="seconds a node may take to offer its service")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.environ.update(ROS_DOMAIN_ID=str(args.domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                      ROS_LOCALHOST_ONLY="1", OMP_NUM_THREADS="1")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    from opennerf_core.backends.base import make_backend
    from opennerf_core.checkpoint import CHECKPOINT_FILENAME

    work = Path(tempfile.mkdtemp(prefix="ckpt_kill_"))
    target = work / CHECKPOINT_FILENAME
    build_checkpoint(target)
    backend = make_backend("simulated")
    reference = answer(target, backend)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=args.domain)
    client_node = rclpy.create_node("ckpt_kill_client", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(client_node)
    threading.Thread(target=executor.spin, daemon=True).start()
    rng = random.Random(args.seed)
    print(f"{'kill':>4} {'start s':>8} {'saves':>6} {'killed after s':>15} {'loads':>6} {'same answer':>12}")
    failures = 0
    for k in range(args.kills):
        t0 = time.perf_counter()
        # A new name each round: the killed node's service can linger in discovery for seconds.
        client = client_node.create_client(Trigger, f"/ckpt_kill_{k}/save_checkpoint")
        node = subprocess.Popen(
            [sys.executable, "-m", "ros2_opennerf.node", "--ros-args", "-r", f"__node:=ckpt_kill_{k}",
             "-p", f"load_checkpoint:={target}", "-p", f"checkpoint_path:={target}", "-p", "torch_threads:=1"],
            cwd=str(REPO), env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        if not client.wait_for_service(timeout_sec=args.start_timeout):
            node.kill()
            print(f"{k:4d} the node offered no ~/save_checkpoint within {args.start_timeout:.0f} s")
            return 1
        started = time.perf_counter() - t0
        saves, stop = [0], threading.Event()

        def call_saves(saves=saves, stop=stop, client=client):
            while not stop.is_set():
                done = threading.Event()
                future = client.call_async(Trigger.Request())
                future.add_done_callback(lambda _f, done=done: done.set())
                if done.wait(5.0) and future.result() is not None and future.result().success:
                    saves[0] += 1

        caller = threading.Thread(target=call_saves, daemon=True)
        caller.start()
        delay = rng.uniform(0.2, 2.0)
        time.sleep(delay)
        node.kill()  # SIGKILL
        node.wait()
        stop.set()
        caller.join(10.0)
        try:
            same = answer(target, backend) == reference
            loads = True
        except ValueError as exc:
            loads, same = False, False
            print(f"     {exc}")
        failures += not (loads and same)
        print(f"{k:4d} {started:8.1f} {saves[0]:6d} {delay:15.2f} {str(loads):>6} {str(same):>12}")
    executor.shutdown()
    rclpy.shutdown(context=context)
    print(f"{args.kills} kills of the node during ~/save_checkpoint: {args.kills - failures} times the previous "
          f"checkpoint loaded and answered identically; {failures} failures")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
