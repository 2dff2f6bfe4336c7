"""SAM's mask failures, one pure function each: ``[H, W]`` bool mask in, mask out.

The mask generator (:mod:`.masks`) draws each failure's uniforms from its own seeded stream and calls these; they
take the uniforms as arguments so that the same draw gives the same mask. OpenCV does the distance transforms and
dilations (exact Euclidean distances, ``DIST_MASK_PRECISE``).
"""

from __future__ import annotations

import cv2
import numpy as np

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def window(mask: np.ndarray, margin: int) -> tuple[slice, slice]:
    """Rows and columns of ``mask``'s bounding box grown by ``margin`` pixels (clipped to the image)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (slice(max(0, rows[0] - margin), min(h, rows[-1] + 1 + margin)),
            slice(max(0, cols[0] - margin), min(w, cols[-1] + 1 + margin)))  # fmt: skip


def _distance_to_zero(binary: np.ndarray, border_value: int) -> np.ndarray:
    """``[h, w]`` float32: each pixel's Euclidean distance to the nearest False pixel (0 on False pixels), with the
    image continued by ``border_value`` beyond its edge."""
    padded = np.pad(binary.astype(np.uint8), 1, constant_values=border_value)
    return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def touching(mask: np.ndarray, ids: np.ndarray, own_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(ids [N] of the annotated regions that share a 4-boundary with ``mask``, other than 0 and ``own_id``, their
    contact lengths [N] in pixels)."""
    ys, xs = window(mask, 1)
    m = mask[ys, xs].astype(np.uint8)
    ring = (cv2.dilate(m, _CROSS) > 0) & (m == 0)
    vals = ids[ys, xs][ring]
    vals = vals[(vals != 0) & (vals != own_id)]
    if vals.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    found, counts = np.unique(vals, return_counts=True)
    return found.astype(np.int64), counts.astype(np.int64)


def _pick_weighted(values: np.ndarray, weights: np.ndarray, u: float) -> int:
    cum = np.cumsum(np.asarray(weights, np.float64))
    return int(values[min(int(np.searchsorted(cum, u * cum[-1], side="right")), len(values) - 1)])


def merge_touching(
    mask: np.ndarray, ids: np.ndarray, own_id: int, areas: dict[int, int], max_relative_area: float, u: float
) -> tuple[np.ndarray, int]:
    """Two touching objects in one mask: ``mask`` plus all of a touching region (picked by ``u``, weighted by contact
    length) no larger than ``max_relative_area`` times ``own_id``'s area. Returns (mask, the partner's id or 0)."""
    found, contact = touching(mask, ids, own_id)
    own_area = areas.get(own_id, int(mask.sum()))
    ok = np.array([areas.get(int(i), 0) <= max_relative_area * own_area for i in found], bool)
    if not ok.any():
        return mask, 0
    partner = _pick_weighted(found[ok], contact[ok], u)
    return mask | (ids == partner), partner


def leak_into_similar(
    mask: np.ndarray, ids: np.ndarray, own_id: int, colours: dict[int, np.ndarray], max_distance: float,
    extent: float, u_pick: float, u_depth: float,
) -> tuple[np.ndarray, int]:
    """A leak across a weak edge: ``mask`` grows into a touching region whose mean colour lies within
    ``max_distance`` (RGB) of ``own_id``'s, over the pixels within ``r`` of the mask, ``r = (0.25 + 0.75 u_depth)
    * extent * sqrt(area)``. Returns (mask, the neighbour's id or 0)."""
    own = colours.get(own_id)
    if own is None:
        return mask, 0
    found, contact = touching(mask, ids, own_id)
    close = np.array([i in colours and np.linalg.norm(colours[i] - own) <= max_distance for i in found.tolist()], bool)
    if not close.any():
        return mask, 0
    neighbour = _pick_weighted(found[close], contact[close], u_pick)
    r = max(1.0, (0.25 + 0.75 * u_depth) * extent * np.sqrt(mask.sum()))
    ys, xs = window(mask, int(np.ceil(r)) + 1)
    dist = _distance_to_zero(~mask[ys, xs], border_value=1)  # distance to the nearest mask pixel
    out = mask.copy()
    out[ys, xs] |= (ids[ys, xs] == neighbour) & (dist <= r)
    return out, neighbour


def punch_hole(mask: np.ndarray, radius_fraction: float, u_centre: float, u_radius: float) -> np.ndarray:
    """A disc of radius ``max(1, (0.5 + 0.5 u_radius) * radius_fraction * sqrt(area))`` removed around an interior
    pixel (picked by ``u_centre``) far enough from the boundary that the hole stays enclosed; no change where no
    such pixel exists."""
    r = max(1.0, (0.5 + 0.5 * u_radius) * radius_fraction * np.sqrt(mask.sum()))
    ys, xs = window(mask, 1)
    m = mask[ys, xs]
    depth = _distance_to_zero(m, border_value=0)  # the image edge is a boundary too: a hole there is no hole
    cy, cx = np.nonzero(depth > r + 1.0)
    if cy.size == 0:
        return mask
    j = min(int(u_centre * cy.size), cy.size - 1)
    yy, xx = np.mgrid[0 : m.shape[0], 0 : m.shape[1]]
    out = mask.copy()
    out[ys, xs] &= (yy - cy[j]) ** 2 + (xx - cx[j]) ** 2 > r * r
    return out


def displace_boundary(
    mask: np.ndarray, radius: int, grow: bool, wobble: float, rng: np.random.Generator
) -> np.ndarray:
    """The boundary moved out (``grow``) or in by up to ``radius`` pixels (Euclidean): by ``radius * ((1 - wobble)
    + wobble * n)`` in the chosen direction, ``n`` a smooth unit-variance noise field along it (so with wobble the
    boundary wobbles, partly to the other side). An erosion that would leave nothing keeps the mask (SAM does not
    return nothing for a thin object)."""
    ys, xs = window(mask, radius + 2)
    m = mask[ys, xs]
    sign = 1.0 if grow else -1.0
    field = cv2.GaussianBlur(rng.standard_normal(m.shape), (0, 0), sigmaX=2.0 * radius, borderType=cv2.BORDER_REFLECT)
    n = field / max(float(field.std()), 1e-12)
    disp = radius * np.clip(sign * (1.0 - wobble) + wobble * n, -1.0, 1.0)  # [h, w] px, > 0 outwards
    inside = _distance_to_zero(m, border_value=1)  # the image's (or crop's) edge does not erode
    outside = _distance_to_zero(~m, border_value=1)
    # +0.5: a pixel moves once the boundary passes its centre; capped at radius, the documented largest move.
    keep = m & (inside > np.minimum(-disp + 0.5, radius))
    add = ~m & (outside <= np.minimum(disp + 0.5, radius))
    new = keep | add
    if not new.any():
        return mask
    out = mask.copy()
    out[ys, xs] = new
    return out
