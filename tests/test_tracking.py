"""majority_vote_ids against a brute-force count per mask."""

import numpy as np
import pytest

from opennerf_core.tracking import majority_vote_ids


def _reference(masks: np.ndarray, id_image: np.ndarray, min_fraction: float) -> np.ndarray:
    out = np.zeros(masks.shape[0], np.int64)
    for k, m in enumerate(masks):
        vals = id_image[m]
        if vals.size == 0:
            continue
        tracked = vals[vals != 0]
        if tracked.size == 0 or tracked.size < min_fraction * vals.size:
            continue
        ids, counts = np.unique(tracked, return_counts=True)
        out[k] = ids[counts == counts.max()].min()
    return out


@pytest.mark.parametrize("seed", range(6))
def test_matches_brute_force_on_random_inputs(seed):
    rng = np.random.default_rng(seed)
    k, h, w = rng.integers(1, 12), rng.integers(3, 30), rng.integers(3, 30)
    # Few distinct ids (many ties), some large ids, and plenty of untracked pixels.
    pool = np.array([0, 0, 0, 1, 2, 3, 7, 1 << 20, 2**31 - 1])
    id_image = rng.choice(pool, size=(h, w)).astype(np.int64)
    masks = rng.random((k, h, w)) < rng.uniform(0.0, 0.6, size=(k, 1, 1))
    for min_fraction in (0.0, 0.1, 0.5, 0.9):
        got = majority_vote_ids(masks, id_image, min_fraction=min_fraction)
        assert got.dtype == np.int64 and got.shape == (k,)
        np.testing.assert_array_equal(got, _reference(masks, id_image, min_fraction))


def test_ties_go_to_smaller_id_and_untracked_is_ignored():
    id_image = np.array([[5, 5, 3, 3, 0, 0, 0, 0]], np.int32)
    masks = np.array([[[1, 1, 1, 1, 1, 1, 1, 1]], [[0, 0, 0, 0, 1, 1, 1, 1]], [[0, 0, 1, 1, 1, 1, 1, 1]]], bool)
    got = majority_vote_ids(masks, id_image)
    # 0 is the most frequent value in mask 0 but never wins; 3 and 5 tie -> 3.
    np.testing.assert_array_equal(got, [3, 0, 3])


def test_min_fraction_of_tracked_pixels():
    id_image = np.zeros((1, 20), np.int32)
    id_image[0, :3] = 9  # 15% of the mask is tracked
    mask = np.ones((1, 1, 20), bool)
    assert majority_vote_ids(mask, id_image, min_fraction=0.1)[0] == 9
    assert majority_vote_ids(mask, id_image, min_fraction=0.2)[0] == 0
    assert majority_vote_ids(mask, id_image)[0] == 9


def test_empty_inputs():
    assert majority_vote_ids(np.zeros((0, 4, 5), bool), np.ones((4, 5), np.int32)).shape == (0,)
    assert majority_vote_ids(np.zeros((2, 4, 5), bool), np.ones((4, 5), np.int32)).tolist() == [0, 0]


def test_errors_name_the_input():
    with pytest.raises(ValueError, match="masks must be"):
        majority_vote_ids(np.zeros((4, 5), bool), np.zeros((4, 5), np.int32))
    with pytest.raises(ValueError, match="id_image must be"):
        majority_vote_ids(np.zeros((1, 4, 5), bool), np.zeros((5, 4), np.int32))
    with pytest.raises(ValueError, match="integers"):
        majority_vote_ids(np.zeros((1, 4, 5), bool), np.zeros((4, 5), np.float32))
