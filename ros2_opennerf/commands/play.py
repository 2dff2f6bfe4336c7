"""``opennerf play BAG``: publish a bag's topics with their recorded stamps, to drive the live node without ros2 CLI.

Messages go out as recorded (serialized CDR bytes, rclpy's raw publishing) at the bag's pace scaled by ``--rate``.
/tf_static and the labels topic are transient local (late joiners get them); the rest reliable, keep last 10.
Topics whose message package is not installed here (e.g. tf2_msgs for /tf) are skipped with a note; with
``--pose-from-tf FIXED_FRAME`` the camera pose that /tf + /tf_static give (chained from FIXED_FRAME to each image's
frame and interpolated to its stamp, by the same TransformBuffer as the replay) is published as PoseStamped on
``--pose-topic`` right before each image.

``--loop N`` plays the bag N times (0: until interrupted); each pass after the first is shifted in time by the bag's
length, header stamps included (messages are then deserialized, re-stamped and serialized again), so a node sees one
stream of increasing stamps, as from a camera that keeps going round the same path.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

from ros2_opennerf.cli import CliError

LATCHED_TOPICS = ("/tf_static", "/opennerf/gt/labels")
# Samples a reliable writer keeps for a reader that lags (a loaded machine, a fast --rate): past it the oldest unacked
# one is dropped for that reader.
PLAY_DEPTH = 50
ACK_WAIT_S = 5.0  # longest wait, per publisher, for reliable readers to acknowledge the last messages
MATCH_SETTLE_S = 0.5
"""After every publisher sees a subscriber, playback waits this long: discovery is two-sided, and a reader that has
not yet matched the publisher drops what it sends (a volatile reader does not ask for it again), which lost the
first messages of a short bag on a loaded machine."""


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="an .mcap or .db3 file, or a rosbag2 directory")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    p.add_argument("--pose-from-tf", metavar="FIXED_FRAME", default=None,
                   help="also publish the camera pose from /tf + /tf_static in this frame, as PoseStamped")
    p.add_argument("--pose-topic", default="/camera/pose", help="topic of --pose-from-tf (default /camera/pose)")
    p.add_argument("--image-topic", default=None, help="the image topic whose stamps --pose-from-tf follows "
                   "(default: the bag's image topic)")
    p.add_argument("--topics", nargs="*", default=None, help="publish only these topics")
    p.add_argument("--wait", type=float, default=2.0,
                   help="seconds to wait, at most, for a subscriber on every topic before starting (default 2)")
    p.add_argument("--loop", type=int, default=1, metavar="N",
                   help="play the bag N times, stamps shifted by the bag's length each pass (0: until interrupted)")
    p.add_argument("--quiet", action="store_true", help="no summary line")


def message_class(type_name: str):
    """"pkg/msg/Type" -> the rclpy message class; ImportError when the package is not installed."""
    pkg, _, name = type_name.partition("/msg/")
    if not name:
        raise ImportError(f"{type_name}: expected pkg/msg/Type")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def qos_for(topic: str):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    if topic in LATCHED_TOPICS:
        return QoSProfile(depth=1 if topic != "/tf_static" else 100, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return QoSProfile(depth=PLAY_DEPTH, reliability=ReliabilityPolicy.RELIABLE)


def shift_stamps(msg, offset_ns: int) -> None:
    """Add ``offset_ns`` to a message's header stamp (and to each transform's, for TFMessage), in place."""
    import msg_adapters

    def shift(header) -> None:
        ns = msg_adapters.stamp_to_ns(header.stamp) + offset_ns
        header.stamp.sec, header.stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000

    if hasattr(msg, "header"):
        shift(msg.header)
    for t in getattr(msg, "transforms", ()) or ():
        shift(t.header)


def tf_poses(bag_path: str, fixed_frame: str, image_topic: str | None) -> tuple[dict[int, object], str]:
    """(image log time -> [4, 4] pose of the image frame in ``fixed_frame``, image topic) from the bag's TF."""
    import msg_adapters
    from opennerf_core.transforms import TransformBuffer
    from ros2_opennerf.bags import open_bag
    from ros2_opennerf.frames import IMAGE_TYPES, header_stamp_ns

    buffer = TransformBuffer()
    with open_bag(bag_path) as bag:
        topics = bag.topics()
        images = [t.name for t in topics if t.type in IMAGE_TYPES]
        image_topic = image_topic or (images[0] if images else None)
        if image_topic is None:
            raise CliError(f"{bag_path}: --pose-from-tf needs an image topic; the bag has none")
        tf_topics = [t.name for t in topics if t.name in ("/tf", "/tf_static")]
        if not tf_topics:
            raise CliError(f"{bag_path}: --pose-from-tf needs /tf or /tf_static; the bag has neither")
        for m in bag.messages(topics=tf_topics):
            for edge in msg_adapters.tf_message_to_transforms(m.message, static=m.topic == "/tf_static"):
                buffer.add(edge.parent, edge.child, edge.stamp_ns, edge.matrix, edge.static)
        poses: dict[int, object] = {}
        first_error = None
        for m in bag.messages(topics=[image_topic]):
            msg = m.message
            stamp = header_stamp_ns(msg, m.log_time_ns)
            try:
                poses[m.log_time_ns] = (stamp, buffer.lookup(fixed_frame, msg.header.frame_id.lstrip("/"), stamp))
            except LookupError as exc:
                first_error = first_error or str(exc)
    if not poses:
        raise CliError(f"{bag_path}: no image of {image_topic} has a pose in {fixed_frame!r} from tf "
                       f"({first_error}); tf has frames {', '.join(buffer.frames())}")
    return poses, image_topic


