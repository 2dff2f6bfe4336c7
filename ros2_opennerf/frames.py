"""Assembling posed frames from image / camera_info / pose / tf / depth / annotation streams.

Split by role; this module re-exports them so that ``from ros2_opennerf.frames import ...`` keeps working:
:mod:`ros2_opennerf.frame_assembly` (:class:`FrameAssembler`: matching streams by stamp, shared by the node and
replay), :mod:`ros2_opennerf.bag_topics` (:class:`TopicConfig`, :func:`resolve_topics`) and
:mod:`ros2_opennerf.bag_frames` (:class:`BagFrameSource`).
"""

from __future__ import annotations

from ros2_opennerf.bag_frames import BagFrameSource, header_stamp_ns
from ros2_opennerf.bag_topics import (
    CAMERA_INFO_TYPE,
    IMAGE_TYPES,
    POSE_TYPES,
    STRING_TYPE,
    TF_TYPE,
    ResolvedTopics,
    TopicConfig,
    resolve_topics,
    topic_listing,
)
from ros2_opennerf.frame_assembly import ANNOTATION_KINDS, FrameAssembler, FrameStats, depth_to_metres

__all__ = [
    "ANNOTATION_KINDS",
    "BagFrameSource",
    "CAMERA_INFO_TYPE",
    "FrameAssembler",
    "FrameStats",
    "IMAGE_TYPES",
    "POSE_TYPES",
    "ResolvedTopics",
    "STRING_TYPE",
    "TF_TYPE",
    "TopicConfig",
    "depth_to_metres",
    "header_stamp_ns",
    "resolve_topics",
    "topic_listing",
]
