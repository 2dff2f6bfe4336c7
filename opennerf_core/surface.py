"""The scene's surface as a voxel-averaged point cloud (from keyframe depth), and z-buffered splatting of per-point
values into a view: queries read the field at these points instead of volume-rendering images."""

from __future__ import annotations

import threading

import numpy as np

_KEY_BITS = 21  # per axis: voxel indices in [-2^20, 2^20) pack into one int64


def _packed(keys: np.ndarray) -> np.ndarray | None:
    """[N, 3] int64 voxel indices -> [N] int64 (21 bits per axis; the order of the packed values is the
    lexicographic order of the indices), or None when an index is outside [-2^20, 2^20)."""
    half = 1 << (_KEY_BITS - 1)
    if keys.size and (keys.min() < -half or keys.max() >= half):
        return None
    k = keys + half
    return (k[:, 0] << (2 * _KEY_BITS)) | (k[:, 1] << _KEY_BITS) | k[:, 2]


def voxel_groups(keys: np.ndarray) -> np.ndarray:
    """[N, 3] int64 voxel indices -> [N] group of each (0..G-1, groups ordered as the indices sort).

    Indices that fit 21 bits per axis are packed into one int64 and grouped by a 1-D unique (17x faster than
    ``np.unique(axis=0)``, which this falls back to for a scene over a million voxels across)."""
    packed = _packed(keys)
    if packed is not None:
        return np.unique(packed, return_inverse=True)[1].reshape(-1)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)


