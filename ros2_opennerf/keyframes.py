"""Keyframe selection and the bounded keyframe buffer of the live node (pure python + numpy, no ROS).

Selection (:class:`KeyframeSelector`): a posed frame becomes a keyframe when the camera has moved at least
``min_translation`` metres or turned at least ``min_rotation_deg`` degrees since the last keyframe, or when
``max_interval_s`` seconds passed since it (0 = never by time alone); never sooner than ``min_interval_s`` after it.

Buffer (:class:`KeyframeBuffer`): at most ``max_keyframes`` keyframes and ``max_memory_mb`` of their arrays. Policy at
the cap: drop the *most redundant* keyframe, i.e. the older one of the closest pair of keyframe poses (distance =
translation + ``rotation_weight`` x angle), never the newest keyframe. The cap keeps the training set spread over the
places the camera has been, rather than forgetting the oldest places (FIFO) or refusing new views. The fused embedding
table keeps what the dropped keyframe contributed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def pose_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Translation (metres) and rotation angle (radians) between two [4, 4] poses."""
    translation = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    cos = (float(np.trace(a[:3, :3].T @ b[:3, :3])) - 1.0) / 2.0
    return translation, math.acos(min(1.0, max(-1.0, cos)))


@dataclass
class SelectionConfig:
    """Thresholds of keyframe selection."""

    min_translation: float = 0.05
    """Metres moved since the last keyframe that make a new keyframe."""
    min_rotation_deg: float = 5.0
    """Degrees turned since the last keyframe that make a new keyframe."""
    min_interval_s: float = 0.0
    """No keyframe sooner than this after the last one (seconds, stamps)."""
    max_interval_s: float = 0.0
    """A keyframe after this long even without motion (seconds; 0 = never by time alone)."""

    def validate(self) -> None:
        """Raise ValueError naming the first field out of range."""
        for name in ("min_translation", "min_rotation_deg", "min_interval_s", "max_interval_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"keyframe {name}: expected a finite value >= 0, got {value}")


class KeyframeSelector:
    """Decides which posed frames become keyframes; ``consider`` is O(1) and remembers the accepted ones."""

    def __init__(self, config: SelectionConfig | None = None) -> None:
        self.config = config or SelectionConfig()
        self.config.validate()
        self._last: tuple[int, np.ndarray] | None = None  # (stamp_ns, pose [4, 4]) of the last keyframe

    def reset(self) -> None:
        self._last = None

    def consider(self, stamp_ns: int, pose: np.ndarray) -> tuple[bool, str]:
        """(accepted, why) for a frame at ``stamp_ns`` with pose [4, 4]; an accepted frame becomes the reference."""
        accepted, why = self.decide(stamp_ns, pose)
        if accepted:
            self._last = (int(stamp_ns), np.asarray(pose, dtype=np.float64).copy())
        return accepted, why

    def decide(self, stamp_ns: int, pose: np.ndarray) -> tuple[bool, str]:
        """Like :meth:`consider` without remembering the frame."""
        if self._last is None:
            return True, "first keyframe"
        c = self.config
        last_stamp, last_pose = self._last
        dt = (int(stamp_ns) - last_stamp) * 1e-9
        if dt < c.min_interval_s:
            return False, f"{dt:.3f} s after the last keyframe (min_interval_s {c.min_interval_s})"
        moved, turned = pose_distance(np.asarray(pose, dtype=np.float64), last_pose)
        if moved >= c.min_translation:
            return True, f"moved {moved:.3f} m"
        if math.degrees(turned) >= c.min_rotation_deg:
            return True, f"turned {math.degrees(turned):.1f} deg"
        if c.max_interval_s > 0 and dt >= c.max_interval_s:
            return True, f"{dt:.1f} s since the last keyframe"
        return False, f"moved {moved:.3f} m, turned {math.degrees(turned):.1f} deg: too close to the last keyframe"


def most_redundant(poses: list[np.ndarray], rotation_weight: float = 0.5) -> int:
    """Index of the keyframe to drop: the older of the closest pair of poses [4, 4], never the last one.

    Distance = translation (m) + ``rotation_weight`` x angle (rad). Needs at least two poses.
    """
    n = len(poses)
    if n < 2:
        raise ValueError(f"most_redundant: expected at least 2 poses, got {n}")
    P = np.stack([np.asarray(p, dtype=np.float64) for p in poses])  # [N, 4, 4]
    t = P[:, :3, 3]
    R = P[:, :3, :3]
    trans = np.linalg.norm(t[:, None] - t[None], axis=-1)  # [N, N]
    cos = (np.einsum("iab,jab->ij", R, R) - 1.0) / 2.0  # trace(Ri^T Rj)
    dist = trans + rotation_weight * np.arccos(np.clip(cos, -1.0, 1.0))
    dist[np.arange(n), np.arange(n)] = np.inf
    i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
    return int(min(i, j))  # the older of the pair; min < n - 1 always, so the newest survives


@dataclass
class BufferConfig:
    """Bounds of the keyframe buffer."""

    max_keyframes: int = 300
    """Keyframes kept at most."""
    max_memory_mb: float = 2048.0
    """Memory of the keyframes' arrays (images, depth, 2D-stage maps) kept at most, MiB."""
    rotation_weight: float = 0.5
    """Metres that one radian of rotation counts for when finding the most redundant keyframe."""

    def validate(self) -> None:
        if self.max_keyframes < 2:
            raise ValueError(f"max_keyframes: expected at least 2, got {self.max_keyframes}")
        if not (math.isfinite(self.max_memory_mb) and self.max_memory_mb > 0):
            raise ValueError(f"max_keyframe_memory_mb: expected a finite value > 0, got {self.max_memory_mb}")
        if not (math.isfinite(self.rotation_weight) and self.rotation_weight >= 0):
            raise ValueError(f"rotation_weight: expected a finite value >= 0, got {self.rotation_weight}")


class KeyframeBuffer:
    """Bookkeeping of the keyframes held (pose and bytes of each, in the engine's order) and the cap policy.

    The buffer does not own the keyframes: the caller adds and removes them in the engine in the same order.
    """

    def __init__(self, config: BufferConfig | None = None) -> None:
        self.config = config or BufferConfig()
        self.config.validate()
        self.poses: list[np.ndarray] = []
        self.sizes: list[int] = []
        self.dropped = 0
        """Keyframes dropped at the cap so far."""

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def nbytes(self) -> int:
        return int(sum(self.sizes))

    def add(self, pose: np.ndarray, nbytes: int) -> None:
        self.poses.append(np.asarray(pose, dtype=np.float64).copy())
        self.sizes.append(int(nbytes))

    def remove(self, position: int) -> None:
        del self.poses[position], self.sizes[position]

    def over_cap(self) -> bool:
        if len(self) < 2:
            return False  # the newest keyframe is always kept
        return len(self) > self.config.max_keyframes or self.nbytes > self.config.max_memory_mb * 2**20

    def evictions(self) -> list[int]:
        """Positions to remove, one after the other (each index is valid after the previous removal), until the
        buffer is within its caps; the buffer's own bookkeeping is updated."""
        out = []
        while self.over_cap():
            position = most_redundant(self.poses, self.config.rotation_weight)
            self.remove(position)
            self.dropped += 1
            out.append(position)
        return out


def keyframe_nbytes(*arrays: np.ndarray | None) -> int:
    """Bytes held by a keyframe's arrays (None ignored)."""
    return int(sum(a.nbytes for a in arrays if a is not None))
