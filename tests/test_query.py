"""Relevancy, the paper's level choice (part rule, background level), decomposition thresholds and oriented boxes."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from opennerf_core.query import (
    OrientedBox,
    choose_level,
    decomposition_threshold,
    normalize,
    oriented_box,
    pairwise_relevancy,
    point_pixels,
    relevancy,
)


def part_scores(n_above: int, total: int = 1000, object_max: float = 0.5, seed: int = 0) -> np.ndarray:
    """``total`` part relevancies of which exactly ``n_above`` exceed ``object_max`` (one equals it exactly)."""
    rng = np.random.default_rng(seed)
    below = rng.uniform(-1.0, object_max, total - n_above)
    below[0] = object_max  # equal is not "exceeds"
    above = object_max + rng.uniform(1e-6, 1.0, n_above)
    return rng.permutation(np.concatenate([below, above]))


def levels(rel_object, rel_part=None, rel_background=None):
    out = {"object": rel_object}
    if rel_part is not None:
        out["part"] = rel_part
    if rel_background is not None:
        out["background"] = rel_background
    return out


@pytest.mark.parametrize("n", [1, 5, 100, 250])
def test_part_level_rule_threshold_is_exactly_n(n):
    rng = np.random.default_rng(n)
    rel_object = rng.uniform(-1.0, 0.5, 2000)
    rel_object[7] = 0.5  # the object level's maximum
    assert choose_level(levels(rel_object, part_scores(n)), min_pixels=n) == "part"
    assert choose_level(levels(rel_object, part_scores(n - 1)), min_pixels=n) == "object"
    assert choose_level(levels(rel_object, part_scores(n + 3)), min_pixels=n) == "part"


def test_part_level_rule_default_is_the_papers_100():
    rel_object = np.full(500, 0.5)
    assert choose_level(levels(rel_object, part_scores(100))) == "part"
    assert choose_level(levels(rel_object, part_scores(99))) == "object"


def test_part_level_rule_counts_strictly_greater_values_on_images():
    rel_object = np.zeros((10, 10))
    rel_object[3, 3] = 0.2
    rel_part = np.full((10, 10), 0.2)  # equal to the object maximum everywhere: not "above"
    assert choose_level(levels(rel_object, rel_part), min_pixels=1) == "object"
    rel_part[:2] = 0.2000001  # 20 pixels above
    assert choose_level(levels(rel_object, rel_part), min_pixels=20) == "part"
    assert choose_level(levels(rel_object, rel_part), min_pixels=21) == "object"


def test_part_level_rule_without_part_level_or_values():
    assert choose_level(levels(np.zeros(10))) == "object"
    assert choose_level(levels(np.zeros(0), np.ones(1000))) == "object"
    with pytest.raises(ValueError, match="lack 'object'"):
        choose_level({"part": np.ones(3)})


def test_background_level_wins_when_n_of_its_pixels_beat_the_chosen_levels_maximum():
    rel_object = np.full(500, 0.5)
    # Object chosen (no part pixel above 0.5): background needs N pixels above the object's 0.5.
    assert choose_level(levels(rel_object, part_scores(0), np.full(500, 0.5))) == "object"  # equal: not above
    assert choose_level(levels(rel_object, part_scores(0), np.full(500, 0.49))) == "object"
    bg = np.full(500, 0.3)
    bg[11] = 0.51  # one pixel above: the paper's comparison of maxima would take it; noise, not a level
    assert choose_level(levels(rel_object, part_scores(0), bg)) == "object"
    bg[:100] = 0.51
    assert choose_level(levels(rel_object, part_scores(0), bg)) == "background"
    assert choose_level(levels(rel_object, part_scores(0), bg), min_pixels=101) == "object"
    # Part chosen: background is compared with the part level's maximum, not the object level's.
    rel_part = part_scores(150)
    assert choose_level(levels(rel_object, rel_part, bg)) == "part"
    bg[:100] = float(rel_part.max()) + 1e-6
    assert choose_level(levels(rel_object, rel_part, bg)) == "background"
    # A part level with too few pixels above the object does not raise the bar for background.
    few, bg = part_scores(20), np.full(500, 0.3)
    bg[:100] = 0.55
    assert few.max() > 0.55
    assert choose_level(levels(rel_object, few, bg)) == "background"
    assert choose_level(levels(rel_object, None, bg)) == "background"
    # On points each value counts the pixels it stands for.
    pixels = np.ones(500)
    pixels[0] = 100.0
    bg = np.full(500, 0.3)
    bg[0] = 0.55
    assert choose_level(levels(rel_object, None, bg), 100, pixels) == "background"
    assert choose_level(levels(rel_object, None, bg), 101, pixels) == "object"


def test_part_rule_on_points_sums_each_points_pixels():
    rel_object = np.full(6, 0.5)
    rel_part = np.array([0.6, 0.7, 0.4, 0.8, 0.5, 0.1])  # points 0, 1 and 3 beat the object maximum
    pixels = np.array([30.0, 40.0, 500.0, 29.0, 500.0, 500.0])
    assert choose_level(levels(rel_object, rel_part), 99, pixels) == "part"  # 30 + 40 + 29 = 99 pixels
    assert choose_level(levels(rel_object, rel_part), 100, pixels) == "object"
    assert choose_level(levels(rel_object, rel_part), 3) == "part"  # without pixels a value counts as one


def test_point_pixels_is_the_voxel_face_seen_from_the_camera():
    K = np.array([[200.0, 0, 100], [0, 200.0, 75], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    pts = np.array([[1.0, 2.0, 4.0], [1.0, 2.0, 5.0], [1.0, 2.0, 3.01], [1.0, 0.0, 3.0]])
    got = point_pixels(pts, K, c2w, voxel=0.01)
    # 1 cm at 1 m through f = 200 px is 2 px across: 4 pixels; at 2 m 1; nearer than 5 cm counts as 5 cm; the
    # distance, not the depth along the axis (a point beside the camera counts too).
    np.testing.assert_allclose(got, [4.0, 1.0, (200 * 0.01 / 0.05) ** 2, 1.0])


def test_relevancy_is_the_dot_product_with_the_normalised_text():
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(4, 5, 16)).astype(np.float32)
    text = rng.normal(size=16).astype(np.float32) * 7.0
    ref = np.einsum("hwd,d->hw", emb, text / np.linalg.norm(text))
    np.testing.assert_allclose(relevancy(emb, text), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(normalize(rng.normal(size=(3, 8))), axis=-1), 1.0, rtol=1e-12)


def test_pairwise_relevancy_is_min_over_negatives_of_the_softmax():
    rng = np.random.default_rng(1)
    pos = rng.uniform(-1, 1, 50)
    neg = rng.uniform(-1, 1, (50, 4))
    t = 10.0
    ref = np.min(np.exp(t * pos[:, None]) / (np.exp(t * pos[:, None]) + np.exp(t * neg)), axis=-1)
    np.testing.assert_allclose(pairwise_relevancy(pos, neg, t), ref, rtol=1e-10)
    # A query that beats every negative scores above 0.5, one that loses to any scores below.
    assert pairwise_relevancy(np.array([0.9]), np.array([[0.1, 0.2]]))[0] > 0.5
    assert pairwise_relevancy(np.array([0.1]), np.array([[0.0, 0.3]]))[0] < 0.5


def test_decomposition_threshold():
    values = np.array([0.0, 1.0, 2.0, 3.0, 10.0])
    assert decomposition_threshold(values, 0.5) == pytest.approx(2.0 + 0.5 * (10.0 - 2.0))
    assert decomposition_threshold(values, 0.0) == pytest.approx(2.0)
    assert decomposition_threshold(values, 1.0) == pytest.approx(10.0)
    assert decomposition_threshold(values, 0.5, absolute=0.7) == pytest.approx(0.7)
    assert decomposition_threshold(np.zeros(0), 0.5) == float("inf")


def box_points(center, yaw, size, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    local = (rng.random((n, 3)) - 0.5) * np.asarray(size)
    R = Rotation.from_euler("z", yaw).as_matrix()
    return local @ R.T + np.asarray(center), R


def test_oriented_box_recovers_a_yawed_box():
    center, size = np.array([0.3, -0.2, 0.9]), np.array([0.4, 0.1, 0.2])
    pts, R = box_points(center, 0.6, size)
    box = oriented_box(pts)
    np.testing.assert_allclose(box.center, center, atol=0.01)
    # Extents are the 2nd..98th percentile: 96 % of the true size along each axis.
    np.testing.assert_allclose(np.sort(box.size), np.sort(size * 0.96), rtol=0.05)
    assert abs(abs(box.rotation[:, 0] @ R[:, 0]) - 1.0) < 1e-3  # the long axis is found
    np.testing.assert_allclose(box.rotation[:, 2], [0, 0, 1], atol=1e-12)  # gravity aligned
    np.testing.assert_allclose(box.rotation.T @ box.rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(box.rotation) == pytest.approx(1.0)


def test_oriented_box_of_no_points():
    box = oriented_box(np.zeros((0, 3)))
    assert np.all(box.size == 0) and np.all(box.center == 0)


@pytest.mark.parametrize("seed", range(6))
def test_quaternion_matches_scipy(seed):
    R = Rotation.random(random_state=seed).as_matrix()
    q = OrientedBox(np.zeros(3), R, np.ones(3)).quaternion_xyzw()
    ref = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    assert abs(abs(q @ ref) - 1.0) < 1e-9  # q and -q are the same rotation


def test_quaternion_of_a_half_turn():
    R = np.diag([-1.0, -1.0, 1.0])  # w = 0: the branch for small w
    q = OrientedBox(np.zeros(3), R, np.ones(3)).quaternion_xyzw()
    np.testing.assert_allclose(np.abs(q), [0, 0, 1, 0], atol=1e-9)