class SurfaceCloud:
    """Incremental voxel-averaged points with colours (thread-safe)."""

    def __init__(self) -> None:
        self._points = np.zeros((0, 3), dtype=np.float64)
        self._colors = np.zeros((0, 3), dtype=np.float64)
        self._counts = np.zeros(0, dtype=np.int64)
        self._stamps = np.zeros(0, dtype=np.int64)
        """When each point's voxel last got a sample (the ``stamp`` of that ``add``)."""
        self._keys: np.ndarray | None = np.zeros(0, dtype=np.int64)
        """Each point's packed voxel index, ascending (points are kept in that order); None when unknown (after
        ``set``, or for a cloud beyond the packed range), and the next ``add`` regroups the whole cloud."""
        self._voxel: float | None = None
        self._lock = threading.Lock()
        self.version = 0
        """Incremented on every change (caches of views of the cloud key on it)."""

    def __len__(self) -> int:
        return int(self._points.shape[0])

    def add(self, points: np.ndarray, colors: np.ndarray, voxel: float, stamp: int = 0) -> None:
        """Merge new points [N, 3] with colours [N, 3] (uint8) into the cloud at voxel size ``voxel``; the voxels
        they fall in are stamped ``stamp`` (the map's observation clock, see :meth:`drop_oldest`).

        Costs O(N log P) for a cloud of P points plus one copy of it where new voxels are inserted: the new points
        are grouped among themselves and found in the cloud's sorted voxel keys (regrouping the whole cloud on
        every keyframe made ~300 bytes of temporaries per cloud point each time)."""
        if points.shape[0] == 0:
            return
        with self._lock:
            self.version += 1
            if self._voxel is None:
                self._voxel = float(voxel)
            pts = np.asarray(points, np.float64)
            keys = _packed(np.floor(pts / self._voxel).astype(np.int64))
            if keys is None or self._keys is None:
                self._regroup(pts, np.asarray(colors, np.float64), stamp)
                return
            uk, inverse = np.unique(keys, return_inverse=True)
            inverse = inverse.reshape(-1)
            n = np.bincount(inverse, minlength=uk.size).astype(np.float64)
            sp = np.stack([np.bincount(inverse, weights=pts[:, i], minlength=uk.size) for i in range(3)], 1)
            sc = np.stack([np.bincount(inverse, weights=colors[:, i].astype(np.float64), minlength=uk.size)
                           for i in range(3)], 1)
            pos = np.searchsorted(self._keys, uk)
            old = pos < self._keys.size
            old[old] = self._keys[pos[old]] == uk[old]
            at = pos[old]
            c0, c1 = self._counts[at].astype(np.float64), n[old]
            total = (c0 + c1)[:, None]
            self._points[at] = (self._points[at] * c0[:, None] + sp[old]) / total
            self._colors[at] = (self._colors[at] * c0[:, None] + sc[old]) / total
            self._counts[at] += n[old].astype(np.int64)
            self._stamps[at] = stamp
            new = ~old
            if new.any():
                ins = pos[new]
                self._keys = np.insert(self._keys, ins, uk[new])
                self._points = np.insert(self._points, ins, sp[new] / n[new, None], axis=0)
                self._colors = np.insert(self._colors, ins, sc[new] / n[new, None], axis=0)
                self._counts = np.insert(self._counts, ins, n[new].astype(np.int64))
                self._stamps = np.insert(self._stamps, ins, stamp)

    def remove(self, points: np.ndarray, colors: np.ndarray) -> int:
        """Take out points that an earlier :meth:`add` merged (the same arrays): each voxel they fall in loses their
        share of its mean colour and position and their count, and a voxel left without samples goes. Voxels dropped
        since (eviction, a crop) are skipped; one that has fewer samples left than are taken out goes. Returns how
        many points of the cloud went."""
        if points.shape[0] == 0 or self._voxel is None:
            return 0
        with self._lock:
            if self._keys is None and len(self._points):
                self._regroup(np.zeros((0, 3)), np.zeros((0, 3)), 0)
            pts = np.asarray(points, np.float64)
            keys = _packed(np.floor(pts / self._voxel).astype(np.int64))
            if keys is None or self._keys is None or not len(self._keys):
                return 0
            uk, inverse = np.unique(keys, return_inverse=True)
            inverse = inverse.reshape(-1)
            n = np.bincount(inverse, minlength=uk.size)
            sp = np.stack([np.bincount(inverse, weights=pts[:, i], minlength=uk.size) for i in range(3)], 1)
            sc = np.stack([np.bincount(inverse, weights=colors[:, i].astype(np.float64), minlength=uk.size)
                           for i in range(3)], 1)
            pos = np.minimum(np.searchsorted(self._keys, uk), len(self._keys) - 1)
            hit = self._keys[pos] == uk
            if not hit.any():
                return 0
            self.version += 1
            at, n, sp, sc = pos[hit], n[hit], sp[hit], sc[hit]
            left = self._counts[at] - n
            stay = left > 0
            a = at[stay]
            c0, c1 = self._counts[a].astype(np.float64)[:, None], left[stay].astype(np.float64)[:, None]
            self._points[a] = (self._points[a] * c0 - sp[stay]) / c1
            self._colors[a] = np.clip((self._colors[a] * c0 - sc[stay]) / c1, 0.0, 255.0)
            self._counts[a] = left[stay]
            keep = np.ones(len(self._points), bool)
            keep[at[~stay]] = False
            self._subset(keep)
            return int((~stay).sum())

    def _regroup(self, points: np.ndarray, colors: np.ndarray, stamp: int) -> None:
        """Group the whole cloud with new points (float64) by voxel: the path for a cloud without keys."""
        pts = np.concatenate([self._points, points])
        cols = np.concatenate([self._colors, colors])
        w = np.concatenate([self._counts, np.ones(points.shape[0], dtype=np.int64)])
        stamps = np.concatenate([self._stamps, np.full(points.shape[0], stamp, dtype=np.int64)])
        keys = np.floor(pts / self._voxel).astype(np.int64)
        packed = _packed(keys)
        if packed is None:
            inverse = np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)
            self._keys = None
        else:
            self._keys, inverse = np.unique(packed, return_inverse=True)
            inverse = inverse.reshape(-1)
        m = int(inverse.max()) + 1
        counts = np.bincount(inverse, weights=w, minlength=m)
        sp = np.stack([np.bincount(inverse, weights=pts[:, i] * w, minlength=m) for i in range(3)], 1)
        sc = np.stack([np.bincount(inverse, weights=cols[:, i] * w, minlength=m) for i in range(3)], 1)
        self._points = sp / counts[:, None]
        self._colors = sc / counts[:, None]
        self._counts = counts.astype(np.int64)
        self._stamps = np.zeros(m, dtype=np.int64)
        np.maximum.at(self._stamps, inverse, stamps)

    def _subset(self, keep: np.ndarray) -> None:
        self._points, self._colors, self._counts = self._points[keep], self._colors[keep], self._counts[keep]
        self._stamps = self._stamps[keep]
        if self._keys is not None:
            self._keys = self._keys[keep]

    def crop(self, box: np.ndarray) -> None:
        with self._lock:
            self.version += 1
            self._subset(np.all((self._points >= box[0]) & (self._points <= box[1]), axis=1))

    def crop_to(self, keep) -> None:  # noqa: ANN001 - callable(points [N, 3]) -> [N] bool
        """Keep the points for which ``keep(points)`` is true."""
        with self._lock:
            inside = np.asarray(keep(self._points), bool)
            if inside.all():
                return
            self.version += 1
            self._subset(inside)

    def drop_blocks(self, blocks: np.ndarray, block_size: float) -> int:
        """Drop the points inside the given blocks ([M, 3] integer block coordinates of edge ``block_size``);
        returns how many were dropped."""
        if len(blocks) == 0:
            return 0
        with self._lock:
            keys = np.floor(self._points / block_size).astype(np.int64)
            groups = voxel_groups(np.concatenate([np.asarray(blocks, np.int64).reshape(-1, 3), keys]))
            dropped_groups = np.zeros(int(groups.max()) + 1, bool)
            dropped_groups[groups[: len(blocks)]] = True
            gone = dropped_groups[groups[len(blocks) :]]
            if gone.any():
                self.version += 1
                self._subset(~gone)
            return int(gone.sum())

    def drop_oldest(self, keep: int) -> int:
        """Keep the ``keep`` most recently stamped points (ties broken by voxel order); returns how many went."""
        with self._lock:
            n = len(self._points)
            if n <= keep:
                return 0
            self.version += 1
            newest = np.sort(np.argsort(-self._stamps, kind="stable")[: max(0, int(keep))])
            self._subset(newest)
            return n - len(newest)

    def set(self, points: np.ndarray, colors: np.ndarray) -> None:
        with self._lock:
            self.version += 1
            self._points = np.asarray(points, dtype=np.float64)
            self._colors = np.asarray(colors, dtype=np.float64)
            self._counts = np.ones(len(self._points), dtype=np.int64)
            self._stamps = np.zeros(len(self._points), dtype=np.int64)
            self._keys = None  # regrouped by the next add

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(points [P, 3] float32, colours [P, 3] uint8) copies."""
        with self._lock:
            return self._points.astype(np.float32), self._colors.round().clip(0, 255).astype(np.uint8)


def project_to_pixels(
    points: np.ndarray, K: np.ndarray, c2w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World points [N, 3] -> the pixel each falls in (column u, row v, int32: the pixel whose centre, at integer
    coordinates, is nearest), z-depth [N] float32 and the in-front mask [N]. In float32 columns: 3x faster than
    ``geometry.project_points`` for a query's cloud."""
    w2c = np.linalg.inv(np.asarray(c2w, np.float64))
    M = np.asarray(K, np.float64) @ w2c[:3]
    M[:2] += 0.5 * M[2]  # floor(u + 0.5): rows u z + z / 2, so the floors below round to the nearest centre
    M = M.astype(np.float32)
    h = np.asarray(points, np.float32) @ np.ascontiguousarray(M[:, :3].T)
    z = h[:, 2] + M[2, 3]
    front = z > 1e-6
    inv = np.float32(1.0) / np.where(front, z, np.float32(1.0))
    lim = np.float32(1 << 30)  # far outside any image, and a safe int32
    u = np.floor(np.clip((h[:, 0] + M[0, 3]) * inv, -lim, lim)).astype(np.int32)
    v = np.floor(np.clip((h[:, 1] + M[1, 3]) * inv, -lim, lim)).astype(np.int32)
    return u, v, z, front


