"""OpenCV resizing (area for colour, nearest for ids and depth) and box NMS against direct references."""

import numpy as np
import pytest

from opennerf_core.imaging import box_iou, nms, resize_image


def test_area_resize_by_two_is_the_mean_of_each_2x2_block():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (30, 40, 3)).astype(np.float32)
    ref = img.reshape(15, 2, 20, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(resize_image(img, 20, 15, "area"), ref, atol=1e-6)
    # Many channels (an embedding grid) and a non-integer factor: each channel as if resized alone.
    grid = rng.normal(size=(15, 20, 300)).astype(np.float32)
    out = resize_image(grid, 8, 6, "area")
    assert out.shape == (6, 8, 300)
    np.testing.assert_allclose(out[..., 123], resize_image(grid[..., 123], 8, 6, "area"), atol=1e-6)


@pytest.mark.parametrize("dtype", [np.uint16, np.int32, np.int64, np.bool_, np.float32])
def test_nearest_keeps_values_and_takes_the_centre_aligned_source_pixel(dtype):
    rng = np.random.default_rng(1)
    ids = rng.integers(0, 7, (31, 45)).astype(dtype)
    out = resize_image(ids, 20, 13, "nearest")
    assert out.dtype == ids.dtype and out.shape == (13, 20)
    rows = ((np.arange(13) + 0.5) * 31 / 13).astype(int)
    cols = ((np.arange(20) + 0.5) * 45 / 20).astype(int)
    np.testing.assert_array_equal(out, ids[rows][:, cols])


def test_resize_rejects_bad_input():
    with pytest.raises(ValueError, match="resize kind"):
        resize_image(np.zeros((4, 4)), 2, 2, "cubic")
    with pytest.raises(ValueError, match="cannot be resized by area"):
        resize_image(np.zeros((4, 4), np.int64), 2, 2, "area")
    with pytest.raises(ValueError, match="size >= 1"):
        resize_image(np.zeros((4, 4)), 0, 2)


def brute_nms(boxes, scores, thr):
    keep = []
    for i in np.argsort(-scores, kind="stable"):
        if all(box_iou(boxes[i:i + 1], boxes[j:j + 1])[0, 0] <= thr for j in keep):
            keep.append(i)
    return np.array(keep, np.int64)


def test_opencv_nms_equals_greedy_suppression_with_ties_and_negative_scores():
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 80, (150, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(4, 30, (150, 2))], axis=1)
    scores = np.round(rng.normal(size=150), 1)  # many ties, negative scores (SAM's grid passes any score)
    for thr in (0.1, 0.3, 0.5, 0.7):
        np.testing.assert_array_equal(nms(boxes, scores, thr), brute_nms(boxes, scores, thr))
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).shape == (0,)
    with pytest.raises(ValueError, match="3 boxes but 2 scores"):
        nms(boxes[:3], scores[:2], 0.5)
