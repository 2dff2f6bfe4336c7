"""A small numpy ray caster: exact ids per pixel and z-depth exact to ~1e-6 m, Lambert shading with an ambient term
and one directional light (no shadows, no anti-aliasing).

Pixel convention (OpenCV / ROS CameraInfo, as everywhere in the project): pixel ``(u, v)`` (column, row) is sampled
at its centre, whose image coordinates are ``(u, v)`` in ``K``'s convention (the top-left pixel's centre is (0, 0)),
i.e. its ray is ``K^-1 [u, v, 1]``. Depth is z-depth along the optical axis; the background has depth 0 and id 0.

Cost: a primitive whose bounding sphere lies outside the view frustum is skipped before any per-ray work, and the
others are tested only on the rays of their bounding sphere's image rectangle, so a long corridor of objects costs
what the visible ones cover in the image.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from opennerf_core.geometry import pixel_rays
from opennerf_core.scene.model import RenderedView, Scene


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """[3, 3] pinhole matrix with horizontal field of view ``fov_deg``, square pixels, centred principal point."""
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def camera_rays(K: np.ndarray, pose_c2w: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """World ray origin [3] and unit directions [H*W, 3] (row-major pixels) through the pixel centres.

    The rays are the pipeline's own (:func:`opennerf_core.geometry.pixel_rays`, in float64), so the rendered
    images and what the field casts through them share one pixel convention by construction."""
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    K64 = torch.as_tensor(np.asarray(K, dtype=np.float64))
    pose64 = torch.as_tensor(np.asarray(pose_c2w, dtype=np.float64))
    _, dirs, _ = pixel_rays(K64, pose64, u.reshape(-1), v.reshape(-1))
    return np.asarray(pose_c2w, dtype=np.float64)[:3, 3].copy(), dirs.numpy()


def frustum_normals(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """[4, 3] inward unit normals (camera frame) of the planes through the optical centre and the image's outer
    pixel edges: a point p is in view only if ``normals @ p >= 0`` for all four (half a pixel of margin)."""
    Kinv = np.linalg.inv(K)
    lo_u, hi_u, lo_v, hi_v = -0.5, width - 0.5, -0.5, height - 0.5
    corners = np.array([[lo_u, lo_v, 1.0], [hi_u, lo_v, 1.0], [hi_u, hi_v, 1.0], [lo_u, hi_v, 1.0]]) @ Kinv.T
    normals = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        n = np.cross(a, b)  # corners run clockwise in the image (y down), so a x b points inwards
        normals.append(n / np.linalg.norm(n))
    return np.array(normals)


def visible_primitives(scene: Scene, K: np.ndarray, pose_c2w: np.ndarray, width: int, height: int) -> list[int]:
    """Indices of the primitives whose bounding sphere meets the view frustum (conservative)."""
    normals = frustum_normals(K, width, height)
    R, origin = pose_c2w[:3, :3], pose_c2w[:3, 3]
    keep = []
    for index, prim in enumerate(scene.primitives):
        centre, radius = prim.bounding_sphere()
        c_cam = (centre - origin) @ R
        if c_cam[2] < -radius or np.any(normals @ c_cam < -radius):
            continue
        keep.append(index)
    return keep


def sphere_pixels(
    centre_cam: np.ndarray, radius: float, K: np.ndarray, width: int, height: int
) -> np.ndarray | None:
    """Flat (row-major) indices of the pixels in a rectangle that holds the image of the sphere at ``centre_cam``
    [3] (camera frame), with a pixel of margin; None (every pixel) when the sphere reaches behind the image plane
    or K has skew. The rectangle's sides come from the planes through the camera's x or y axis that touch the
    sphere: ``x = (a z -+ r sqrt(a^2 + z^2 - r^2)) / (z^2 - r^2)``."""
    a, b, z = centre_cam
    if K[0, 1] != 0.0 or z <= radius * 1.001:
        return None
    denom = z * z - radius * radius

    def extent(c: float) -> tuple[float, float]:
        s = radius * math.sqrt(c * c + denom)
        return (c * z - s) / denom, (c * z + s) / denom

    (x0, x1), (y0, y1) = extent(a), extent(b)
    u0 = max(int(math.floor(K[0, 0] * x0 + K[0, 2])) - 1, 0)
    u1 = min(int(math.ceil(K[0, 0] * x1 + K[0, 2])) + 1, width - 1)
    v0 = max(int(math.floor(K[1, 1] * y0 + K[1, 2])) - 1, 0)
    v1 = min(int(math.ceil(K[1, 1] * y1 + K[1, 2])) + 1, height - 1)
    if u0 > u1 or v0 > v1:
        return np.zeros(0, dtype=np.int64)
    return (np.arange(v0, v1 + 1)[:, None] * width + np.arange(u0, u1 + 1)[None, :]).ravel()


def candidate_rays(
    scene: Scene, K: np.ndarray, pose_c2w: np.ndarray, width: int, height: int
) -> list[tuple[int, np.ndarray | None]]:
    """(primitive index, flat indices of the rays that may hit it, or None for all) for every primitive in view:
    the frustum cull, then each bounding sphere's image rectangle, so a primitive costs what it covers."""
    R, origin = pose_c2w[:3, :3], pose_c2w[:3, 3]
    out = []
    for index in visible_primitives(scene, K, pose_c2w, width, height):
        centre, radius = scene.primitives[index].bounding_sphere()
        out.append((index, sphere_pixels((centre - origin) @ R, radius, K, width, height)))
    return out


