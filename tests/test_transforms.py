"""opennerf_core.transforms against scipy's Rotation and hand-computed chains."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from opennerf_core.transforms import (
    TransformBuffer,
    interpolate_pose,
    invert_transform,
    is_rigid,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
    slerp_quaternion,
)

RNG = np.random.default_rng(0)


def random_pose(rng=RNG) -> np.ndarray:
    return make_transform(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3))


def test_quaternion_matrix_against_scipy():
    for q in Rotation.random(50, random_state=1).as_quat():  # scipy uses (x, y, z, w) too
        np.testing.assert_allclose(quaternion_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)
        back = matrix_to_quaternion(Rotation.from_quat(q).as_matrix())
        np.testing.assert_allclose(back, q if q[3] >= 0 else -q, atol=1e-9)


def test_quaternion_is_normalised_and_bad_ones_raise():
    np.testing.assert_allclose(quaternion_to_matrix([0, 0, 0, 5.0]), np.eye(3))
    for bad in ([0, 0, 0, 0], [np.nan, 0, 0, 1], [0, 0, 1]):
        with pytest.raises(ValueError, match="quaternion"):
            quaternion_to_matrix(bad)


def test_matrix_to_quaternion_near_180_degrees():
    for axis in np.eye(3):
        R = Rotation.from_rotvec(np.pi * axis).as_matrix()
        np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-12)


def test_is_rigid():
    T = random_pose()
    assert is_rigid(T)
    assert not is_rigid(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection
    scaled = T.copy()
    scaled[:3, :3] *= 1.01
    assert not is_rigid(scaled)
    assert is_rigid(scaled, tol=0.1)
    bad_row = T.copy()
    bad_row[3, 0] = 0.5
    assert not is_rigid(bad_row)
    assert not is_rigid(np.eye(3))
    nan = T.copy()
    nan[0, 3] = np.nan
    assert not is_rigid(nan)


def test_invert_transform():
    T = random_pose()
    np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)


def test_interpolate_pose_against_scipy_slerp():
    T0, T1 = random_pose(), random_pose()
    rotations = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    for alpha in (0.0, 0.25, 0.5, 0.9, 1.0):
        T = interpolate_pose(T0, T1, alpha)
        np.testing.assert_allclose(T[:3, :3], Slerp([0, 1], rotations)(alpha).as_matrix(), atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], (1 - alpha) * T0[:3, 3] + alpha * T1[:3, 3], atol=1e-12)


def test_slerp_takes_the_short_way_and_handles_parallel():
    q = np.array([0.0, 0.0, np.sin(0.05), np.cos(0.05)])
    np.testing.assert_allclose(np.abs(slerp_quaternion(q, -q, 0.5)), np.abs(q), atol=1e-12)
    qa = Rotation.from_euler("z", 10, degrees=True).as_quat()
    qb = -Rotation.from_euler("z", 30, degrees=True).as_quat()
    mid = Rotation.from_quat(slerp_quaternion(qa, qb, 0.5)).as_euler("xyz", degrees=True)
    np.testing.assert_allclose(mid, [0, 0, 20], atol=1e-9)


def _tree():
    """map -> odom (dynamic) -> base (dynamic) -> camera (static) -> optical (static); map -> landmark (static)."""
    buf = TransformBuffer()
    T_map_odom = [random_pose(), random_pose()]
    T_odom_base = [random_pose(), random_pose()]
    T_base_cam, T_cam_opt, T_map_lm = random_pose(), random_pose(), random_pose()
    for stamp, a, b in zip((100, 200), T_map_odom, T_odom_base):
        buf.add("map", "odom", stamp, a)
        buf.add("odom", "base", stamp, b)
    buf.add("base", "camera", 0, T_base_cam, static=True)
    buf.add("camera", "optical", 0, T_cam_opt, static=True)
    buf.add("/map", "landmark", 0, T_map_lm, static=True)  # leading '/' is dropped like tf2
    return buf, T_map_odom, T_odom_base, T_base_cam, T_cam_opt, T_map_lm


def test_chain_across_frames_at_sample_stamps_both_directions():
    buf, T_map_odom, T_odom_base, T_base_cam, T_cam_opt, _ = _tree()
    expected = T_map_odom[1] @ T_odom_base[1] @ T_base_cam @ T_cam_opt
    np.testing.assert_allclose(buf.lookup("map", "optical", 200), expected, atol=1e-12)
    np.testing.assert_allclose(buf.lookup("optical", "map", 200), np.linalg.inv(expected), atol=1e-9)
    point = np.array([0.3, -0.2, 2.0, 1.0])  # in optical
    np.testing.assert_allclose(buf.lookup("map", "optical", 200) @ point, expected @ point, atol=1e-12)


def test_interpolation_at_middle_stamp_matches_hand_computation():
    buf, T_map_odom, T_odom_base, T_base_cam, T_cam_opt, T_map_lm = _tree()
    alpha = 0.3  # stamp 130 between 100 and 200

    def by_hand(T0, T1):
        R = Slerp([0, 1], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))(alpha).as_matrix()
        return make_transform(R, (1 - alpha) * T0[:3, 3] + alpha * T1[:3, 3])

    map_optical = by_hand(*T_map_odom) @ by_hand(*T_odom_base) @ T_base_cam @ T_cam_opt
    np.testing.assert_allclose(buf.lookup("map", "optical", 130), map_optical, atol=1e-9)
    # Across branches through the common ancestor "map": landmark <- map -> ... -> optical.
    np.testing.assert_allclose(buf.lookup("landmark", "optical", 130), np.linalg.inv(T_map_lm) @ map_optical, atol=1e-9)
    # A sub-chain that never reaches the root.
    np.testing.assert_allclose(buf.lookup("camera", "optical", 130), T_cam_opt, atol=1e-12)
    np.testing.assert_allclose(buf.lookup("base", "odom", 130), np.linalg.inv(by_hand(*T_odom_base)), atol=1e-9)


def test_static_edges_hold_at_any_time_and_identity_for_same_frame():
    buf, *_, T_base_cam, T_cam_opt, _ = _tree()
    for stamp in (-(10**12), 0, 150, 10**15, None):
        np.testing.assert_allclose(buf.lookup("base", "optical", stamp), T_base_cam @ T_cam_opt, atol=1e-12)
    np.testing.assert_array_equal(buf.lookup("odom", "odom", 5), np.eye(4))


def test_latest_and_tolerance():
    buf, T_map_odom, T_odom_base, *_ = _tree()
    np.testing.assert_allclose(buf.lookup("map", "base", None), T_map_odom[1] @ T_odom_base[1], atol=1e-12)
    np.testing.assert_allclose(buf.lookup("map", "base", 205, tolerance_ns=10), T_map_odom[1] @ T_odom_base[1])
    np.testing.assert_allclose(buf.lookup("map", "base", 95, tolerance_ns=10), T_map_odom[0] @ T_odom_base[0])
    assert not buf.can_transform("map", "base", 211, tolerance_ns=10)


def test_lookup_errors_are_clear():
    buf, *_ = _tree()
    with pytest.raises(LookupError, match=r"'nowhere' is unknown; known frames: base, camera, landmark, map"):
        buf.lookup("map", "nowhere", 150)
    with pytest.raises(
        LookupError, match=r"'(map|odom)' -> '(odom|base)' at 300 ns .*available from 100 ns .* to 200 ns"
    ):
        buf.lookup("map", "base", 300)
    buf.add("world", "other", 0, np.eye(4), static=True)
    with pytest.raises(LookupError, match="not connected"):
        buf.lookup("map", "other", 150)


def test_frames_reparent_cycles_and_limit():
    buf = TransformBuffer(max_samples_per_edge=3)
    for stamp in (50, 10, 40, 20, 30):  # out of order on purpose
        buf.add("a", "b", stamp, make_transform(t=[stamp, 0, 0]))
    assert buf.time_range("b") == (30, 50)  # the two oldest were dropped
    np.testing.assert_allclose(buf.lookup("a", "b", 35)[:3, 3], [35, 0, 0])
    assert buf.frames() == ["a", "b"]
    with pytest.raises(ValueError, match="cycle"):
        buf.add("b", "a", 0, np.eye(4))
    with pytest.raises(ValueError, match="rigid"):
        buf.add("a", "c", 0, np.diag([2.0, 1, 1, 1]))
    buf.add("z", "b", 60, np.eye(4))  # re-parenting replaces the edge
    assert buf.parent_of("b") == "z" and buf.time_range("b") == (60, 60)
