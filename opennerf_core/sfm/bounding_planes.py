"""Bounding planes: the large planes of a map's sparse geometry that every camera sees from the same side and that
nothing seen lies beyond (a floor, a wall, a ceiling), and the depth they give the masks that lie on them.

Why: without depth, a large flat surface of periodic texture (the demo's tiled floor, seen at a grazing angle) gets
almost no depth targets (its SIFT and stereo matches repeat along the epipolar lines: 0.6 % of the floor's pixels,
half of them wrong), so its density did not form and the environment map explained its flat colour (opacity 0.25).
The plane is found where the few good targets agree, and a mask - the 2D stage's own grouping of pixels into one
surface - whose targets mostly lie on it takes the plane's depth where it has none. A plane alone could not say
which pixels see it: a ray towards the floor may end on a table leg in front of it. A one-sided bound on every ray
towards the plane (the ray ends before it) was tried and not kept: without a depth, the density it asked for formed
as floaters anywhere in front (demo without depth, seed 0: the table legs' rendered depth more than 10 % off on 39 %
of their pixels against 7 %, the table's FPR95 13.7 against 1.5)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from opennerf_core.geometry import image_rays


@dataclass(frozen=True)
class BoundingPlaneOptions:
    """How bounding planes are found among the depth targets' world points."""

    max_planes: int = 6
    """At most this many planes, at least ``min_angle_deg`` apart."""
    directions: int = 1500
    """Candidate normals, spread evenly over the sphere (a Fibonacci lattice), the best refined on their inliers."""
    inlier_distance: float = 0.015
    """A point within this fraction of the median camera-to-point distance (the targets' scale) of the plane
    supports it (triangulated and stereo depths on a grazing floor are off by a few per cent)."""
    max_beyond: float = 0.01
    """At most this fraction of the points may lie beyond the plane by more than twice the inlier distance (wrong
    triangulations and stereo matches do; a table top, with the floor's points beyond it, has many more)."""
    tail: float = 0.1
    """The plane is looked for among this fraction of the points nearest the far side along its normal."""
    min_support: float = 0.004
    """A plane needs at least this fraction of all the points as support, and at least ``min_points``: a real
    surface, not the tail of a cloud."""
    min_points: int = 30
    min_extent: float = 2.0
    """The supporting points spread over at least this many median camera-to-point distances along both directions
    in the plane (5th to 95th percentile): a floor or a wall, not a few object faces that happen to line up. The
    demo's floor spreads over 4.3; eight views 7.5 degrees apart found four planes of 0.6-1.0 through the backs of
    the objects and a floor tilted by 6 degrees, which the masks then spread over their pixels."""
    camera_clearance: float = 0.05
    """Every camera lies on the near side, at least this fraction of the median camera-to-point distance away."""
    min_angle_deg: float = 30.0
    """Two planes' normals differ by at least this much (the best of a family of near-parallel candidates)."""
    max_points: int = 10000
    """Points are subsampled to this many before fitting (the search is O(directions x points))."""


