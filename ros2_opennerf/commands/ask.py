"""``opennerf ask TEXT``: call the node's Query service and print one JSON line (and write the outputs with --out).

    {"success", "message", "found", "score", "num_points", "centroid": [x, y, z],
     "box_pose": {"position", "orientation"}, "box_size": [x, y, z], "max_relevancy", "level_used",
     "candidates": [{"centroid": [x, y, z], "score"}, ...]}

``success`` says the query was answered; ``found`` whether the object is in the map (``score`` against the found
threshold; when false the cloud is empty and the box zero).

With ``--out DIR``: ``cloud.ply`` (x, y, z, rgb, relevancy), ``relevancy.png`` (heat map) and ``overlay.png``.
Exit status 0 when the query succeeded, 1 when the node refused it (the JSON says why), 2 on a usage error or when
the service does not answer.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from ros2_opennerf.cli import CliError


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("text", help="what to look for, e.g. 'mug'")
    p.add_argument("--out", default=None, metavar="DIR", help="write cloud.ply, relevancy.png and overlay.png here")
    p.add_argument("--service", default="/opennerf/query", help="the Query service (default /opennerf/query)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the service and the answer")
    p.add_argument("--level", default="auto", help="auto, object, part or background")
    p.add_argument("--threshold", type=float, default=0.0, help="relevancy threshold (<= 0: the node's default)")
    p.add_argument("--negative", action="append", default=[], help="a negative phrase (repeatable)")
    p.add_argument("--max-points", type=int, default=0, help="at most this many points (0: all)")
    p.add_argument("--no-image", action="store_true", help="do not render the relevancy image")


def response_summary(res) -> dict:
    """The JSON line of a Query response."""
    p, q = res.box_pose.position, res.box_pose.orientation
    scores = list(res.candidate_scores)
    return {
        "success": bool(res.success),
        "message": res.message,
        "found": bool(res.found),
        "score": float(res.score),
        "num_points": int(res.num_points),
        "centroid": [res.centroid.x, res.centroid.y, res.centroid.z],
        "box_pose": {"position": [p.x, p.y, p.z], "orientation": [q.x, q.y, q.z, q.w]},
        "box_size": [res.box_size.x, res.box_size.y, res.box_size.z],
        "max_relevancy": float(res.max_relevancy),
        "level_used": res.level_used,
        "candidates": [{"centroid": [c.x, c.y, c.z], "score": float(s)}
                       for c, s in zip(res.candidate_centroids, scores, strict=False)],
    }


def write_outputs(res, out: Path) -> list[Path]:
    """cloud.ply always; relevancy.png and overlay.png when the response has them."""
    import msg_adapters
    from opennerf_core.outputs import heatmap, write_ply, write_png

    out.mkdir(parents=True, exist_ok=True)
    arrays = msg_adapters.pointcloud2_to_arrays(res.cloud) if res.cloud.width else None
    import numpy as np

    xyz = arrays["xyz"] if arrays else np.zeros((0, 3), np.float32)
    rgb = arrays["rgb"] if arrays and arrays["rgb"] is not None else np.zeros((len(xyz), 3), np.uint8)
    rel = arrays["relevancy"] if arrays and arrays["relevancy"] is not None else np.zeros(len(xyz), np.float32)
    written = [out / "cloud.ply"]
    write_ply(written[0], xyz, rgb, rel)
    if res.relevancy.width:
        write_png(out / "relevancy.png", heatmap(msg_adapters.image_to_numpy(res.relevancy)))
        written.append(out / "relevancy.png")
    if res.overlay.width:
        write_png(out / "overlay.png", msg_adapters.image_to_numpy(res.overlay))
        written.append(out / "overlay.png")
    return written


def run(args: argparse.Namespace) -> int:
    if not args.text.strip():
        raise CliError("TEXT is empty: expected a phrase such as 'mug'")
    if args.timeout <= 0:
        raise CliError(f"--timeout {args.timeout}: expected a value > 0")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy

    from opennerf_interfaces.srv import Query

    rclpy.init()
    node = rclpy.create_node("opennerf_ask")
    try:
        client = node.create_client(Query, args.service)
        if not client.wait_for_service(timeout_sec=args.timeout):
            raise CliError(f"service {args.service} not available after {args.timeout:g} s: is opennerf_node running "
                           f"(ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')})?")
        req = Query.Request(text=args.text, level=args.level, threshold=args.threshold, negatives=args.negative,
                            max_points=max(args.max_points, 0), render_image=not args.no_image)
        future = client.call_async(req)
        deadline = time.monotonic() + args.timeout
        while not future.done() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        if not future.done():
            raise CliError(f"service {args.service}: no answer after {args.timeout:g} s")
        res = future.result()
        print(json.dumps(response_summary(res)), flush=True)
        if args.out and res.success:
            write_outputs(res, Path(args.out))
        return 0 if res.success else 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
