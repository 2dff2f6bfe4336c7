"""Which topics of a bag carry what: the default names, explicit choices and the errors that list the bag."""

from __future__ import annotations

from dataclasses import dataclass

from ros2_opennerf.bags import BagError, TopicInfo

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry")
TF_TYPE = "tf2_msgs/msg/TFMessage"
STRING_TYPE = "std_msgs/msg/String"

@dataclass
class TopicConfig:
    """Which topics carry what; defaults match the demo scene bags."""

    image_topic: str = "/camera/image_raw"
    """sensor_msgs/Image or CompressedImage (``<image_topic>/compressed`` is used when only it exists)."""
    camera_info_topic: str = "/camera/camera_info"
    """sensor_msgs/CameraInfo of the image (``camera_info`` beside the image topic is tried too)."""
    pose_topic: str | None = "/camera/pose"
    """PoseStamped or Odometry of the optical frame in the fixed frame; when absent (or "" / None), /tf is used."""
    fixed_frame: str | None = None
    """TF frame poses are expressed in when they come from /tf; None = the root of the image frame's tree."""
    depth_topic: str | None = "/camera/depth"
    """Optional sensor_msgs/Image depth (16UC1 millimetres or 32FC1 metres), aligned with the image."""
    objects_topic: str | None = "/opennerf/gt/objects"
    """Optional sensor_msgs/Image (16UC1/mono16) ground-truth object ids."""
    parts_topic: str | None = "/opennerf/gt/parts"
    """Optional sensor_msgs/Image (16UC1/mono16) ground-truth part ids."""
    gt_depth_topic: str | None = "/opennerf/gt/depth"
    """Optional sensor_msgs/Image ground-truth depth (32FC1 metres or 16UC1 millimetres) for the simulated backend's
    viewing-angle and occlusion effects (a generated bag without its depth camera has it); the field never reads it."""
    labels_topic: str | None = "/opennerf/gt/labels"
    """Optional std_msgs/String with the SceneLabels JSON."""
    slop_s: float = 0.02
    """Largest stamp difference (seconds) between an image and the samples matched to it."""
    poses_from_images: bool = False
    """Poses will come from structure from motion (``--poses colmap``): a bag without a pose topic, /tf or
    camera_info is fine; when it has them, its poses are read as a reference (metric scale, ATE) only."""
    explicit: frozenset[str] = frozenset()
    """Topic fields (e.g. ``"pose_topic"``) asked for on purpose although equal to their default (a command-line
    option given with the default name). A topic other than its default is always explicit."""

    def is_explicit(self, name: str) -> bool:
        """Whether the topic field ``name`` was asked for: then a bag without it is an error, never a fallback
        (only default topics fall back to /tf, to ``camera_info`` beside the image, or are optional)."""
        value = getattr(self, name)
        return bool(value) and (name in self.explicit or value != TopicConfig.__dataclass_fields__[name].default)


@dataclass
class ResolvedTopics:
    """The topics of one bag that the pipeline reads, with their roles."""

    image: str
    image_type: str
    camera_info: str | None
    """None: the bag has none (only with ``TopicConfig.poses_from_images``)."""
    pose: str | None
    pose_type: str | None
    tf: list[str]
    fixed_frame: str | None
    depth: str | None = None
    objects: str | None = None
    parts: str | None = None
    gt_depth: str | None = None
    labels: str | None = None
    slop_ns: int = 20_000_000

    def roles(self) -> dict[str, str]:
        """topic -> role ("image", "camera_info", "pose", "tf", "depth", "gt objects", "gt parts", "gt depth",
        "gt labels")."""
        out = {self.image: "image"}
        if self.camera_info:
            out[self.camera_info] = "camera_info"
        if self.pose:
            out[self.pose] = "pose"
        for t in self.tf:
            out[t] = "tf"
        for topic, role in ((self.depth, "depth"), (self.objects, "gt objects"), (self.parts, "gt parts"),
                            (self.gt_depth, "gt depth"), (self.labels, "gt labels")):
            if topic:
                out[topic] = role
        return out

    def topics(self) -> list[str]:
        return list(self.roles())

    def describe(self) -> str:
        """One line: what replay reads, e.g. "image /camera/image_raw (Image), pose /camera/pose (PoseStamped)"."""
        parts = [f"image {self.image} ({_short(self.image_type)})",
                 f"camera_info {self.camera_info}" if self.camera_info else "no camera_info"]
        if self.pose:
            parts.append(f"pose {self.pose} ({_short(self.pose_type or '')})")
        elif not self.tf:
            parts.append("no pose")
        else:
            parts.append(f"pose from {' + '.join(self.tf)} (fixed frame {self.fixed_frame or 'the tf root'})")
        for label, topic in (("depth", self.depth), ("gt objects", self.objects), ("gt parts", self.parts),
                             ("gt depth", self.gt_depth), ("gt labels", self.labels)):
            if topic:
                parts.append(f"{label} {topic}")
        return ", ".join(parts)


def _short(type_name: str) -> str:
    return type_name.rsplit("/", 1)[-1]


def topic_listing(bag_topics: list[TopicInfo]) -> str:
    """Every topic of a bag, one per line: "  /topic (pkg/msg/Type, N messages)"."""
    if not bag_topics:
        return "  (the bag has no topics)"
    return "\n".join(f"  {t.name} ({t.type}, {t.count} messages)" for t in bag_topics)


