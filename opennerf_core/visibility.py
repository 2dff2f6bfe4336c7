"""How much of an object a mask shows: the share of its outline that is neither occluded (a nearer surface right
outside it) nor cut by the image border. Used to weight a mask's crop embedding in the fusion.

Why: an image encoder's embedding of a crop drifts towards what covers the object (CLIP describes a mug behind a
bottle partly as a bottle), and a robot that sees a table from one side sees the same occlusions in every view, so
an unweighted ``sum / |sum|`` keeps the drift instead of averaging it out. Multi-view open-vocabulary methods pick
or weight views by visibility for the same reason (OpenMask3D's top-k views by visible points). Without depth only
the image border counts.
"""

from __future__ import annotations

import cv2
import numpy as np

OCCLUSION_MARGIN_M = 0.03
"""A pixel outside a mask occludes it when it is this much (metres) nearer than the mask's nearest pixel beside it
(plus ``OCCLUSION_MARGIN_REL`` of that depth)."""
OCCLUSION_MARGIN_REL = 0.03


def mask_visibility(masks: np.ndarray, depth: np.ndarray | None, ring_px: int = 2) -> np.ndarray:
    """[K, H, W] bool masks (and [H, W] depth in metres, NaN or <= 0 unknown) -> [K] visibility in [0, 1]: 1 minus
    the fraction of each mask's outline that is occluded or lies on the image border.

    The outline is the ring of ``ring_px`` pixels just outside the mask, plus the mask's own pixels on the image
    border (the object goes on beyond the frame). A ring pixel occludes when its depth is nearer than the mask's
    nearest depth within ``ring_px`` by the margins above."""
    masks = np.asarray(masks, bool)
    k = masks.shape[0]
    out = np.ones(k, np.float64)
    if k == 0:
        return out
    h, w = masks.shape[1:]
    kernel = np.ones((2 * ring_px + 1, 2 * ring_px + 1), np.uint8)
    border = np.zeros((h, w), bool)
    border[:ring_px, :], border[-ring_px:, :], border[:, :ring_px], border[:, -ring_px:] = True, True, True, True
    d = None
    if depth is not None:
        d = np.asarray(depth, np.float32)
        d = np.where(np.isfinite(d) & (d > 0), d, np.inf).astype(np.float32)
    for i in range(k):
        m = masks[i]
        ys, xs = np.nonzero(m)
        if ys.size == 0:
            out[i] = 0.0
            continue
        # Work in the mask's box grown by the ring (a cheap crop of the frame).
        y0, y1 = max(0, ys.min() - ring_px), min(h, ys.max() + ring_px + 1)
        x0, x1 = max(0, xs.min() - ring_px), min(w, xs.max() + ring_px + 1)
        mc = m[y0:y1, x0:x1].astype(np.uint8)
        ring = (cv2.dilate(mc, kernel) > 0) & (mc == 0)
        cut = int((m[y0:y1, x0:x1] & border[y0:y1, x0:x1]).sum())
        occluded = 0
        if d is not None:
            dc = d[y0:y1, x0:x1]
            inside = np.where(mc > 0, dc, np.inf).astype(np.float32)
            nearest = cv2.erode(inside, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=float("inf"))
            occ = ring & np.isfinite(dc) & np.isfinite(nearest)
            occ &= dc < nearest * (1.0 - OCCLUSION_MARGIN_REL) - OCCLUSION_MARGIN_M
            occluded = int(occ.sum())
        total = int(ring.sum()) + cut
        out[i] = 1.0 - (occluded + cut) / total if total else 1.0
    return np.clip(out, 0.0, 1.0)


def fusion_weights(visibility: np.ndarray, power: float, floor: float) -> np.ndarray:
    """Fusion weight of each mask's embedding from its visibility: ``max(floor, visibility) ** power``."""
    return np.maximum(floor, np.asarray(visibility, np.float64)) ** power


__all__ = ["fusion_weights", "mask_visibility"]
