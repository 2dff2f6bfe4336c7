"""Image-space operations through OpenCV: resizing (area for colour, nearest for ids and depth), frames resized with
their intrinsics, and box IoU / non-maximum suppression.

Pixel convention (as :mod:`opennerf_core.geometry`): centres at integer coordinates. Resizing keeps the image's edges
in place, so a destination pixel u' samples the source around (u' + 0.5) W / W' - 0.5 (cv2.resize's mapping) and K
scales with :func:`opennerf_core.geometry.scale_intrinsics`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from opennerf_core.geometry import scale_intrinsics
from opennerf_core.types import Frame

RESIZE_KINDS = ("area", "nearest", "linear")
"""How :func:`resize_image` resamples: area averaging (colour, embedding grids), nearest (ids, depth: values are
never blended) or bilinear."""

_CV_CHANNELS = {"nearest": 128, "area": 4, "linear": 4}  # most channels one cv2.resize call takes (binding / C++)
_NEAREST_DTYPES = (np.uint8, np.int8, np.uint16, np.int16, np.int32, np.float32, np.float64)
_AREA_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)


def _nearest_gather(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """cv2.INTER_NEAREST_EXACT's rule for dtypes cv2 does not keep (int64, bool...): src = floor((dst + 0.5) s)."""
    rows = np.minimum(((np.arange(height) + 0.5) * image.shape[0] / height).astype(np.int64), image.shape[0] - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * image.shape[1] / width).astype(np.int64), image.shape[1] - 1)
    return np.ascontiguousarray(image[rows][:, cols])


def resize_image(image: np.ndarray, width: int, height: int, kind: str = "area") -> np.ndarray:
    """[H, W] or [H, W, C] -> [height, width(, C)] of the same dtype (see :data:`RESIZE_KINDS`)."""
    import cv2

    if kind not in RESIZE_KINDS:
        raise ValueError(f"resize kind {kind!r}: expected one of {', '.join(RESIZE_KINDS)}")
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"image: expected a non-empty [H, W] or [H, W, C] array, got shape {image.shape}")
    width, height = int(width), int(height)
    if width < 1 or height < 1:
        raise ValueError(f"resize: expected a size >= 1 x 1, got {width} x {height}")
    if (height, width) == image.shape[:2]:
        return image.copy()
    if kind == "nearest":
        if image.dtype.type not in _NEAREST_DTYPES:
            return _nearest_gather(image, width, height)
        flag = cv2.INTER_NEAREST_EXACT  # centre-aligned (PIL's nearest); plain INTER_NEAREST is offset by half a pixel
    else:
        if image.dtype.type not in _AREA_DTYPES:
            names = ", ".join(np.dtype(t).name for t in _AREA_DTYPES)
            raise ValueError(f"image: dtype {image.dtype} cannot be resized by {kind}; expected one of {names}")
        flag = cv2.INTER_AREA if kind == "area" else cv2.INTER_LINEAR
    src = np.ascontiguousarray(image)
    step = _CV_CHANNELS[kind]
    if src.ndim == 3 and src.shape[2] > step:
        parts = [cv2.resize(np.ascontiguousarray(src[..., c:c + step]), (width, height), interpolation=flag)
                 for c in range(0, src.shape[2], step)]
        return np.concatenate([p.reshape(height, width, -1) for p in parts], axis=2)
    out = cv2.resize(src, (width, height), interpolation=flag)
    return out.reshape((height, width) + image.shape[2:])  # cv2 drops a trailing channel axis of 1


def resize_frame(frame: Frame, max_width: int) -> Frame:
    """Downscale a frame (area for RGB, nearest for depth and ids) so that its width is at most ``max_width``; K is
    scaled to match. A frame already narrow enough is returned as is."""
    if max_width < 1:
        raise ValueError(f"max_width: expected >= 1, got {max_width}")
    if frame.width <= max_width:
        return frame
    s = max_width / frame.width
    new_w, new_h = int(max_width), max(1, int(round(frame.height * s)))

    def nearest(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else resize_image(a, new_w, new_h, "nearest")

    return dataclasses.replace(
        frame, rgb=resize_image(frame.rgb, new_w, new_h, "area"),
        K=scale_intrinsics(frame.K, new_w / frame.width, new_h / frame.height),
        depth=nearest(frame.depth), gt_objects=nearest(frame.gt_objects), gt_parts=nearest(frame.gt_parts),
        gt_depth=nearest(frame.gt_depth),
    )


# ---------------------------------------------------------------------------------------------------- boxes
def box_area(boxes: np.ndarray) -> np.ndarray:
    """``boxes`` [N, 4] x0, y0, x1, y1 -> [N] areas (0 for degenerate boxes)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of boxes ``a`` [N, 4] and ``b`` [M, 4] (x0, y0, x1, y1) -> [N, M] float64 (0 where the union
    is empty)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=-1)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression (``cv2.dnn.NMSBoxes``): indices [K] int64 of the kept boxes, best score first;
    a box is dropped when it overlaps a kept one by IoU > ``iou_threshold`` (torchvision's ``nms`` rule)."""
    import cv2

    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(boxes) != len(scores):
        raise ValueError(f"nms: {len(boxes)} boxes but {len(scores)} scores")
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    # NMSBoxes wants positive float32 scores: pass ranks (same order, ties broken by index as a stable sort does).
    order = np.argsort(-scores, kind="stable")
    ranks = np.empty(len(scores), np.float32)
    ranks[order] = np.arange(len(scores), 0, -1, dtype=np.float32)
    xywh = np.concatenate([boxes[:, :2], np.clip(boxes[:, 2:] - boxes[:, :2], 0, None)], axis=1)
    keep = cv2.dnn.NMSBoxes(xywh, ranks, 0.0, float(iou_threshold))
    return np.asarray(keep, dtype=np.int64).reshape(-1)
