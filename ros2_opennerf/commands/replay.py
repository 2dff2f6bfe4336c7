"""``opennerf replay BAG``: train on a recorded bag and answer queries offline, with metrics on held-out views."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ros2_opennerf.cli import CliError


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="an .mcap or .db3 file, a rosbag2 directory (metadata.yaml + files), or a folder: "
                   "images (directly or in images/), transforms.json, or a COLMAP model (see --poses)")
    p.add_argument("--image-topic", default="/camera/image_raw", help="Image or CompressedImage topic")
    p.add_argument("--camera-info-topic", default="/camera/camera_info", help="CameraInfo topic")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pose-topic", default=None, help="PoseStamped or Odometry of the camera (default /camera/pose)")
    g.add_argument("--fixed-frame", default=None, help="take poses from /tf, expressed in this frame")
    p.add_argument("--depth-topic", default=None,
                   help="depth Image topic (default /camera/depth, used when the bag has it; '' for none)")
    p.add_argument("--gt-depth-topic", default=None,
                   help="ground-truth depth for the simulated backend's viewing-angle and occlusion effects only, "
                   "never trained on (default /opennerf/gt/depth, used when the bag has it; e.g. /camera/depth with "
                   "--depth-topic '' trains without depth while the 2D models are simulated with the scene's 3D)")
    p.add_argument("--slop", type=float, default=0.02, help="stamp matching tolerance, seconds")
    p.add_argument("--holdout-every", type=int, default=8, help="hold out every K-th frame for evaluation")
    p.add_argument("--iters", type=int, default=None, help="training steps (default: the config's, 600)")
    p.add_argument("--time-budget", type=float, default=None, help="stop training after this many seconds")
    p.add_argument("--query", action="append", default=[], metavar="TEXT", help="a query (repeatable)")
    p.add_argument("--eval", action="store_true", help="write metrics.json on held-out views")
    p.add_argument("--query-gt", action="append", default=[], metavar="TEXT=ID[,ID...]",
                   help="ground truth of a query: ids or label names (repeatable)")
    p.add_argument("--no-integration", action="store_true",
                   help="the paper's ablation: distil each view's own embeddings, no fusion")
    p.add_argument("--no-stereo", action="store_true",
                   help="without depth, train on the triangulated points' depth alone, not also on the stereo depth "
                   "between them (EngineConfig.stereo_depth)")
    p.add_argument("--no-bounding-planes", action="store_true",
                   help="without depth, give no mask that lies on a bounding plane (a floor, a wall) the plane's "
                   "depth (EngineConfig.plane_target_weight 0)")
    p.add_argument("--no-centering", action="store_true",
                   help="fuse and distil the raw embeddings, as the paper does, not the embeddings minus their "
                   "model's mean (the default; see KnowledgeConfig.center_embeddings)")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="real models directory (ONNX, see `opennerf models`); default: the simulated backend")
    p.add_argument("--backend-option", action="append", default=[], metavar="KEY=JSON",
                   help="an option of the 2D backend's factory, e.g. 'proposer_options={\"points_per_side\": 8}' "
                   "(onnx) or drop_prob=0 (simulated); repeatable")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--max-frames", type=int, default=None, help="use at most this many frames of the bag")
    from ros2_opennerf.commands.replay_sources import add_pose_arguments

    add_pose_arguments(p)  # --poses topic|colmap|colmap:DIR, --sfm-max-size, --sfm-matching
    p.add_argument("--seed", type=int, default=0, help="seed of sampling and the simulated backend")
    p.add_argument("--knowledge-max-width", type=int, default=None, metavar="PX",
                   help="the 2D stage (proposals, masks, crops, tracking) runs at up to this width (default 640; "
                        "training at 320)")
    p.add_argument("--max-map-memory-mb", type=float, default=None, metavar="MB",
                   help="cap on the map's block memory; at the cap the least recently observed regions are dropped "
                        "(default: MapConfig's, 3072; 0: no cap)")
    p.add_argument("--out", default="runs/replay", help="output directory")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _refined_poses(engine, train_frames: list, held_out: list, out: Path, progress: bool) -> list:
    """Align the held-out views to the field (:func:`opennerf_core.evaluation.aligned_frame`), rewrite
    OUT/trajectory.tum with the poses as refined, print how far they moved; returns the aligned held-out frames."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from opennerf_core.evaluation import aligned_frame
    from ros2_opennerf.commands.replay_sources import write_trajectory

    iterator = held_out
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(held_out, desc="aligning held-out views", unit="view", dynamic_ncols=True)
    aligned = [aligned_frame(engine, f)[0] for f in iterator]
    learnt = {kf.frame.index: kf.frame for kf in engine.store.keyframes}
    refined = [learnt.get(f.index, f) for f in train_frames]
    for label, before, after in (("training frames", train_frames, refined), ("held-out views", held_out, aligned)):
        if not before:
            continue
        a = np.stack([f.pose_c2w for f in before])
        b = np.stack([f.pose_c2w for f in after])
        rot = np.degrees(Rotation.from_matrix(np.swapaxes(a[:, :3, :3], 1, 2) @ b[:, :3, :3]).magnitude())
        move = np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)
        print(f"pose refinement, {label}: moved by {rot.mean():.2f} deg (max {rot.max():.2f}) and "
              f"{move.mean():.4f} (max {move.max():.4f}) on average", flush=True)
    write_trajectory(out, refined + aligned)
    return aligned


