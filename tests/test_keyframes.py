"""Keyframe selection thresholds and the bounded buffer's drop-the-most-redundant policy."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ros2_opennerf.keyframes import (
    BufferConfig,
    KeyframeBuffer,
    KeyframeSelector,
    SelectionConfig,
    keyframe_nbytes,
    most_redundant,
    pose_distance,
)


def pose(x: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[0, 3] = x
    return T


S = 1_000_000_000


def test_pose_distance_matches_construction():
    t, r = pose_distance(pose(0.0, 0.0), pose(0.3, 30.0))
    assert t == pytest.approx(0.3)
    assert math.degrees(r) == pytest.approx(30.0)


def test_selection_by_translation_rotation_and_time():
    sel = KeyframeSelector(SelectionConfig(min_translation=0.1, min_rotation_deg=10.0, min_interval_s=0.5,
                                           max_interval_s=5.0))
    assert sel.consider(0, pose())[0]  # the first frame always
    assert not sel.consider(1 * S, pose(0.05))[0]  # too little motion
    assert not sel.consider(S // 10, pose(1.0))[0]  # moved, but sooner than min_interval_s
    assert sel.consider(2 * S, pose(0.15))[0]  # moved 0.15 m from the first keyframe
    assert not sel.consider(3 * S, pose(0.15, 5.0))[0]
    ok, why = sel.consider(4 * S, pose(0.15, 12.0))
    assert ok and "turned" in why
    ok, why = sel.consider(10 * S, pose(0.15, 12.0))  # standing still for 6 s
    assert ok and "since the last keyframe" in why


def test_selection_rejects_bad_config():
    with pytest.raises(ValueError, match="min_translation"):
        KeyframeSelector(SelectionConfig(min_translation=-1.0))


def test_most_redundant_drops_older_of_closest_pair_never_newest():
    poses = [pose(0.0), pose(1.0), pose(1.02), pose(3.0)]
    assert most_redundant(poses) == 1
    # The closest pair includes the newest keyframe: the older of the two goes.
    assert most_redundant([pose(0.0), pose(2.0), pose(2.01)]) == 1
    # Rotation counts: same place, different heading is not redundant.
    assert most_redundant([pose(0.0, 0.0), pose(0.0, 90.0), pose(0.5, 0.0), pose(0.52, 0.0)]) == 2


def test_buffer_caps_count_and_memory_keeping_spread():
    buf = KeyframeBuffer(BufferConfig(max_keyframes=3, max_memory_mb=1000.0))
    removed = []
    for x in (0.0, 1.0, 1.01, 2.0):
        buf.add(pose(x), 10)
        removed += buf.evictions()
    assert removed == [1]  # the keyframe at 1.0 (nearly the same as 1.01)
    assert [p[0, 3] for p in buf.poses] == [0.0, 1.01, 2.0]
    assert buf.dropped == 1

    mem = KeyframeBuffer(BufferConfig(max_keyframes=100, max_memory_mb=2.5))
    for x in range(5):
        mem.add(pose(float(x) * (0.1 if x < 3 else 1.0)), 2**20)
        mem.evictions()
    assert len(mem) == 2 and mem.nbytes <= 2.5 * 2**20
    assert mem.poses[-1][0, 3] == 4.0  # the newest survives


def test_keyframe_nbytes():
    assert keyframe_nbytes(np.zeros((2, 3), np.uint8), None, np.zeros(4, np.float32)) == 6 + 16