SEE_THROUGH_DEPTH_RATIO = 1.1
"""A splatted pixel whose depth exceeds this factor times the nearest depth around it is a point seen through a
gap of the cloud (:func:`splat_index`'s ``occlusion_radius``)."""


def splat_index(
    points: np.ndarray, K: np.ndarray, c2w: np.ndarray, width: int, height: int, radius: int = 1,
    occlusion_radius: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """The z-buffer of a splat: ``(pixels [M] flat indices, points [M] indices)``, the nearest point of each pixel
    that any point's (2 radius + 1)^2 footprint reaches; footprint pixels farther from the centre lose to the centre
    pixel of any point at similar depth. It depends on the points and the view only, so one index serves every query
    of that view (:func:`fill_splat`).

    Two passes instead of one over every footprint pixel (9x fewer scattered writes at radius 1): the nearest point
    centred on each pixel of the image padded by ``radius``, then each pixel takes the nearest of its neighbours'
    with the footprint's depth penalty. The penalty scales depth, so this picks the same point as splatting whole
    footprints.

    ``occlusion_radius`` > 0: a sampled surface has gaps between its points, and a point behind the surface shows
    through them. Such a pixel is left empty: one whose depth is more than :data:`SEE_THROUGH_DEPTH_RATIO` times
    the nearest depth within ``occlusion_radius`` pixels of it (background pixels that close to a nearer object's
    outline are left empty too)."""
    r = int(radius)
    u, v, z, front = project_to_pixels(points, K, c2w)
    keep = front & (u >= -r) & (u < width + r) & (v >= -r) & (v < height + r)
    src = np.flatnonzero(keep)
    if src.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    wp, hp = width + 2 * r, height + 2 * r
    pix, z = (v[keep].astype(np.int64) + r) * wp + (u[keep] + r), z[keep]
    zbuf = np.full(hp * wp, np.inf, dtype=z.dtype)
    np.minimum.at(zbuf, pix, z)
    win = z == zbuf[pix]
    centre = np.full(hp * wp, -1, np.int64)
    centre[pix[win]] = src[win]
    zbuf, centre = zbuf.reshape(hp, wp), centre.reshape(hp, wp)
    best = zbuf[r : r + height, r : r + width].copy()
    owner = centre[r : r + height, r : r + width].copy()
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            if du == 0 and dv == 0:
                continue
            # Pixel (y, x) is reached by the footprint of the point centred on (y - dv, x - du).
            ys, xs = slice(r - dv, r - dv + height), slice(r - du, r - du + width)
            cand = zbuf[ys, xs] * zbuf.dtype.type(1.0 + 1e-3 * (abs(du) + abs(dv)))
            closer = cand < best
            np.minimum(best, cand, out=best)
            np.copyto(owner, centre[ys, xs], where=closer)
    if occlusion_radius > 0:
        import cv2

        size = 2 * int(occlusion_radius) + 1
        nearest = cv2.erode(best.astype(np.float32), np.ones((size, size), np.uint8), borderType=cv2.BORDER_REPLICATE)
        owner[best > SEE_THROUGH_DEPTH_RATIO * nearest] = -1
    owner = owner.ravel()
    hit = np.flatnonzero(owner >= 0)
    return hit, owner[hit]


def fill_splat(index: tuple[np.ndarray, np.ndarray], values: np.ndarray, colors: np.ndarray | None, width: int,
               height: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Paint per-point ``values`` (and ``colors``) through a :func:`splat_index`: ``(values image [H, W] float32,
    NaN where no point lands; colour image [H, W, 3] uint8 or None)``."""
    pix, idx = index
    out = np.full(height * width, np.nan, dtype=np.float32)
    out[pix] = values[idx]
    rgb = None
    if colors is not None:
        rgb = np.zeros((height * width, 3), dtype=np.uint8)
        rgb[pix] = colors[idx]
        rgb = rgb.reshape(height, width, 3)
    return out.reshape(height, width), rgb


def splat_points(
    points: np.ndarray,
    values: np.ndarray,
    colors: np.ndarray,
    K: np.ndarray,
    c2w: np.ndarray,
    width: int,
    height: int,
    radius: int = 1,
    occlusion_radius: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Project points with a z-buffer: the nearest point wins each pixel of a (2 radius + 1)^2 footprint (points
    seen through gaps of a nearer surface left out with ``occlusion_radius``, see :func:`splat_index`).

    Returns (values image [H, W] float32 with NaN where no point lands, colour image [H, W, 3] uint8).
    """
    index = splat_index(points, K, c2w, width, height, radius, occlusion_radius)
    return fill_splat(index, values, colors, width, height)
