"""Matching image / camera_info / pose / tf / depth / annotation streams into posed frames.

One code path for every source: :class:`FrameAssembler` is fed already-converted numpy data (by the bag replay in
:class:`ros2_opennerf.bag_frames.BagFrameSource` and by the live node) and emits
:class:`opennerf_core.types.Frame` objects in stamp order. Streams are matched by header stamp: an image becomes a
frame when it has a camera model, a pose (interpolated between the bracketing pose samples, or the nearest one within
``slop_ns``) and, for the optional streams that have data, the depth / annotation image nearest in stamp within
``slop_ns``.

Conventions: the pose stream (PoseStamped / Odometry) gives the pose of the camera *optical* frame (the image's
frame) in the fixed frame; with TF, the pose is looked up from the fixed frame to the image's ``frame_id``.
"""

from __future__ import annotations

import bisect
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import msg_adapters
from msg_adapters import CameraModel, StampedTransform
from opennerf_core.transforms import TransformBuffer, interpolate_pose, is_rigid
from opennerf_core.types import Frame

ANNOTATION_KINDS = ("objects", "parts", "gt_depth")
"""Ground-truth image streams: ids (``/opennerf/gt/objects``, ``/opennerf/gt/parts``) and depth
(``/opennerf/gt/depth``, for the simulated backend; ``Frame.gt_depth``)."""

UNKNOWN_POSE = np.full((4, 4), np.nan)
"""The pose of a frame whose pose is not known yet (``pose_mode`` optional / none); frames get a copy."""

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
    """stream ("image", "camera_info", "pose", "transform", "depth", "objects", "parts", "gt_depth") -> messages
    added."""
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
        pose_mode: str = "required",
        camera_optional: bool = False,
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
            kinds = ", ".join(("depth", *ANNOTATION_KINDS))
            raise ValueError(f"expected_streams: {sorted(unknown)} unknown; expected some of {kinds}")
        self.expected_streams = tuple(expected_streams)
        if pose_mode not in ("required", "optional", "none"):
            raise ValueError(f"pose_mode {pose_mode!r}: expected required, optional or none")
        self.pose_mode = pose_mode
        """"required": an image without a pose is dropped; "optional": such an image becomes a frame with a NaN
        pose (poses come later, e.g. from structure from motion, and the stream's poses are a reference); "none":
        no pose is waited for, every frame has a NaN pose."""
        self.camera_optional = bool(camera_optional)
        """No camera_info stream: frames get a NaN ``K`` (intrinsics come later, e.g. from structure from motion)."""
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
        self._depth_newest: int | None = None  # stamp of the newest depth image received (kept past pruning)
        self._depth_oldest: int | None = None  # stamp of the first depth image received
        self._depth_matched: int | None = None  # stamp of the newest frame emitted with its depth image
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
        self._depth_newest = max(self._depth_newest or int(stamp_ns), int(stamp_ns))
        self._depth_oldest = int(stamp_ns) if self._depth_oldest is None else min(self._depth_oldest, int(stamp_ns))
        return None

    def depth_streaming(self, stamp_ns: int, window_ns: int) -> bool:
        """Whether the depth stream runs at ``stamp_ns``: a depth image stamped later, or at most ``window_ns``
        earlier, has arrived. A frame without depth at such a time lost its own depth image (a best-effort stream
        drops messages); one after the stream stopped is a frame of an RGB-only stretch."""
        return self._depth_newest is not None and self._depth_newest >= int(stamp_ns) - int(window_ns)

    def depth_unmatched_ns(self, stamp_ns: int) -> int:
        """How long, in stamps up to ``stamp_ns``, the depth stream has run without a frame matched to one of its
        images: since the newest frame emitted with depth, or since the first depth image; 0 without depth."""
        if self._depth_oldest is None:
            return 0
        since = self._depth_oldest if self._depth_matched is None else max(self._depth_oldest, self._depth_matched)
        return max(0, int(stamp_ns) - since)

    def add_annotation(self, kind: str, stamp_ns: int, ids: np.ndarray) -> str | None:
        """One [H, W] integer id image of ``kind`` "objects" or "parts" (0 = none), or the ground-truth depth of
        ``kind`` "gt_depth" (uint16 millimetres or float metres)."""
        if kind not in self._annotations:
            expected = ", ".join(ANNOTATION_KINDS)
            return self.record_drop("invalid annotation", f"kind {kind!r}: expected one of {expected}")
        self._stats.received[kind] += 1
        if kind == "gt_depth":
            try:
                self._annotations[kind].add(int(stamp_ns), depth_to_metres(ids))
            except ValueError as exc:
                return self.record_drop("invalid annotation", f"gt depth: {exc}")
            return None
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
            if result.depth is not None:
                self._depth_matched = max(self._depth_matched or result.stamp_ns, result.stamp_ns)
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
        if camera is None and not self.camera_optional:
            return ("no camera_info", at) if decided else None
        pose = UNKNOWN_POSE if self.pose_mode == "none" else self._pose_for(image, decided)
        if pose is None:
            return None
        if isinstance(pose, tuple):
            if self.pose_mode != "optional":
                return pose
            pose = UNKNOWN_POSE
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
        self, image: _PendingImage, camera: CameraModel | None, pose: np.ndarray,
        optional: dict[str, np.ndarray | None],
    ) -> Frame | tuple[str, str]:
        at = f"image at {image.stamp_ns} ns"
        H, W = image.rgb.shape[:2]
        if camera is not None and (camera.width, camera.height) != (W, H):
            sizes = f"image {W}x{H}, camera_info {camera.width}x{camera.height}"
            return "image size differs from camera_info", f"{at}: {sizes}"
        if pose is not UNKNOWN_POSE and not is_rigid(pose, tol=1e-4):
            return "invalid pose", f"{at}: interpolated pose is not rigid"
        for name, arr in optional.items():
            if arr is not None and arr.shape != (H, W):
                sizes = f"{name} {arr.shape[1]}x{arr.shape[0]}, image {W}x{H}"
                return f"{name} size differs from the image", f"{at}: {sizes}"
        rgb, K = image.rgb, (np.full((3, 3), np.nan) if camera is None else camera.K.copy())
        if camera is not None and camera.needs_rectification:
            pose = np.asarray(pose) @ camera.raw_T_rectified  # the rectified image's camera is rotated by R
            try:
                rgb, K = msg_adapters.undistort_image(rgb, camera)
                optional = {
                    k: None if v is None else msg_adapters.undistort_depth(v, camera) if k in ("depth", "gt_depth")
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
            gt_depth=optional["gt_depth"],
            frame_id=image.frame_id,
        )