def restamped(data: bytes, msg_class, offset_ns: int) -> bytes:
    """The recorded CDR bytes as they are (offset 0), else deserialized, shifted by ``offset_ns`` and serialized."""
    if offset_ns == 0:
        return bytes(data)
    from rclpy.serialization import deserialize_message, serialize_message

    msg = deserialize_message(bytes(data), msg_class)
    shift_stamps(msg, offset_ns)
    return serialize_message(msg)


def run(args: argparse.Namespace) -> int:
    if not args.rate > 0:
        raise CliError(f"--rate {args.rate}: expected a value > 0")
    if args.loop < 0:
        raise CliError(f"--loop {args.loop}: expected a number of passes >= 1, or 0 for until interrupted")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.duration import Duration

    import msg_adapters
    from ros2_opennerf.bags import BagError, open_bag

    try:
        with open_bag(args.bag) as bag:
            topics = [t for t in bag.topics() if args.topics is None or t.name in args.topics]
    except (BagError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    poses, image_topic = tf_poses(args.bag, args.pose_from_tf, args.image_topic) if args.pose_from_tf else ({}, None)

    rclpy.init()
    node = rclpy.create_node("opennerf_play")
    published: dict[str, int] = {}
    failed: dict[str, int] = {}
    try:
        publishers, skipped = {}, []
        for t in topics:
            if args.pose_from_tf and t.name == args.pose_topic:
                skipped.append(f"{t.name} (replaced by --pose-from-tf)")
                continue
            try:
                publishers[t.name] = node.create_publisher(message_class(t.type), t.name, qos_for(t.name))
            except (ImportError, AttributeError):
                skipped.append(f"{t.name} ({t.type} is not installed here)")
        pose_pub = (node.create_publisher(PoseStamped, args.pose_topic, qos_for(args.pose_topic))
                    if args.pose_from_tf else None)
        if skipped and not args.quiet:
            print("not published: " + ", ".join(skipped))
        deadline = time.monotonic() + args.wait
        # Until every topic has a subscriber (a node that discovers its image topic subscribes to it late), or
        # --wait has passed (topics that nobody reads do not hold playback up longer than that).
        waited = [*publishers.values(), *([pose_pub] if pose_pub is not None else [])]
        while time.monotonic() < deadline and not all(p.get_subscription_count() for p in waited):
            time.sleep(0.05)
        if any(p.get_subscription_count() for p in waited):
            time.sleep(MATCH_SETTLE_S)

        start_wall, start_log = time.monotonic(), None
        classes = {t.name: message_class(t.type) for t in topics if t.name in publishers}
        period_ns, passes = 0, 0
        while args.loop == 0 or passes < args.loop:
            offset = passes * period_ns
            first = last = None
            with open_bag(args.bag) as bag:
                for m in bag.messages(topics=[t.name for t in topics]):
                    first = m.log_time_ns if first is None else first
                    last = m.log_time_ns
                    start_log = m.log_time_ns if start_log is None else start_log
                    at = m.log_time_ns + offset
                    delay = start_wall + (at - start_log) * 1e-9 / args.rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    if pose_pub is not None and m.topic == image_topic and m.log_time_ns in poses:
                        stamp, T = poses[m.log_time_ns]
                        pose = PoseStamped()
                        msg_adapters.poses.fill_header(pose.header, stamp + offset, args.pose_from_tf)
                        pose.pose = msg_adapters.matrix_to_pose(T)
                        if publish(pose_pub, pose, args.pose_topic, failed, args.quiet):
                            published[args.pose_topic] = published.get(args.pose_topic, 0) + 1
                    pub = publishers.get(m.topic)
                    if pub is not None:
                        if publish(pub, restamped(m.data, classes[m.topic], offset), m.topic, failed, args.quiet):
                            published[m.topic] = published.get(m.topic, 0) + 1
            if first is None:
                break  # nothing to play (again)
            passes += 1
            if passes == 1:
                # The next pass starts one mean message interval (at least 1 ms) after this one's last message.
                n = sum(published.values())
                period_ns = (last - first) + max(1_000_000, (last - first) // max(1, n - 1))
        # Let the last messages reach every reliable reader before the publishers go (a short fixed sleep lost the
        # tail of a fast playback on a loaded machine).
        acked = Duration(seconds=ACK_WAIT_S)
        for p in waited:
            p.wait_for_all_acked(acked)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if not args.quiet:
        print("published " + ", ".join(f"{n} {t}" for t, n in sorted(published.items())))
    if failed:
        print("opennerf play: warning: the middleware refused " + ", ".join(
            f"{n} {t}" for t, n in sorted(failed.items())) + " messages (skipped)", file=sys.stderr)
    return 0


def publish(pub, msg, topic: str, failed: dict[str, int], quiet: bool) -> bool:  # noqa: ANN001 - rclpy types
    """Publish one message; when the middleware refuses it (a reliable writer whose history stays full past its
    blocking time on an overloaded machine: "cannot publish data"), count it, warn on the first of each topic, and go
    on: one lost frame must not end a long playback."""
    from rclpy._rclpy_pybind11 import RCLError

    try:
        pub.publish(msg)
        return True
    except RCLError as exc:
        failed[topic] = failed.get(topic, 0) + 1
        if failed[topic] == 1 and not quiet:
            print(f"opennerf play: warning: {topic}: {exc}; skipping such messages (counted at the end)",
                  file=sys.stderr, flush=True)
        return False
