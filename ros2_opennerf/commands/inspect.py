"""``opennerf inspect BAG``: a bag's topics, what the pipeline can use each for, one decoded message per topic, and a
verdict on what ``replay`` would read. A bag that cannot be read is one error line (exit 2), never a traceback."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ros2_opennerf.bags import BagDecodeError, BagError, BagReader, TopicInfo, open_bag
from ros2_opennerf.cli import CliError
from ros2_opennerf.frames import (
    CAMERA_INFO_TYPE,
    IMAGE_TYPES,
    POSE_TYPES,
    STRING_TYPE,
    TF_TYPE,
    TopicConfig,
    resolve_topics,
)

SUMMARY_WIDTH = 70
"""Longest one-line message summary printed."""
SERVICE_EVENT_SUFFIX = "/_service_event"
"""Topics rosbag2 records service calls on (``ros2 bag record --all-services``): listed, never read."""


def add_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="a rosbag2 directory, a .mcap file or a .db3 file")
    defaults = TopicConfig()
    parser.add_argument("--image-topic", default=defaults.image_topic, help="colour image topic")
    parser.add_argument("--camera-info-topic", default=defaults.camera_info_topic, help="CameraInfo topic")
    parser.add_argument("--pose-topic", default=defaults.pose_topic, help="PoseStamped/Odometry topic ('' = use /tf)")
    parser.add_argument("--fixed-frame", default=None, help="TF frame of the poses (default: the tf root)")
    parser.add_argument("--no-decode", action="store_true", help="skip decoding one message per topic")


def config_from_args(args: argparse.Namespace) -> TopicConfig:
    return TopicConfig(
        image_topic=args.image_topic,
        camera_info_topic=args.camera_info_topic,
        pose_topic=args.pose_topic or None,
        fixed_frame=args.fixed_frame,
    )


def _clip(text: str, width: int = SUMMARY_WIDTH) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= width else text[: width - 3] + "..."


def summarize_message(type_name: str, msg: Any) -> str:
    """One line describing a decoded message, e.g. "Image 200x150 rgb8" or "String 'Hello World: 1'"."""
    short = type_name.rsplit("/", 1)[-1]
    try:
        if type_name == IMAGE_TYPES[0]:
            return f"Image {msg.width}x{msg.height} {msg.encoding}"
        if type_name == IMAGE_TYPES[1]:
            return f"CompressedImage {msg.format} {len(msg.data)} bytes"
        if type_name == CAMERA_INFO_TYPE:
            k = list(msg.k)
            return f"CameraInfo {msg.width}x{msg.height} fx={k[0]:.1f} fy={k[4]:.1f} {msg.distortion_model or '-'}"
        if type_name in POSE_TYPES:
            pose = msg.pose.pose if type_name == POSE_TYPES[1] else msg.pose
            p = pose.position
            where = f"{msg.header.frame_id!r}" + (f" -> {msg.child_frame_id!r}" if type_name == POSE_TYPES[1] else "")
            return f"{short} {where} at ({p.x:.3f}, {p.y:.3f}, {p.z:.3f})"
        if type_name == TF_TYPE:
            edges = [f"{t.header.frame_id}->{t.child_frame_id}" for t in msg.transforms]
            return _clip(f"TFMessage {len(edges)} transforms: {', '.join(edges)}")
        if type_name == STRING_TYPE:
            return _clip(f"String {str(msg.data)!r}")
    except (AttributeError, TypeError, IndexError, ValueError) as exc:
        return f"{short} (unexpected layout: {exc})"
    text = repr(msg)
    head, paren, rest = text.partition("(")
    # mcap_ros2 prints "Arrays(...)", rosbags "test_msgs__msg__Arrays(...)": show the short name once.
    return _clip(f"{short}({rest}" if paren and head.endswith(short) else f"{short} {text}")


def first_message_summary(bag: BagReader, info: TopicInfo) -> str:
    if info.count == 0:
        return "no messages"
    try:
        first = next(iter(bag.messages(topics=[info.name])), None)
        if first is None:
            return "no messages"
        return summarize_message(info.type, first.message)
    except BagDecodeError as exc:
        return _clip(f"not decodable: {exc.reason}")  # the topic and type are on the row already
    except BagError as exc:
        return _clip(f"not readable: {exc}")


def role_of(info: TopicInfo, roles: dict[str, str]) -> str:
    """What replay uses the topic for, or what it could be used for (types the pipeline reads), else "unused"."""
    if info.name in roles:
        return roles[info.name]
    if info.name.endswith(SERVICE_EVENT_SUFFIX) or "/srv/" in info.type:
        return "service events (not used)"
    hint = {
        IMAGE_TYPES[0]: "image (not selected)",
        IMAGE_TYPES[1]: "image (not selected)",
        CAMERA_INFO_TYPE: "camera_info (not selected)",
        POSE_TYPES[0]: "pose (not selected)",
        POSE_TYPES[1]: "pose (not selected)",
        TF_TYPE: "tf (not selected)",
    }
    return hint.get(info.type, "unused")


def _console():
    from rich.console import Console

    # Not a terminal (a pipe, a test): wide enough that topic names are never folded.
    return Console(width=None if sys.stdout.isatty() else 200, soft_wrap=False, highlight=False)


def run(args: argparse.Namespace) -> int:
    from rich.table import Table
    from rich.text import Text

    try:
        bag = open_bag(args.bag)
    except BagError as exc:
        raise CliError(str(exc)) from None
    with bag:
        try:
            topics = bag.topics()
        except BagError as exc:
            raise CliError(str(exc)) from None
        try:
            resolved = resolve_topics(topics, config_from_args(args))
            roles, verdict = resolved.roles(), f"replay would use: {resolved.describe()}"
        except BagError as exc:
            roles, verdict = {}, str(exc).split(". The bag has:", 1)[0]

        console = _console()
        files = ", ".join(f.name for f in bag.files)
        plural = "s" if len(bag.files) != 1 else ""
        console.print(f"bag: {bag.path}  ({len(bag.files)} file{plural}: {files})", markup=False)
        table = Table(show_lines=False)
        for name, justify in (("topic", "left"), ("type", "left"), ("count", "right"), ("format", "left"),
                              ("role", "left"), ("first message", "left")):
            table.add_column(name, justify=justify, overflow="fold")
        for info in topics:
            summary = "-" if args.no_decode else first_message_summary(bag, info)
            cells = (info.name, info.type, str(info.count), info.serialization_format, role_of(info, roles), summary)
            table.add_row(*(Text(c) for c in cells))  # Text: brackets in summaries are not rich markup
        console.print(table)
        console.print(f"{sum(t.count for t in topics)} messages on {len(topics)} topics")
        console.print(verdict, markup=False, soft_wrap=True)  # one line, however long
    return 0
