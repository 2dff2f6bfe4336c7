"""Mask visibility for the fusion weights: the share of a mask's outline neither occluded by a nearer surface nor cut
by the image border, and its effect on the fused embedding."""

import numpy as np

from opennerf_core.fusion import FusedTable
from opennerf_core.visibility import fusion_weights, mask_visibility


def square(h=60, w=80, y0=20, x0=20, size=20) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[y0 : y0 + size, x0 : x0 + size] = True
    return m


def test_a_free_standing_mask_is_fully_visible_and_a_farther_background_does_not_occlude():
    depth = np.full((60, 80), 5.0, np.float32)  # a wall behind
    depth[square()] = 2.0
    assert mask_visibility(square()[None], depth)[0] == 1.0
    assert mask_visibility(square()[None], None)[0] == 1.0


def test_a_nearer_surface_along_one_side_occludes_about_a_quarter_of_the_outline():
    m = square()
    depth = np.full((60, 80), 5.0, np.float32)
    depth[m] = 2.0
    depth[10:50, 40:60] = 1.0  # an occluder right of the square, touching it
    vis = mask_visibility(m[None], depth)[0]
    assert 0.7 < vis < 0.8
    # Unknown depth (NaN, 0) beside the mask is no occluder.
    depth[10:50, 40:60] = np.nan
    assert mask_visibility(m[None], depth)[0] == 1.0


def test_a_mask_cut_by_the_image_border_counts_the_cut_as_hidden():
    m = square(x0=0)  # its left side lies on the border
    vis = mask_visibility(m[None], None)[0]
    assert 0.65 < vis < 0.85
    empty = np.zeros((1, 60, 80), bool)
    assert mask_visibility(empty, None)[0] == 0.0 and mask_visibility(np.zeros((0, 60, 80), bool), None).shape == (0,)


def test_weights_pull_the_fused_embedding_towards_the_unoccluded_views():
    clean, drifted = np.array([1.0, 0.0]), np.array([0.6, 0.8])  # an occluded view drifts towards the occluder
    vis = np.array([1.0, 0.3, 0.3])
    plain, weighted = FusedTable(), FusedTable()
    plain.add("object", np.array([1, 1, 1]), np.stack([clean, drifted, drifted]))
    weighted.add("object", np.array([1, 1, 1]), np.stack([clean, drifted, drifted]), fusion_weights(vis, 2.0, 0.05))
    assert weighted.embedding("object", 1) @ clean > plain.embedding("object", 1) @ clean + 0.1
    np.testing.assert_allclose(fusion_weights(np.array([0.0, 0.5, 1.0]), 2.0, 0.05), [0.0025, 0.25, 1.0])
