"""Assembling posed frames from image / camera_info / pose / tf / depth / annotation streams.

One code path for every source: :class:`FrameAssembler` is fed already-converted numpy data (by the bag replay in
:class:`BagFrameSource` and by the live node) and emits :class:`opennerf_core.types.Frame` objects in stamp order.
Streams are matched by header stamp: an image becomes a frame when it has a camera model, a pose (interpolated between
the bracketing pose samples, or the nearest one within ``slop_ns``) and, for the optional streams that have data,
the depth / annotation image nearest in stamp within ``slop_ns``.

Conventions: the pose stream (PoseStamped / Odometry) gives the pose of the camera *optical* frame (the image's
frame) in the fixed frame; with TF, the pose is looked up from the fixed frame to the image's ``frame_id``.
"""

from __future__ import annotations

import bisect
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import msg_adapters
from msg_adapters import CameraModel, StampedTransform
from opennerf_core.transforms import TransformBuffer, interpolate_pose, is_rigid
from opennerf_core.types import Frame, SceneLabels
from ros2_opennerf.bags import BagDecodeError, BagError, TopicInfo, open_bag

ANNOTATION_KINDS = ("objects", "parts")
"""Ground-truth id image streams (``/opennerf/gt/objects``, ``/opennerf/gt/parts``)."""

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry")
TF_TYPE = "tf2_msgs/msg/TFMessage"
STRING_TYPE = "std_msgs/msg/String"