def _background(scene: Scene, d: np.ndarray) -> np.ndarray:
    up = np.clip(d[:, 2], 0.0, 1.0)[:, None] ** 0.7
    bottom = np.asarray(scene.background_bottom, dtype=np.float64)
    top = np.asarray(scene.background_top, dtype=np.float64)
    return (1.0 - up) * bottom + up * top


def render_view(
    scene: Scene, K: np.ndarray, pose_c2w: np.ndarray, width: int | None = None, height: int | None = None
) -> RenderedView:
    """Render ``scene`` through the pinhole ``K`` [3, 3] at camera(optical)-to-world ``pose_c2w`` [4, 4].

    ``width``/``height`` default to the image whose centre is K's principal point (``2 cx + 1``, ``2 cy + 1``).
    """
    K = np.asarray(K, dtype=np.float64)
    pose_c2w = np.asarray(pose_c2w, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"render_view: K must be [3, 3], got {list(K.shape)}")
    if pose_c2w.shape != (4, 4):
        raise ValueError(f"render_view: pose_c2w must be [4, 4], got {list(pose_c2w.shape)}")
    width = int(round(2 * K[0, 2] + 1)) if width is None else int(width)
    height = int(round(2 * K[1, 2] + 1)) if height is None else int(height)
    if width < 1 or height < 1:
        raise ValueError(f"render_view: image size must be positive, got {width}x{height}")

    origin, d = camera_rays(K, pose_c2w, width, height)
    n_rays = len(d)
    best_t = np.full(n_rays, np.inf)
    best_prim = np.full(n_rays, -1, dtype=np.int64)
    best_n = np.zeros((n_rays, 3))  # world normal of the closest hit
    for index, pixels in candidate_rays(scene, K, pose_c2w, width, height):
        prim = scene.primitives[index]
        # Bounding-sphere cull in world: all rays share one origin, so this is one dot product per ray.
        centre, radius = prim.bounding_sphere()
        oc = centre - origin
        d_near = d if pixels is None else d[pixels]
        proj = d_near @ oc
        dist2 = oc @ oc - proj * proj
        near = np.flatnonzero((dist2 <= radius * radius) & (proj + radius > 0))
        if pixels is not None:
            near = pixels[near]
        if len(near) == 0:
            continue
        o_local = np.broadcast_to((origin - prim.t) @ prim.R, (len(near), 3))
        d_local = d[near] @ prim.R
        t, n_local = prim.shape.intersect(o_local, d_local)
        closer = t < best_t[near]
        rows = near[closer]
        best_t[rows] = t[closer]
        best_prim[rows] = index
        best_n[rows] = n_local[closer] @ prim.R.T

    rgb = _background(scene, d)
    hit = best_prim >= 0
    # Two-sided Lambert: a surface seen from behind (the inside of the bowl or the mug) is lit like its front.
    normal = np.where(((best_n * d).sum(axis=1) > 0)[:, None], -best_n, best_n)
    light = scene.ambient + scene.diffuse * np.clip(normal @ scene.light_dir, 0.0, None)
    objects = np.zeros(n_rays, dtype=np.uint16)
    parts = np.zeros(n_rays, dtype=np.uint16)
    for index in np.unique(best_prim[hit]):
        prim = scene.primitives[index]
        rows = np.flatnonzero(best_prim == index)
        p_local = (origin + best_t[rows, None] * d[rows] - prim.t) @ prim.R
        albedo = prim.material.albedo(p_local, best_n[rows] @ prim.R)
        rgb[rows] = albedo * light[rows, None]
        objects[rows] = prim.object_id
        parts[rows] = prim.part_id

    forward = pose_c2w[:3, 2]
    depth = np.where(hit, best_t * (d @ forward), 0.0).astype(np.float32)
    rgb8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return RenderedView(
        rgb=rgb8.reshape(height, width, 3),
        depth=depth.reshape(height, width),
        objects=objects.reshape(height, width),
        parts=parts.reshape(height, width),
    )