def run(args: argparse.Namespace) -> int:
    # Heavy imports only now: `opennerf --help` stays fast.
    from opennerf_core.answers import answer_json
    from opennerf_core.checkpoint import CHECKPOINT_FILENAME
    from opennerf_core.engine import Engine, EngineConfig
    from opennerf_core.evaluation import (
        QuerySpec,
        default_queries,
        evaluate,
        held_out_views,
        parse_query_gt,
        write_query_result,
    )
    from opennerf_core.image_quality import format_view_quality
    from opennerf_core.knowledge import KnowledgeConfig
    from opennerf_core.outputs import write_json
    from ros2_opennerf.bags import BagError
    from ros2_opennerf.commands.replay_sources import refine_poses, replay_source, write_trajectory
    from ros2_opennerf.frames import TopicConfig
    from ros2_opennerf.reporting import print_metrics_table

    if args.holdout_every < 2:
        raise CliError(f"--holdout-every {args.holdout_every}: expected at least 2")
    out = Path(args.out)
    # A topic named on the command line must be in the bag; only the defaults fall back (pose -> /tf) or are optional.
    explicit = {name for name, value in (("pose_topic", args.pose_topic), ("depth_topic", args.depth_topic),
                                         ("gt_depth_topic", args.gt_depth_topic)) if value}
    topics = TopicConfig(
        image_topic=args.image_topic,
        camera_info_topic=args.camera_info_topic,
        pose_topic=args.pose_topic if args.fixed_frame is None else None,
        fixed_frame=args.fixed_frame,
        depth_topic=TopicConfig.depth_topic if args.depth_topic is None else (args.depth_topic or None),
        gt_depth_topic=TopicConfig.gt_depth_topic if args.gt_depth_topic is None else (args.gt_depth_topic or None),
        slop_s=args.slop,
        explicit=frozenset(explicit),
    )
    if args.pose_topic is None and args.fixed_frame is None:
        topics.pose_topic = TopicConfig.pose_topic
    config = EngineConfig(
        device=args.device, seed=args.seed, knowledge=KnowledgeConfig(integration=not args.no_integration,
                                                                center_embeddings=not args.no_centering),
        stereo_depth=not args.no_stereo,
    )
    if args.no_bounding_planes:
        config.plane_target_weight = 0.0
    if args.models:
        config.backend = "onnx"
        config.backend_options = {"models_dir": args.models}
    config.backend_options.update(_backend_options(args.backend_option))
    if args.knowledge_max_width is not None:
        if args.knowledge_max_width < 16:
            raise CliError(f"--knowledge-max-width {args.knowledge_max_width}: expected at least 16 pixels")
        config.knowledge_max_width = args.knowledge_max_width
    if args.max_map_memory_mb is not None:
        if args.max_map_memory_mb < 0:
            raise CliError(f"--max-map-memory-mb {args.max_map_memory_mb}: expected 0 (no cap) or a positive size")
        config.map.max_map_memory_mb = args.max_map_memory_mb
    if args.iters is not None:
        if args.iters < 1:
            raise CliError(f"--iters {args.iters}: expected at least 1")
    iters = args.iters or 600
    mode = "without integration" if args.no_integration else "with integration"
    mode += ", raw embeddings" if args.no_centering else ", centred embeddings"
    backend_name = "onnx models" if args.models else "simulated"
    print(f"replay {args.bag}: {backend_name} 2D backend, {mode}, every {args.holdout_every}th frame held out")

    try:
        source, frames_in = replay_source(args, topics, out)  # a bag streams; folders and SfM give a list
        config.trainer.refine_poses = refine_poses(args, source)
        if config.trainer.refine_poses:
            print("poses refined with the field (training frames) and aligned to it (held-out views); "
                  "--refine-poses off to keep them as given", flush=True)
        engine = Engine(config)
        train_frames, held_out = [], []
        t0 = time.monotonic()
        iterator = iter(frames_in)
        if not args.quiet:
            from tqdm.auto import tqdm

            iterator = tqdm(iterator, desc="2D stage (keyframes)", unit="frame", dynamic_ncols=True)
        for frame in iterator:
            if args.max_frames is not None and len(train_frames) + len(held_out) >= args.max_frames:
                break
            if frame.index % args.holdout_every == 0:
                held_out.append(frame)
                continue
            engine.set_labels(source.labels)
            try:
                engine.add_keyframe(frame)
            except ValueError as exc:  # the 2D backend refuses the frame: name the bag and what it lacks
                raise CliError(f"{args.bag}: {exc}") from None
            train_frames.append(frame)
        t_2d = time.monotonic() - t0
    except (BagError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    dropped = _dropped_summary(source)
    if dropped:
        print(f"opennerf replay: warning: {dropped}", file=sys.stderr, flush=True)
    if not train_frames:
        raise CliError(f"{args.bag}: no training frames (all {len(held_out)} frames were held out)")
    write_trajectory(out, train_frames + held_out)  # OUT/trajectory.tum, TUM format
    engine.set_labels(source.labels)
    labels = engine.labels
    print(f"{len(train_frames)} training and {len(held_out)} held-out frames; "
          f"{engine.kb.tracked_objects()} fused objects ({t_2d:.1f} s); device {engine.device}")

    # Queries are checked before training: a typo must not cost a whole run.
    queries: list[QuerySpec] = []
    try:
        explicit = {q.text: q for q in (parse_query_gt(s, labels) for s in args.query_gt)}
    except ValueError as exc:
        raise CliError(str(exc)) from None

    t1 = time.monotonic()
    if any(f.depth is None for f in train_frames):  # no depth camera: sparse geometry from the images themselves
        got = engine.triangulate_keyframes(progress=not args.quiet, window=0)
        planes = engine.bounding_planes
        print(f"triangulated {engine.triangulated_points} points for {got} keyframes without depth "
              f"({time.monotonic() - t1:.1f} s); {0 if planes is None else len(planes)} bounding planes, "
              f"{engine.store.plane_depth_pixels()} pixels with a plane's depth")
    losses = engine.train(iters, progress=not args.quiet, time_budget_s=args.time_budget)
    t_train = time.monotonic() - t1
    print(f"trained {engine.step_count} steps in {t_train:.1f} s: psnr {losses.get('psnr', float('nan')):.2f}, "
          f"embedding loss {losses.get('embed', float('nan')):.2e}")

    if args.eval or not (args.query or explicit):
        queries.extend(q for q in default_queries(labels) if q.text not in explicit)
    known = {q.text for q in queries}
    for text in args.query:
        if text not in known:
            queries.append(explicit.pop(text, QuerySpec(text)))
            known.add(text)
    queries.extend(q for q in explicit.values() if q.text not in known)
    if not queries:
        raise CliError("no queries: pass --query TEXT (the bag has no labels to default to)")

    if config.trainer.refine_poses:  # estimated poses: the training frames' as learnt, the held-out views' aligned
        held_out = _refined_poses(engine, train_frames, held_out, out, progress=not args.quiet)
    engine.finish_cloud()
    out.mkdir(parents=True, exist_ok=True)
    engine.extra_views = held_out_views(engine, held_out)  # `opennerf query` renders the same views from it
    engine.save_checkpoint(str(out / CHECKPOINT_FILENAME))
    clouds = out / "clouds"
    answers = {}
    for q in queries:
        result = engine.query(q.text)
        write_query_result(result, clouds)
        answers[q.text] = answer_json(result)
    write_json(out / "answers.json", {"answers": answers})
    summary = {"bag": str(args.bag), "integration": not args.no_integration,
               "centred_embeddings": not args.no_centering, "steps": engine.step_count,
               "train_seconds": round(t_train, 1), "train_frames": len(train_frames), "held_out": len(held_out),
               "map_blocks": engine.model.blocks.num_blocks, "map_mb": round(engine.map.memory_bytes() / 2**20, 1),
               "evicted_blocks": engine.map.evicted_blocks}
    if held_out:
        evaluation = evaluate(engine, held_out, queries, labels, out_dir=out, progress=not args.quiet)
        if args.eval:
            write_json(out / "metrics.json", {**evaluation.to_json(), "run": summary})
        print_metrics_table(evaluation.per_query, evaluation.to_json(), title=f"held-out views, {mode}")
        print(format_view_quality(evaluation.views))
    else:
        print("no held-out frames: nothing to evaluate")
    from ros2_opennerf.results_bag import write_results_mcap  # the map, answers and views for Foxglove / RViz

    write_results_mcap(out / "results.mcap", engine, [q.text for q in queries], frame_id=args.fixed_frame or "world")
    print(f"wrote {out}/: {CHECKPOINT_FILENAME}, clouds/*.ply, images/*_relevancy.png and *_overlay.png, results.mcap"
          + (", metrics.json" if args.eval else ""))
    print(json.dumps({"summary": summary}))
    return 0


def _dropped_summary(source) -> str:
    """One line on what the bag's frame assembly dropped, counts by reason ("" when nothing was)."""
    stats = source.stats
    if not stats.dropped:
        return ""
    reasons = ", ".join(f"{n} {reason}" for reason, n in stats.dropped.most_common())
    line = (f"dropped {sum(stats.dropped.values())} inputs ({reasons}); {stats.received['image']} images on "
            f"{source.topics.image} gave {stats.emitted} frames")
    if source.warnings:
        line += f"; first conversion error: {source.warnings[0]}"
    return line


def _backend_options(specs: list[str]) -> dict:
    """``KEY=JSON`` strings -> options (a value that is not JSON stays a string)."""
    out = {}
    for spec in specs:
        key, sep, value = spec.partition("=")
        if not sep or not key.strip():
            raise CliError(f"--backend-option {spec!r}: expected KEY=VALUE (VALUE in JSON)")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out