def fit_bounding_planes(points: np.ndarray, camera_centres: np.ndarray,
                        options: BoundingPlaneOptions | None = None, seed: int = 0) -> np.ndarray:
    """[P, 4] planes (n, d) with unit n pointing to the cameras' side (n . c + d > 0 for every camera centre c)
    among ``points`` [N, 3] (depth targets in world coordinates) seen from ``camera_centres`` [M, 3]; [0, 4] when
    none qualifies, best supported first.

    A bounding plane supports the point set from outside: for each candidate normal n, the offsets n . x of the
    points nearest the far side are binned at the inlier distance, and the plane is the most populated offset that
    almost nothing lies beyond (``max_beyond``). It qualifies when enough points lie on it (``min_support``) and
    every camera is clear of it on the near side. The best candidates are refitted to their supporting points
    (Tukey-weighted least squares) and must spread over ``min_extent``."""
    opt = options or BoundingPlaneOptions()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cams = np.asarray(camera_centres, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    none = np.zeros((0, 4))
    if len(pts) < opt.min_points or len(cams) == 0:
        return none
    rng = np.random.default_rng(seed)
    if len(pts) > opt.max_points:
        pts = pts[rng.choice(len(pts), opt.max_points, replace=False)]
    scale = _scale(pts, cams, rng)
    if not scale > 0:
        return none
    tol = opt.inlier_distance * scale
    need = max(opt.min_points, int(np.ceil(opt.min_support * len(pts))))
    normals = _sphere(opt.directions)  # [K, 3]
    base, support = _supporting_offsets(pts @ normals.T, tol, opt)  # [K], [K]
    clearance = opt.camera_clearance * scale
    clear = (cams @ normals.T - base).min(axis=0) >= clearance
    planes: list[np.ndarray] = []
    for j in np.argsort(-np.where(clear, support, -1)):
        if len(planes) >= opt.max_planes or not clear[j] or support[j] < need:
            break
        if _near(normals[j], planes, opt.min_angle_deg):  # a family already has its plane: skip the refit
            continue
        plane = _refined(pts, normals[j], float(base[j]), tol, opt)
        if plane is None or np.min(cams @ plane[:3] + plane[3]) < clearance:
            continue
        on = np.abs(pts @ plane[:3] + plane[3]) <= tol
        if on.sum() < need or _extent(pts[on], plane[:3]) < opt.min_extent * scale:
            continue
        if _near(plane[:3], planes, opt.min_angle_deg):
            continue
        planes.append(plane)
    return np.stack(planes) if planes else none


def _scale(pts: np.ndarray, cams: np.ndarray, rng: np.random.Generator) -> float:
    """The median distance of the points to the nearest of (up to 16 of) the cameras: the targets' scale."""
    probe = cams[rng.choice(len(cams), min(len(cams), 16), replace=False)]
    return float(np.median(np.linalg.norm(pts[:, None, :] - probe[None], axis=2).min(axis=1)))


def plane_extents(points: np.ndarray, planes: np.ndarray, camera_centres: np.ndarray,
                  options: BoundingPlaneOptions | None = None, seed: int = 0) -> np.ndarray:
    """[P, K, 3] how far each plane was seen: the convex hull, in the plane, of ``points`` [N, 3] that lie on it
    (within ``inlier_distance``, as :func:`fit_bounding_planes` measures it), as K half-planes ``a x + b y + c >= 0``
    over the plane coordinates of :func:`plane_coordinates` (rows (0, 0, 1) pad: always true; a plane with fewer
    than 3 such points gets (0, 0, -1): nowhere).

    Why: a floor ends (the demo's is 6 m across, a room's at its walls); rays that head for the plane beyond what
    was seen of it may see anything. Lifting the plane's embedding onto every ray towards the infinite plane put the
    floor's embedding on the sky below the horizon (demo without depth, seed 0: "tiled floor" 84.0 -> 46.2)."""
    opt = options or BoundingPlaneOptions()
    planes = np.asarray(planes, np.float64).reshape(-1, 4)
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    cams = np.asarray(camera_centres, np.float64).reshape(-1, 3)
    hulls = []
    scale = _scale(pts, cams, np.random.default_rng(seed)) if len(pts) and len(cams) else 0.0
    for plane in planes:
        on = pts[np.abs(pts @ plane[:3] + plane[3]) <= opt.inlier_distance * scale] if scale > 0 else pts[:0]
        if len(on) < 3:
            hulls.append(np.array([[0.0, 0.0, -1.0]]))
            continue
        xy = plane_coordinates(on, plane).astype(np.float32)
        hull = cv2.convexHull(xy)[:, 0].astype(np.float64)  # [K, 2] in order around the hull
        if len(hull) < 3:
            hulls.append(np.array([[0.0, 0.0, -1.0]]))
            continue
        a, b = hull, np.roll(hull, -1, axis=0)
        edge = b - a
        normal = np.stack([-edge[:, 1], edge[:, 0]], axis=1)  # left of each edge
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        c = -(normal * a).sum(axis=1)
        sign = np.where(normal @ hull.mean(axis=0) + c >= 0, 1.0, -1.0)  # inside on the positive side
        hulls.append(np.concatenate([normal, c[:, None]], axis=1) * sign[:, None])
    k = max((len(h) for h in hulls), default=1)
    out = np.tile(np.array([0.0, 0.0, 1.0]), (len(planes), k, 1))
    for i, h in enumerate(hulls):
        out[i, : len(h)] = h
    return out


def plane_coordinates(points: np.ndarray | torch.Tensor, plane: np.ndarray | torch.Tensor):
    """[N, 2] coordinates of ``points`` [N, 3] in a fixed orthonormal basis of ``plane``'s (n, d) direction space
    (numpy or torch, as given)."""
    lib = torch if isinstance(points, torch.Tensor) else np
    n = plane[:3]
    axis = lib.zeros_like(n)
    axis[int(lib.argmin(lib.abs(n)))] = 1.0
    u = lib.cross(n, axis) if lib is np else torch.linalg.cross(n, axis)
    u = u / lib.linalg.norm(u)
    v = lib.cross(n, u) if lib is np else torch.linalg.cross(n, u)
    return lib.stack([points @ u, points @ v], **({"axis": 1} if lib is np else {"dim": 1}))


def _supporting_offsets(offsets: np.ndarray, tol: float, opt: BoundingPlaneOptions) -> tuple[np.ndarray, np.ndarray]:
    """Per column of ``offsets`` [N, K] (the points along K normals): the bounding plane's offset [K] and its
    support [K] (points within ``tol``): the most populated window of width 2 tol among the ``tail`` lowest offsets
    that at most ``max_beyond`` of the points lie below by more than 2 tol."""
    n, k = offsets.shape
    lo = np.partition(offsets, 0, axis=0)[0]
    hi = np.partition(offsets, int(opt.tail * (n - 1)), axis=0)[int(opt.tail * (n - 1))]
    bins = int(np.clip(np.ceil((hi - lo).max() / tol), 1, 4096))
    idx = np.floor((offsets - lo) / tol).astype(np.int64)
    keep = idx < bins
    cols = np.broadcast_to(np.arange(k), offsets.shape)
    counts = np.bincount((cols[keep] * bins + idx[keep]), minlength=k * bins).reshape(k, bins)  # [K, B]
    window = counts.copy()
    window[:, 1:] += counts[:, :-1]  # bins b-1 and b: the offsets within tol of bin b's lower edge
    below = np.cumsum(counts, axis=1) - counts  # points in the bins before b
    beyond = np.zeros_like(below)
    beyond[:, 2:] = below[:, :-2]  # before b - 2: more than ~2 tol below the window
    ok = beyond <= opt.max_beyond * n
    best = np.argmax(np.where(ok, window, -1), axis=1)  # [K]
    support = window[np.arange(k), best]
    return lo + best * tol, support


def _near(normal: np.ndarray, planes: list[np.ndarray], min_angle_deg: float) -> bool:
    """Whether ``normal`` is within ``min_angle_deg`` of one of ``planes``' normals."""
    return any(float(normal @ q[:3]) > np.cos(np.radians(min_angle_deg)) for q in planes)


def _extent(points: np.ndarray, normal: np.ndarray) -> float:
    """The smaller of the points' two spreads in the plane with ``normal`` (5th to 95th percentile)."""
    _, _, vt = np.linalg.svd(np.eye(3) - np.outer(normal, normal))
    inplane = points @ vt[:2].T  # [N, 2] coordinates along two in-plane axes
    spread = np.percentile(inplane, 95, axis=0) - np.percentile(inplane, 5, axis=0)
    return float(spread.min())


def _sphere(count: int) -> np.ndarray:
    """[count, 3] unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = np.pi * (1.0 + 5.0**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _refined(pts: np.ndarray, normal: np.ndarray, base: float, tol: float,
             opt: BoundingPlaneOptions) -> np.ndarray | None:
    """The plane n . x = base refitted to the points near it: iteratively reweighted least squares with Tukey's
    biweight over a slab of 3 ``tol`` (a noisy floor's points, seen from one side, tilt a plain fit through a thin
    slab towards the candidate's lattice direction); as (n, d) with n . x + d >= 0 on the near side; None when it
    falls apart or too many points lie beyond it (``max_beyond``, by more than 3 ``tol``)."""
    n, b, slab = normal, base, 3.0 * tol
    for _ in range(10):
        r = pts @ n - b
        sel = np.abs(r) <= slab
        if sel.sum() < 3:
            return None
        w = (1.0 - (r[sel] / slab) ** 2) ** 2
        centre = (pts[sel] * w[:, None]).sum(axis=0) / w.sum()
        _, s, vt = np.linalg.svd((pts[sel] - centre) * np.sqrt(w)[:, None], full_matrices=False)
        if s[1] <= 1e-9:
            return None
        n = vt[-1] if vt[-1] @ n > 0 else -vt[-1]
        b = float(n @ centre)
    if np.mean(pts @ n - b < -slab) > opt.max_beyond:
        return None
    return np.concatenate([n, [-b]])


def _on_plane_nearby(depth: np.ndarray, zp: np.ndarray, targets: np.ndarray, on_plane: float,
                     radius: int) -> np.ndarray:
    """[H, W] bool: of the ``targets`` within ``radius`` pixels (a box), some lie on the plane (z-depth ``zp``) and
    at least as many on it as in front of it."""
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(targets & np.isfinite(zp), (depth - zp) / zp, np.nan)
    on = (np.abs(rel) <= on_plane).astype(np.float32)
    front = (rel < -on_plane).astype(np.float32)
    size = (2 * radius + 1,) * 2
    n_on = cv2.boxFilter(on, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    n_front = cv2.boxFilter(front, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    return (n_on > 0.5) & (n_on >= n_front)


def rays_to_planes(origins: torch.Tensor, dirs: torch.Tensor, planes: torch.Tensor,
                   extents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance [N] along each ray (``origins``, unit ``dirs`` [N, 3]) to the nearest bounding plane it is headed
    for (inf when none) and that plane's index [N] (-1 when none); ``planes`` [P, 4] as :func:`fit_bounding_planes`.
    With ``extents`` ([P, K, 3], :func:`plane_extents`) a plane counts only where the ray meets it within them."""
    inf = torch.full_like(origins[:, 0], float("inf"))
    if planes.shape[0] == 0:
        return inf, torch.full(inf.shape, -1, dtype=torch.int64, device=inf.device)
    n, d = planes[:, :3].to(origins.dtype), planes[:, 3].to(origins.dtype)
    side = origins @ n.T + d  # [N, P] > 0 on the cameras' side
    speed = dirs @ n.T  # [N, P] < 0 when heading for the plane
    heading = (speed < -1e-6) & (side > 0)
    t = torch.where(heading, side / (-speed).clamp_min(1e-6), inf[:, None])
    if extents is not None:
        ext = extents.to(origins.dtype)
        for p in range(planes.shape[0]):
            ok = torch.isfinite(t[:, p])
            hit = origins[ok] + dirs[ok] * t[ok, p, None]
            xy = plane_coordinates(hit, planes[p].to(origins.dtype))
            inside = (xy @ ext[p, :, :2].T + ext[p, :, 2] >= 0).all(dim=1)
            t[ok.nonzero(as_tuple=True)[0][~inside], p] = float("inf")
    t, index = t.min(dim=1)
    return t, torch.where(torch.isfinite(t), index, torch.full_like(index, -1))


def distance_to_planes(origins: torch.Tensor, dirs: torch.Tensor, planes: torch.Tensor) -> torch.Tensor:
    """[N] distance along each ray to the nearest bounding plane it is headed for, inf when none
    (:func:`rays_to_planes`'s first part)."""
    return rays_to_planes(origins, dirs, planes)[0]


@dataclass(frozen=True)
class PlaneTargetOptions:
    """Which masks of a keyframe lie on a bounding plane, so that their pixels take the plane's depth."""

    min_targets: int = 8
    """A mask needs at least this many depth targets (triangulated or stereo) to be judged."""
    edge: float = 0.015
    """Pixels within this fraction of the image width of the mask's outline keep no plane depth: a mask's outline
    is off by a few pixels (SAM's boundary noise), and a floor's that spills onto a table leg would pull the leg
    into the floor."""
    window: float = 0.1
    """Within a mask that lies on a plane, a pixel takes the plane's depth only where its neighbourhood (this
    fraction of the image width either side) holds one of the mask's targets on the plane and no more in front of
    it than on it: the plane fills between its targets. Two touching objects that the 2D stage merged into one mask
    (a grey desk on the explore scene's grey floor, in one keyframe of 105) are told apart: the desk's top has no
    target on the floor."""
    on_plane: float = 0.05
    """A target within this fraction of its depth of the plane lies on it."""
    min_share: float = 0.4
    """At least this share of a mask's targets lie on the plane..."""
    max_in_front: float = 0.6
    """...and at most this share lie in front of it by more than ``on_plane``. The demo's floor masks had 30-60 %
    of their few targets that far in front (a periodic texture's wrong matches), an object standing on the floor
    nearly all of them. Measured on the demo without depth (63 keyframes, the true depth as reference): 26 % of the
    floor's pixels got the plane's depth, none of them more than 5 % off, and none of the table's or the objects'
    (without ``edge`` and ``window`` 55 % of the floor's and 0.7 % of the table's; with (0.6, 0.15) and neither,
    12.8 % of the floor's)."""


def masks_on_planes(depth: np.ndarray, rows: np.ndarray, K: np.ndarray, c2w: np.ndarray, planes: np.ndarray,
                    options: PlaneTargetOptions | None = None) -> tuple[list[np.ndarray], list[tuple[np.ndarray, int]]]:
    """The z-depth of each plane per pixel (P arrays [H, W], inf where the ray does not meet it) and the masks of a
    keyframe that lie on a plane, as ([H, W] bool, plane index): most of a mask's targets lie on the plane and few in
    front (:class:`PlaneTargetOptions`; arguments as :func:`plane_depth_targets`)."""
    opt = options or PlaneTargetOptions()
    H, W = depth.shape
    if len(planes) == 0 or not (rows > 0).any():
        return [], []
    o, d, cos = image_rays(np.asarray(K, np.float64), np.asarray(c2w, np.float64), W, H)
    z_all = []
    for plane in planes:  # per plane: its z-depth per pixel (inf where the ray does not meet it)
        zp = distance_to_planes(o.double(), d.double(), torch.as_tensor(plane[None], dtype=torch.float64))
        z_all.append((zp * cos.double()).numpy().reshape(H, W))
    has = np.isfinite(depth)
    flat_rows = rows.reshape(-1)
    found = []
    for r in np.unique(flat_rows[flat_rows > 0]):
        mask = rows == r
        targets = mask & has
        if targets.sum() < opt.min_targets:
            continue
        for p, zp in enumerate(z_all):
            meets = np.isfinite(zp[targets])
            if not meets.mean() > 0.9:  # the mask's rays must head for the plane
                continue
            rel = (depth[targets][meets] - zp[targets][meets]) / zp[targets][meets]  # < 0: in front of the plane
            share = float(np.mean(np.abs(rel) <= opt.on_plane))
            front = float(np.mean(rel < -opt.on_plane))
            if share >= opt.min_share and front <= opt.max_in_front:
                found.append((mask, p))
                break
    return z_all, found


def plane_depth_targets(depth: np.ndarray, rows: np.ndarray, K: np.ndarray, c2w: np.ndarray, planes: np.ndarray,
                        max_depth: float, options: PlaneTargetOptions | None = None,
                        masks: tuple | None = None) -> np.ndarray:
    """[H, W] z-depth of the bounding plane where a keyframe's mask lies on it, NaN elsewhere.

    ``depth`` [H, W]: the keyframe's depth targets (z, NaN where none); ``rows`` [H, W]: its object-level mask rows
    (0: no mask); ``planes`` [P, 4] as :func:`fit_bounding_planes`. A mask lies on a plane when most of its targets
    do (:func:`masks_on_planes`); its pixels without a target whose ray meets that plane within ``max_depth``
    (z), away from its outline (``edge``) and near its targets on the plane (``window``), get the plane's depth.
    The masks say which pixels are one surface, which the plane alone cannot: a ray
    towards the floor may end on a table leg in front of it."""
    opt = options or PlaneTargetOptions()
    H, W = depth.shape
    out = np.full((H, W), np.nan, np.float32)
    has = np.isfinite(depth)
    z_all, on = masks if masks is not None else masks_on_planes(depth, rows, K, c2w, planes, opt)
    for mask, p in on:
        zp = z_all[p]
        fill = _inner(mask, opt.edge * W) & ~has & np.isfinite(zp) & (zp <= max_depth) & _on_plane_nearby(
            depth, zp, mask & has, opt.on_plane, max(1, int(round(opt.window * W))))
        out[fill] = zp[fill]
    return out


def plane_seen_points(depth: np.ndarray, rows: np.ndarray, K: np.ndarray, c2w: np.ndarray, planes: np.ndarray,
                      max_distance: float, options: PlaneTargetOptions | None = None, stride: int = 2,
                      masks: tuple | None = None) -> np.ndarray:
    """[M, 3] where the rays of a keyframe's masks that lie on a plane (:func:`masks_on_planes`, ``edge`` in from
    their outlines, every ``stride``-th pixel) meet it, within ``max_distance`` along the ray: how far the 2D stage
    saw the plane, beyond the depth targets' reach (a floor's mask covers the far floor, up to its edge). ``masks``:
    :func:`masks_on_planes`'s result for this keyframe when already computed (as for :func:`plane_depth_targets`)."""
    opt = options or PlaneTargetOptions()
    H, W = depth.shape
    z_all, on = masks if masks is not None else masks_on_planes(depth, rows, K, c2w, planes, opt)
    if not on:
        return np.zeros((0, 3))
    o, d, cos = image_rays(np.asarray(K, np.float64), np.asarray(c2w, np.float64), W, H)
    o, d, cos = o.numpy().reshape(H, W, 3), d.numpy().reshape(H, W, 3), cos.numpy().reshape(H, W)
    grid = np.zeros((H, W), bool)
    grid[::stride, ::stride] = True
    out = []
    for mask, p in on:
        t = z_all[p] / cos
        pick = _inner(mask, opt.edge * W) & grid & np.isfinite(t) & (t <= max_distance)
        out.append(o[pick] + d[pick] * t[pick][:, None])
    return np.concatenate(out)


def _inner(mask: np.ndarray, edge: float) -> np.ndarray:
    """``mask`` eroded by ``edge`` pixels (rounded)."""
    radius = int(round(edge))
    if radius <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
    return cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