def _check_type(types: dict[str, str], topic: str, expected: tuple[str, ...], role: str, bag_topics) -> str:
    actual = types[topic]
    if actual not in expected:
        raise BagError(
            f"{role} topic {topic} has type {actual}; expected {' or '.join(expected)}. The bag has:\n"
            + topic_listing(bag_topics)
        )
    return actual


def _missing(topic: str, role: str, expected: tuple[str, ...], option: str, bag_topics, hint: str = "") -> BagError:
    """The error for an explicitly requested topic the bag lacks: names it, the bag's topics of the expected types
    and every topic of the bag."""
    candidates = [t.name for t in bag_topics if t.type in expected]
    there = ", ".join(candidates) if candidates else "none"
    return BagError(
        f"{role} topic {topic} is not in the bag; {role} topics there ({' or '.join(_short(e) for e in expected)}): "
        f"{there} (choose one with {option}{hint}). The bag has:\n" + topic_listing(bag_topics)
    )


def _optional(types: dict[str, str], topic: str | None, expected: tuple[str, ...], role: str, bag_topics,
              explicit: bool = False, option: str = "", hint: str = "") -> str | None:
    """An optional stream: absent is fine for a default topic, an error for an explicitly requested one."""
    if not topic:
        return None
    if topic not in types:
        if explicit:
            raise _missing(topic, role, expected, option or f"the {role} topic", bag_topics, hint)
        return None
    _check_type(types, topic, expected, role, bag_topics)
    return topic


def resolve_topics(bag_topics: list[TopicInfo], config: TopicConfig | None = None) -> ResolvedTopics:
    """Choose the topics replay reads; raises BagError listing every topic of the bag and what was expected.

    Only default topics fall back (the pose topic to /tf, camera_info to the one beside the image) or are optional
    (depth, annotations); an explicitly requested topic (:meth:`TopicConfig.is_explicit`) that the bag lacks or has
    with another type is an error."""
    config = config or TopicConfig()
    types = {t.name: t.type for t in bag_topics}
    listing = "The bag has:\n" + topic_listing(bag_topics)

    image = config.image_topic
    if image not in types and f"{image}/compressed" in types:
        image = f"{image}/compressed"
    if image not in types:
        candidates = [t.name for t in bag_topics if t.type in IMAGE_TYPES]
        if not candidates:
            raise BagError(f"no camera data: this bag has no sensor_msgs/Image or CompressedImage topic. {listing}")
        raise BagError(
            f"image topic {config.image_topic} is not in the bag; image topics there: {', '.join(candidates)} "
            f"(choose one with --image-topic). {listing}"
        )
    image_type = _check_type(types, image, IMAGE_TYPES, "image", bag_topics)

    camera_info = config.camera_info_topic
    if camera_info not in types and config.is_explicit("camera_info_topic"):
        raise _missing(camera_info, "camera_info", (CAMERA_INFO_TYPE,), "--camera-info-topic", bag_topics)
    if camera_info not in types:
        base = config.image_topic.rsplit("/", 1)[0]
        sibling = f"{base}/camera_info"
        if sibling in types:
            camera_info = sibling
        elif config.poses_from_images:
            camera_info = None  # structure from motion estimates the intrinsics
        else:
            raise BagError(
                f"no camera_info: expected a sensor_msgs/CameraInfo topic {config.camera_info_topic} (or {sibling}) "
                f"for image topic {image}. {listing}"
            )
    if camera_info is not None:
        _check_type(types, camera_info, (CAMERA_INFO_TYPE,), "camera_info", bag_topics)

    pose, pose_type, tf = None, None, []
    if config.pose_topic and config.pose_topic not in types and config.is_explicit("pose_topic"):
        raise _missing(config.pose_topic, "pose", POSE_TYPES, "--pose-topic", bag_topics,
                       ", or --fixed-frame F for poses from /tf")
    if config.pose_topic and config.pose_topic in types:
        pose = config.pose_topic
        pose_type = _check_type(types, pose, POSE_TYPES, "pose", bag_topics)
    else:
        for name in ("/tf", "/tf_static"):
            if name in types:
                _check_type(types, name, (TF_TYPE,), "tf", bag_topics)
                tf.append(name)
        if "/tf" not in tf and "/tf_static" not in tf and not config.poses_from_images:
            wanted = f"{config.pose_topic} (PoseStamped or Odometry) nor " if config.pose_topic else ""
            raise BagError(f"no pose: the bag has neither {wanted}/tf (tf2_msgs/TFMessage). {listing}")

    return ResolvedTopics(
        image=image,
        image_type=image_type,
        camera_info=camera_info,
        pose=pose,
        pose_type=pose_type,
        tf=tf,
        fixed_frame=config.fixed_frame,
        depth=_optional(types, config.depth_topic, ("sensor_msgs/msg/Image",), "depth", bag_topics,
                        config.is_explicit("depth_topic"), "--depth-topic", ", or --depth-topic '' for none"),
        objects=_optional(types, config.objects_topic, ("sensor_msgs/msg/Image",), "gt objects", bag_topics,
                          config.is_explicit("objects_topic")),
        parts=_optional(types, config.parts_topic, ("sensor_msgs/msg/Image",), "gt parts", bag_topics,
                        config.is_explicit("parts_topic")),
        gt_depth=_optional(types, config.gt_depth_topic, ("sensor_msgs/msg/Image",), "gt depth", bag_topics,
                           config.is_explicit("gt_depth_topic")),
        labels=_optional(types, config.labels_topic, (STRING_TYPE,), "gt labels", bag_topics,
                         config.is_explicit("labels_topic")),
        slop_ns=int(round(config.slop_s * 1e9)),
    )
