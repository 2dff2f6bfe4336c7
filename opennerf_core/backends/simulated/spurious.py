"""Regions that are no object but that SAM segments anyway: cast shadows and texture patches.

They are part of a frame's analysis (:class:`~.world.Patch`): the proposer proposes them at both levels, the mask
generator fits boxes to them as to annotated regions, and the image encoder recognises their crops as meaningless
(the background phrase mixed with a generic one). Their pixels lie on an annotated surface, so the tracker's vote
gives them that surface's track and their embedding pollutes its fusion, as a shadow's crop does in the real system.
"""

from __future__ import annotations

import cv2
import numpy as np

from opennerf_core.backends.simulated.world import TAG_SHADOW, TAG_TEXTURE, FrameInfo, Patch, SimWorld, mask_box

SHADOW_KEY_BASE, TEXTURE_KEY_BASE = 1 << 20, 1 << 21
"""Keys of shadow and texture patches: these plus the id of the object casting the shadow or carrying the texture
(annotation ids are 16-bit, so keys never collide with each other or with region ids)."""


def find_patches(world: SimWorld, frame_index: int, info: FrameInfo) -> list[Patch]:
    """The frame's shadows (one per object smaller than a large region at most: things on a surface cast compact
    shadows) and texture patches (one per large region at most)."""
    cfg = world.config
    out: list[Patch] = []
    h, w = info.objects.shape
    large = cfg.texture_min_region_fraction * h * w
    objects = sorted((r for r in info.regions.values() if r.kind == "object"), key=lambda r: r.id)
    for r in objects:
        if cfg.shadow_prob <= 0 or not max(cfg.min_region_pixels, 1) <= r.area < large:
            continue
        rng = world.rng(frame_index, TAG_SHADOW, r.id)
        if rng.random() >= cfg.shadow_prob:
            continue
        patch = shadow_patch(info.objects, r.id, r.box, rng, cfg.min_region_pixels)
        if patch is not None:
            out.append(patch)
    for r in objects:
        if cfg.texture_patch_prob <= 0 or r.area < large:
            continue
        rng = world.rng(frame_index, TAG_TEXTURE, r.id)
        if rng.random() >= cfg.texture_patch_prob:
            continue
        patch = texture_patch(info.objects, r.id, r.area, rng, cfg.min_region_pixels)
        if patch is not None:
            out.append(patch)
    return out


def _ellipse(shape: tuple[int, int], centre: tuple, axes: tuple[float, float], angle: float) -> np.ndarray:
    canvas = np.zeros(shape, np.uint8)
    centre_px = (int(round(centre[0])), int(round(centre[1])))
    axes_px = (max(1, int(round(axes[0]))), max(1, int(round(axes[1]))))
    cv2.ellipse(canvas, centre_px, axes_px, float(angle), 0.0, 360.0, 1, thickness=-1)
    return canvas.astype(bool)


def shadow_patch(
    objects: np.ndarray, oid: int, box: tuple[int, int, int, int], rng: np.random.Generator, min_pixels: int
) -> Patch | None:
    """A flat ellipse on the surface just below object ``oid`` (the id most frequent under its lowest pixels),
    shifted sideways as a low light would cast it; None when it would cover fewer than ``min_pixels`` pixels."""
    h, w = objects.shape
    mine = objects == oid
    cols = np.flatnonzero(mine.any(axis=0))
    bottom = h - 1 - np.argmax(mine[::-1, cols], axis=0)  # [C] lowest object pixel per column
    below = np.minimum(bottom + 2, h - 1)
    under = objects[below, cols]
    under = under[(under != oid) & (bottom + 2 < h)]
    if under.size == 0:
        return None
    host = int(np.bincount(under).argmax())
    x0, _, x1, _ = box
    half_w = 0.5 * (x1 - x0)
    rx = half_w * rng.uniform(0.6, 1.0)
    ry = rx * rng.uniform(0.25, 0.5)
    cx = 0.5 * (x0 + x1) + rng.uniform(-0.5, 0.5) * half_w
    cy = float(np.median(bottom)) + 0.5 * ry
    mask = _ellipse((h, w), (cx, cy), (rx, ry), rng.uniform(-10.0, 10.0)) & (objects == host)
    if int(mask.sum()) < max(min_pixels, 1):
        return None
    return Patch("shadow", SHADOW_KEY_BASE + oid, host, mask, mask_box(mask))


def texture_patch(
    objects: np.ndarray, rid: int, area: int, rng: np.random.Generator, min_pixels: int
) -> Patch | None:
    """An ellipse well inside region ``rid`` (radius 8-20 % of its size), at a random interior point; None when no
    point lies far enough from the region's boundary."""
    region = (objects == rid).astype(np.uint8)
    inside = cv2.distanceTransform(region, cv2.DIST_L2, 3)
    r = float(np.sqrt(area)) * rng.uniform(0.08, 0.2)
    ys, xs = np.nonzero(inside > 1.2 * r)
    u_centre, aspect, angle = rng.random(), rng.uniform(0.5, 1.0), rng.uniform(0.0, 180.0)
    if ys.size == 0:
        return None
    j = min(int(u_centre * ys.size), ys.size - 1)
    mask = _ellipse(objects.shape, (xs[j], ys[j]), (r, r * aspect), angle) & region.astype(bool)
    if int(mask.sum()) < max(min_pixels, 1):
        return None
    return Patch("texture", TEXTURE_KEY_BASE + rid, rid, mask, mask_box(mask))