def depth_to_metres(depth: np.ndarray) -> np.ndarray:
    """Depth image -> [H, W] float32 metres: uint16 is millimetres (REP 118's 16UC1), floats are already metres."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected [H, W], got shape {depth.shape}")
    if depth.dtype == np.uint16:
        return depth.astype(np.float32) / 1000.0
    if np.issubdtype(depth.dtype, np.floating):
        return depth.astype(np.float32, copy=False)
    raise ValueError(f"depth: expected uint16 millimetres or float metres, got dtype {depth.dtype}")


class _Series:
    """Values sorted by stamp (ns), with nearest / bracketing lookups and bounded length."""

    def __init__(self, max_len: int) -> None:
        self.max_len = max_len
        self.stamps: list[int] = []
        self.values: list[Any] = []

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, stamp_ns: int, value: Any) -> None:
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            self.values[i] = value  # a repeated stamp replaces the sample
        else:
            self.stamps.insert(i, stamp_ns)
            self.values.insert(i, value)
        if len(self.stamps) > self.max_len:
            del self.stamps[0], self.values[0]

    def newest(self) -> int | None:
        return self.stamps[-1] if self.stamps else None

    def nearest(self, stamp_ns: int, slop_ns: int) -> tuple[int, Any] | None:
        """(stamp, value) nearest to ``stamp_ns`` within ``slop_ns``, else None."""
        i = bisect.bisect_left(self.stamps, stamp_ns)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(self.stamps):
                dt = abs(self.stamps[j] - stamp_ns)
                if dt <= slop_ns and (best is None or dt < abs(self.stamps[best] - stamp_ns)):
                    best = j
        return None if best is None else (self.stamps[best], self.values[best])

    def bracket(self, stamp_ns: int) -> tuple[int, int] | None:
        """Indices (i0, i1) with stamps[i0] <= stamp_ns <= stamps[i1] (i0 == i1 on an exact hit), else None."""
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            return i, i
        if 0 < i < len(self.stamps):
            return i - 1, i
        return None

    def prune_before(self, stamp_ns: int, keep: int = 0) -> None:
        """Drop samples older than ``stamp_ns``, keeping the ``keep`` newest of those (for bracketing)."""
        i = max(bisect.bisect_left(self.stamps, stamp_ns) - keep, 0)
        if i:
            del self.stamps[:i], self.values[:i]


@dataclass
class _PendingImage:
    stamp_ns: int
    rgb: np.ndarray  # [H, W, 3] uint8
    frame_id: str


@dataclass
class FrameStats:
    """Counters of one assembler: messages received per stream, frames emitted, images dropped by reason."""

    received: Counter = field(default_factory=Counter)
    """stream ("image", "camera_info", "pose", "transform", "depth", "objects", "parts") -> messages added."""
    emitted: int = 0
    """Frames returned by poll/flush."""
    dropped: Counter = field(default_factory=Counter)
    """reason -> count; images and rejected inputs (e.g. "invalid pose") alike."""
    pending: int = 0
    """Images still waiting for a match."""

    def summary(self) -> str:
        """One line, e.g. "37 images, 30 frames; dropped: 7 no pose: image older than the pose buffer"."""
        text = f"{self.received['image']} images, {self.emitted} frames"
        if self.pending:
            text += f", {self.pending} pending"
        if self.dropped:
            text += "; dropped: " + ", ".join(f"{n} {reason}" for reason, n in self.dropped.most_common())
        return text


class FrameAssembler:
    """Matches images with camera info, pose (pose stream or TF), depth and annotations by stamp.

    ``add_*`` never raise: they return None, or a reason string when the input is rejected (callers log it).
    ``poll()`` returns the frames that are decided; ``flush()`` decides everything (end of a bag).
    """

    def __init__(
        self,
        slop_ns: int = 20_000_000,
        max_pending: int = 64,
        fixed_frame: str | None = None,
        max_pose_gap_ns: int = 500_000_000,
        max_wait_ns: int = 1_000_000_000,
        max_poses: int = 100_000,
        expected_streams: tuple[str, ...] = (),
    ) -> None:
        if slop_ns < 0 or max_pending < 1 or max_pose_gap_ns < 0 or max_wait_ns < 0:
            raise ValueError(
                f"FrameAssembler: expected slop_ns >= 0, max_pending >= 1, max_pose_gap_ns >= 0, max_wait_ns >= 0; "
                f"got {slop_ns}, {max_pending}, {max_pose_gap_ns}, {max_wait_ns}"
            )
        self.slop_ns = int(slop_ns)
        """Largest stamp difference accepted between an image and another stream's sample."""
        self.max_pending = int(max_pending)
        """Images waiting for a match beyond this many drop the oldest (bounds memory when a stream is missing)."""
        self.fixed_frame = fixed_frame.lstrip("/") if fixed_frame else None
        """TF frame the poses are expressed in; None = the root of the image frame's TF tree."""
        self.max_pose_gap_ns = int(max_pose_gap_ns)
        """Largest gap between two pose samples that is interpolated; also how long TF lookups wait for data."""
        self.max_wait_ns = int(max_wait_ns)
        """``poll(now_ns)`` decides images older than ``now_ns - max_wait_ns`` with the data it has."""
        unknown = set(expected_streams) - {"depth", *ANNOTATION_KINDS}
        if unknown:
            raise ValueError(f"expected_streams: {sorted(unknown)} unknown; expected depth, objects or parts")
        self.expected_streams = tuple(expected_streams)
        """Optional streams ("depth", "objects", "parts") an image waits for even before their first message."""
        self._ready: list[Frame] = []  # decided early because the queue overflowed
        self._images: list[_PendingImage] = []  # sorted by stamp
        self._camera = _Series(max_len=16)
        self._poses = _Series(max_len=max_poses)
        self._depth = _Series(max_len=max_pending)
        self._annotations = {kind: _Series(max_len=max_pending) for kind in ANNOTATION_KINDS}
        self.tf = TransformBuffer()
        """The TF tree fed by ``add_transform``."""
        self._tf_newest: int | None = None
        self._decided_up_to: int | None = None  # stamp of the newest image decided (emitted or dropped)
        self._stats = FrameStats()
        self._drops: deque[str] = deque(maxlen=1000)

    # ----- inputs ---------------------------------------------------------------------------------------------

    def record_drop(self, reason: str, detail: str = "") -> str:
        """Count one dropped input under ``reason`` and keep ``detail`` for :meth:`pop_drops`; returns the line."""
        self._stats.dropped[reason] += 1
        message = f"{reason}: {detail}" if detail else reason
        self._drops.append(message)
        return message

    def add_image(self, stamp_ns: int, rgb: np.ndarray, frame_id: str = "") -> str | None:
        """Queue one [H, W, 3] uint8 RGB image taken at ``stamp_ns`` in the optical frame ``frame_id``."""
        self._stats.received["image"] += 1
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            return self.record_drop("invalid image", f"expected [H, W, 3] uint8 RGB, got {rgb.shape} {rgb.dtype}")
        stamp_ns = int(stamp_ns)
        if self._decided_up_to is not None and stamp_ns < self._decided_up_to - self.max_pose_gap_ns:
            # Buffers have been pruned past this stamp: it can never be matched reliably.
            return self.record_drop("no pose: image older than the pose buffer", f"image at {stamp_ns} ns")
        keys = [p.stamp_ns for p in self._images]
        self._images.insert(bisect.bisect_right(keys, stamp_ns), _PendingImage(stamp_ns, rgb, frame_id.lstrip("/")))
        if len(self._images) > self.max_pending:
            self._overflow()
        return None

    def _overflow(self) -> None:
        """Decide the oldest image now with the data there is (the queue is full), rather than wait forever."""
        image = self._images.pop(0)
        result = self._match(image, decided=True)
        self._decide(image, result)
        if isinstance(result, Frame):
            self._ready.append(result)

    def add_camera_info(self, stamp_ns: int, camera: CameraModel) -> str | None:
        self._stats.received["camera_info"] += 1
        self._camera.add(int(stamp_ns), camera)
        return None

    def add_pose(self, stamp_ns: int, T_world_optical: np.ndarray) -> str | None:
        """One [4, 4] pose of the optical frame in the fixed frame; non-rigid or NaN poses are rejected."""
        self._stats.received["pose"] += 1
        T = np.asarray(T_world_optical, dtype=np.float64)
        if not is_rigid(T, tol=1e-4):
            return self.record_drop("invalid pose", f"pose at {stamp_ns} ns is not a finite rigid [4, 4] transform")
        self._poses.add(int(stamp_ns), T.copy())
        return None

    def add_transform(self, transform: StampedTransform) -> str | None:
        """One TF edge (from /tf or /tf_static) into :attr:`tf`."""
        self._stats.received["transform"] += 1
        try:
            self.tf.add(transform.parent, transform.child, transform.stamp_ns, transform.matrix, transform.static)
        except ValueError as exc:
            return self.record_drop("invalid transform", str(exc))
        if not transform.static:
            self._tf_newest = max(self._tf_newest or transform.stamp_ns, transform.stamp_ns)
        return None

    def add_depth(self, stamp_ns: int, depth: np.ndarray) -> str | None:
        """One [H, W] depth image: uint16 millimetres or float metres."""
        self._stats.received["depth"] += 1
        try:
            self._depth.add(int(stamp_ns), depth_to_metres(depth))
        except ValueError as exc:
            return self.record_drop("invalid depth", str(exc))
        return None

    def add_annotation(self, kind: str, stamp_ns: int, ids: np.ndarray) -> str | None:
        """One [H, W] integer id image of ``kind`` "objects" or "parts" (0 = none)."""
        if kind not in self._annotations:
            expected = ", ".join(ANNOTATION_KINDS)
            return self.record_drop("invalid annotation", f"kind {kind!r}: expected one of {expected}")
        self._stats.received[kind] += 1
        ids = np.asarray(ids)
        if ids.ndim != 2 or not np.issubdtype(ids.dtype, np.integer):
            detail = f"{kind}: expected [H, W] integers, got {ids.shape} {ids.dtype}"
            return self.record_drop("invalid annotation", detail)
        self._annotations[kind].add(int(stamp_ns), ids.astype(np.uint16, copy=False))
        return None

    # ----- outputs --------------------------------------------------------------------------------------------

    def poll(self, now_ns: int | None = None) -> list[Frame]:
        """Frames decided so far, in stamp order; with ``now_ns``, images older than ``max_wait_ns`` are decided."""
        cutoff = None if now_ns is None else int(now_ns) - self.max_wait_ns
        return self._emit(cutoff=cutoff, final=False)

    def flush(self) -> list[Frame]:
        """Decide every pending image with the data received (the end of a bag)."""
        return self._emit(cutoff=None, final=True)

    def stats(self) -> FrameStats:
        self._stats.pending = len(self._images)
        return self._stats

    def pop_drops(self) -> list[str]:
        """Reasons (with details) for everything dropped since the last call, oldest first."""
        out = list(self._drops)
        self._drops.clear()
        return out

    def _emit(self, cutoff: int | None, final: bool) -> list[Frame]:
        out, self._ready = self._ready, []
        while self._images:
            image = self._images[0]
            decided = final or (cutoff is not None and image.stamp_ns <= cutoff)
            result = self._match(image, decided)
            if result is None:
                break  # later images wait too, so frames come out in stamp order
            self._images.pop(0)
            self._decide(image, result)
            if isinstance(result, Frame):
                out.append(result)
        self._prune()
        return out

    def _decide(self, image: _PendingImage, result: Frame | tuple[str, str] | None) -> None:
        self._decided_up_to = max(self._decided_up_to or image.stamp_ns, image.stamp_ns)
        if isinstance(result, Frame):
            result.index = self._stats.emitted
            self._stats.emitted += 1
        elif result is not None:
            self.record_drop(result[0], result[1])

    def _prune(self) -> None:
        """Forget samples no pending or future image can use (older than the oldest relevant stamp)."""
        if self._decided_up_to is None:
            return
        horizon = self._decided_up_to if not self._images else min(self._decided_up_to, self._images[0].stamp_ns)
        self._poses.prune_before(horizon - self.max_pose_gap_ns, keep=1)
        self._depth.prune_before(horizon - self.slop_ns)
        for series in self._annotations.values():
            series.prune_before(horizon - self.slop_ns)

    def _settled(self, series: _Series, stamp_ns: int, decided: bool) -> bool:
        """True when no sample nearer to ``stamp_ns`` can still arrive (streams are roughly in stamp order)."""
        newest = series.newest()
        if decided or (newest is not None and newest >= stamp_ns + self.slop_ns):
            return True
        i = bisect.bisect_left(series.stamps, stamp_ns)
        return i < len(series.stamps) and series.stamps[i] == stamp_ns

    def _match(self, image: _PendingImage, decided: bool) -> Frame | tuple[str, str] | None:
        """A Frame, (reason, detail) to drop the image, or None to wait for more data."""
        stamp = image.stamp_ns
        at = f"image at {stamp} ns"
        camera = self._camera_for(stamp)
        if camera is None:
            return ("no camera_info", at) if decided else None
        pose = self._pose_for(image, decided)
        if pose is None:
            return None
        if isinstance(pose, tuple):
            return pose
        optional: dict[str, np.ndarray | None] = {}
        for name, series in (("depth", self._depth), *self._annotations.items()):
            if not len(series) and name not in self.expected_streams:
                optional[name] = None  # a stream that never sent anything is not waited for
                continue
            if not self._settled(series, stamp, decided):
                return None
            hit = series.nearest(stamp, self.slop_ns)
            optional[name] = None if hit is None else hit[1]
        return self._build(image, camera, pose, optional)

    def _camera_for(self, stamp_ns: int) -> CameraModel | None:
        """The camera model nearest in stamp within slop, else the latest one (camera info rarely changes)."""
        hit = self._camera.nearest(stamp_ns, self.slop_ns)
        if hit is not None:
            return hit[1]
        return self._camera.values[-1] if len(self._camera) else None

    def _pose_for(self, image: _PendingImage, decided: bool) -> np.ndarray | tuple[str, str] | None:
        # A pose stream wins over TF; with neither yet, wait on the (empty) pose stream.
        use_tf = not len(self._poses) and bool(self.tf.frames())
        return self._pose_from_tf(image, decided) if use_tf else self._pose_from_stream(image.stamp_ns, decided)

    def _pose_from_stream(self, stamp: int, decided: bool) -> np.ndarray | tuple[str, str] | None:
        at = f"image at {stamp} ns"
        poses = self._poses
        if not len(poses):
            return ("no pose: no pose or tf received", at) if decided else None
        span = poses.bracket(stamp)
        if span is not None:
            (i0, i1), (t0, t1) = span, (poses.stamps[span[0]], poses.stamps[span[1]])
            if i0 == i1:
                return poses.values[i0]
            if t1 - t0 <= self.max_pose_gap_ns:
                return interpolate_pose(poses.values[i0], poses.values[i1], (stamp - t0) / (t1 - t0))
        if not self._settled(poses, stamp, decided):
            return None
        hit = poses.nearest(stamp, self.slop_ns)
        if hit is not None:
            return hit[1]
        first, last = poses.stamps[0], poses.stamps[-1]
        if stamp < first:
            return "no pose: image older than the pose buffer", f"{at}, first pose at {first} ns"
        if stamp > last:
            return "no pose: image newer than the last pose", f"{at}, last pose at {last} ns"
        return "no pose: gap between poses too large", f"{at}, gap > {self.max_pose_gap_ns} ns"

    def tf_root(self, frame_id: str) -> str:
        """The root of the TF tree that contains ``frame_id``."""
        frame = frame_id.lstrip("/")
        while (parent := self.tf.parent_of(frame)) is not None:
            frame = parent
        return frame

    def _pose_from_tf(self, image: _PendingImage, decided: bool) -> np.ndarray | tuple[str, str] | None:
        at = f"image at {image.stamp_ns} ns"
        if not image.frame_id:
            return "no pose: image has no frame_id (needed for the tf lookup)", at
        fixed = self.fixed_frame or self.tf_root(image.frame_id)
        try:
            return self.tf.lookup(fixed, image.frame_id, image.stamp_ns)  # bracketed: interpolated
        except LookupError as exc:
            first_error = str(exc)
        # Wait while newer transforms may still bracket the stamp; then accept the nearest within slop.
        if not decided and (self._tf_newest is None or self._tf_newest < image.stamp_ns + self.max_pose_gap_ns):
            return None
        try:
            return self.tf.lookup(fixed, image.frame_id, image.stamp_ns, tolerance_ns=self.slop_ns)
        except LookupError:
            frames = ", ".join(self.tf.frames()) or "(none)"
            return (
                "no pose: tf lookup failed",
                f"{at}: no transform from {fixed!r} to {image.frame_id!r} ({first_error}); tf has frames {frames}",
            )

    def _build(
        self, image: _PendingImage, camera: CameraModel, pose: np.ndarray, optional: dict[str, np.ndarray | None]
    ) -> Frame | tuple[str, str]:
        at = f"image at {image.stamp_ns} ns"
        H, W = image.rgb.shape[:2]
        if (camera.width, camera.height) != (W, H):
            sizes = f"image {W}x{H}, camera_info {camera.width}x{camera.height}"
            return "image size differs from camera_info", f"{at}: {sizes}"
        if not is_rigid(pose, tol=1e-4):
            return "invalid pose", f"{at}: interpolated pose is not rigid"
        for name, arr in optional.items():
            if arr is not None and arr.shape != (H, W):
                sizes = f"{name} {arr.shape[1]}x{arr.shape[0]}, image {W}x{H}"
                return f"{name} size differs from the image", f"{at}: {sizes}"
        rgb, K = image.rgb, camera.K.copy()
        if camera.needs_rectification:
            pose = np.asarray(pose) @ camera.raw_T_rectified  # the rectified image's camera is rotated by R
            try:
                rgb, K = msg_adapters.undistort_image(rgb, camera)
                optional = {
                    k: None if v is None else msg_adapters.undistort_depth(v, camera) if k == "depth"
                    else msg_adapters.undistort_image(v, camera, interpolation="nearest")[0]
                    for k, v in optional.items()
                }
            except ValueError as exc:
                return "cannot undistort", f"{at}: {exc}"
        return Frame(
            index=-1,  # set by _decide, in emission order
            stamp_ns=image.stamp_ns,
            rgb=rgb,
            K=K,
            pose_c2w=np.asarray(pose, dtype=np.float64).copy(),
            depth=optional["depth"],
            gt_objects=optional["objects"],
            gt_parts=optional["parts"],
            frame_id=image.frame_id,
        )


