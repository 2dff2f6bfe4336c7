"""Posed frames of one recorded bag, through the same :class:`FrameAssembler` as the live node."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msg_adapters
from opennerf_core.types import Frame, SceneLabels
from ros2_opennerf.bag_topics import POSE_TYPES, TopicConfig, resolve_topics, topic_listing
from ros2_opennerf.bags import BagDecodeError, BagError, open_bag
from ros2_opennerf.frame_assembly import FrameAssembler, FrameStats


def header_stamp_ns(msg: Any, fallback_ns: int) -> int:
    """A message's header stamp, or ``fallback_ns`` (its log time) when the stamp is unset (0)."""
    stamp = msg_adapters.stamp_to_ns(msg.header.stamp)
    return stamp if stamp else int(fallback_ns)


class BagFrameSource:
    """Posed frames of one bag, read once in log order through :class:`FrameAssembler`.

    Topics are resolved when it is built (BagError right away for a bag without camera data); iterating yields
    Frames; afterwards :attr:`labels` holds the merged SceneLabels and :attr:`stats` the assembler's counters.
    """

    def __init__(self, path: str | Path, config: TopicConfig | None = None, max_pending: int = 256) -> None:
        self.path = Path(path)
        self.config = config or TopicConfig()
        self.labels = SceneLabels()
        """Object / part names from the labels topic (filled while iterating)."""
        self.warnings: list[str] = []
        """Messages that could not be converted, one line each (also counted in ``stats.dropped``)."""
        self._max_pending = max_pending
        with open_bag(self.path) as bag:
            self.bag_topics = bag.topics()
        self.topics = resolve_topics(self.bag_topics, self.config)
        self.assembler = self._new_assembler()

    def _new_assembler(self) -> FrameAssembler:
        counts = {t.name: t.count for t in self.bag_topics}
        streams = (("depth", self.topics.depth), ("objects", self.topics.objects), ("parts", self.topics.parts),
                   ("gt_depth", self.topics.gt_depth))
        return FrameAssembler(
            slop_ns=self.topics.slop_ns,
            max_pending=self._max_pending,
            fixed_frame=self.topics.fixed_frame,
            # Streams the bag has messages on are waited for from the first image on (they may be logged later).
            expected_streams=tuple(name for name, topic in streams if topic and counts.get(topic, 0) > 0),
            pose_mode=self._pose_mode(),
            camera_optional=self.topics.camera_info is None,
        )

    def _pose_mode(self) -> str:
        """Poses from images: the bag's poses, where it has any, only as a reference ("optional")."""
        if not self.config.poses_from_images:
            return "required"
        return "optional" if self.topics.pose or self.topics.tf else "none"

    @property
    def stats(self) -> FrameStats:
        return self.assembler.stats()

    def __iter__(self) -> Iterator[Frame]:
        self.assembler = self._new_assembler()
        self.labels = SceneLabels()
        self.warnings = []
        with open_bag(self.path) as bag:
            for m in bag.messages(topics=self.topics.topics()):
                self._feed(m.topic, m)
                # No now_ns: header stamps and log times may come from different clocks (sim time).
                yield from self.assembler.poll()
        yield from self.assembler.flush()
        if self.assembler.stats().emitted == 0:
            raise BagError(self._no_frames_message())

    def _warn(self, topic: str, exc: Exception) -> None:
        self.assembler.record_drop(f"{topic}: not convertible", str(exc))
        if len(self.warnings) < 100:
            self.warnings.append(f"{topic}: {exc}")

    def _feed(self, topic: str, m: Any) -> None:
        t, a = self.topics, self.assembler
        try:
            msg = m.message
            if topic == t.image:
                a.add_image(header_stamp_ns(msg, m.log_time_ns), msg_adapters.image_to_rgb(msg), msg.header.frame_id)
            elif topic == t.camera_info:
                a.add_camera_info(header_stamp_ns(msg, m.log_time_ns), msg_adapters.camera_info_to_intrinsics(msg))
            elif topic == t.pose:
                T = (msg_adapters.odometry_to_matrix(msg) if t.pose_type == POSE_TYPES[1]
                     else msg_adapters.pose_stamped_to_matrix(msg))
                a.add_pose(header_stamp_ns(msg, m.log_time_ns), T)
            elif topic in t.tf:
                for edge in msg_adapters.tf_message_to_transforms(msg, static=topic == "/tf_static"):
                    a.add_transform(edge)
            elif topic == t.depth:
                a.add_depth(header_stamp_ns(msg, m.log_time_ns), msg_adapters.image_to_numpy(msg))
            elif topic == t.objects:
                a.add_annotation("objects", header_stamp_ns(msg, m.log_time_ns), msg_adapters.image_to_numpy(msg))
            elif topic == t.parts:
                a.add_annotation("parts", header_stamp_ns(msg, m.log_time_ns), msg_adapters.image_to_numpy(msg))
            elif topic == t.gt_depth:
                a.add_annotation("gt_depth", header_stamp_ns(msg, m.log_time_ns), msg_adapters.image_to_numpy(msg))
            elif topic == t.labels:
                self.labels.merge(SceneLabels.from_json(str(msg.data)))
        except (BagDecodeError, ValueError, LookupError, AttributeError) as exc:
            # AttributeError: a message that decodes but lacks a field the adapter reads (a different type layout).
            self._warn(topic, exc)

    def _no_frames_message(self) -> str:
        s = self.assembler.stats()
        n = s.received["image"]
        parts = [f"{self.path}: {n} images on {self.topics.image}, 0 with a pose and camera_info"]
        if s.dropped:
            parts.append("dropped: " + ", ".join(f"{c} {r}" for r, c in s.dropped.most_common()))
        details = [d for d in self.assembler.pop_drops() if d.startswith("no pose")]
        if not self.topics.pose:
            frames = ", ".join(self.assembler.tf.frames()) or "no frames"
            parts.append(f"{' + '.join(self.topics.tf)} has frames {frames}")
        if details:
            parts.append(f"first: {details[0]}")
        if self.warnings:
            parts.append(f"first conversion error: {self.warnings[0]}")
        return "; ".join(parts) + ". The bag has:\n" + topic_listing(self.bag_topics)