# ----- topics of a bag -------------------------------------------------------------------------------------------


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
    labels_topic: str | None = "/opennerf/gt/labels"
    """Optional std_msgs/String with the SceneLabels JSON."""
    slop_s: float = 0.02
    """Largest stamp difference (seconds) between an image and the samples matched to it."""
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
    camera_info: str
    pose: str | None
    pose_type: str | None
    tf: list[str]
    fixed_frame: str | None
    depth: str | None = None
    objects: str | None = None
    parts: str | None = None
    labels: str | None = None
    slop_ns: int = 20_000_000

    def roles(self) -> dict[str, str]:
        """topic -> role ("image", "camera_info", "pose", "tf", "depth", "gt objects", "gt parts", "gt labels")."""
        out = {self.image: "image", self.camera_info: "camera_info"}
        if self.pose:
            out[self.pose] = "pose"
        for t in self.tf:
            out[t] = "tf"
        for topic, role in ((self.depth, "depth"), (self.objects, "gt objects"), (self.parts, "gt parts"),
                            (self.labels, "gt labels")):
            if topic:
                out[topic] = role
        return out

    def topics(self) -> list[str]:
        return list(self.roles())

    def describe(self) -> str:
        """One line: what replay reads, e.g. "image /camera/image_raw (Image), pose /camera/pose (PoseStamped)"."""
        parts = [f"image {self.image} ({_short(self.image_type)})", f"camera_info {self.camera_info}"]
        if self.pose:
            parts.append(f"pose {self.pose} ({_short(self.pose_type or '')})")
        else:
            parts.append(f"pose from {' + '.join(self.tf)} (fixed frame {self.fixed_frame or 'the tf root'})")
        for label, topic in (("depth", self.depth), ("gt objects", self.objects), ("gt parts", self.parts),
                             ("gt labels", self.labels)):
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
        else:
            raise BagError(
                f"no camera_info: expected a sensor_msgs/CameraInfo topic {config.camera_info_topic} (or {sibling}) "
                f"for image topic {image}. {listing}"
            )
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
        if "/tf" not in tf and "/tf_static" not in tf:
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
        labels=_optional(types, config.labels_topic, (STRING_TYPE,), "gt labels", bag_topics,
                         config.is_explicit("labels_topic")),
        slop_ns=int(round(config.slop_s * 1e9)),
    )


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
        streams = (("depth", self.topics.depth), ("objects", self.topics.objects), ("parts", self.topics.parts))
        return FrameAssembler(
            slop_ns=self.topics.slop_ns,
            max_pending=self._max_pending,
            fixed_frame=self.topics.fixed_frame,
            # Streams the bag has messages on are waited for from the first image on (they may be logged later).
            expected_streams=tuple(name for name, topic in streams if topic and counts.get(topic, 0) > 0),
        )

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


__all__ = [
    "BagFrameSource",
    "FrameAssembler",
    "FrameStats",
    "ResolvedTopics",
    "TopicConfig",
    "depth_to_metres",
    "resolve_topics",
    "topic_listing",
]
