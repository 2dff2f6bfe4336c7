"""The procedural demo scene: a table with everyday objects, rendered exactly by a small numpy ray caster.

Everything here is deterministic for a seed and free of ROS. The renderer intersects camera rays analytically with
boxes, capped cylinders, cones, spheres, a hollow cup and a spherical bowl shell, and sphere-traces the torus (donut,
mug handle) on the few rays that reach its bounding sphere; ids are therefore exact per pixel and depth is exact to
~1e-6 m. Shading is Lambert with an ambient term and one directional light (no shadows, no anti-aliasing).

Conventions (those of :mod:`opennerf_core.types`):
- world: z up, metres; the floor is z = 0, the table top is at ``TABLE_TOP_Z``, the table centre at x = y = 0;
- ``pose_c2w`` maps the camera *optical* frame (x right, y down, z forward) to world;
- pixel ``(u, v)`` (column, row) is sampled at its centre, whose image coordinates are ``(u, v)`` in ``K``'s
  convention (OpenCV / ROS CameraInfo: the top-left pixel's centre is (0, 0)), i.e. its ray is ``K^-1 [u, v, 1]``;
- depth is z-depth along the optical axis (float32 metres); the background (a plain wall/sky colour) has
  depth 0 (= invalid) and id 0;
- object ids are 1..99 (the table is 1, the floor 2), part ids are 100+; the part image is 0 off parts. A part's
  pixels also carry its object's id in the object image.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from opennerf_core.types import Frame, SceneLabels

TABLE_TOP_Z = 0.76
"""Height of the table top above the floor (metres)."""

OPTICAL_FRAME_ID = "camera_optical_frame"
"""frame_id given to the rendered frames."""

_T_MIN = 1e-6
"""Smallest accepted ray parameter (metres): hits closer than this are the ray's own origin."""


# --------------------------------------------------------------------------------------------------------------------
# Configuration and results
# --------------------------------------------------------------------------------------------------------------------


@dataclass
class SceneConfig:
    """What to render: the scene's seed, the image size and the camera's path around the table."""

    seed: int = 0
    """Seed of the layout (object positions, yaw, colour shades) and of the camera path's phases."""
    num_frames: int = 72
    """Number of frames along the path (one orbit of the table)."""
    width: int = 200
    """Image width in pixels."""
    height: int = 150
    """Image height in pixels."""
    fov_deg: float = 60.0
    """Horizontal field of view in degrees (square pixels, principal point at the image centre)."""
    radius_min: float = 1.1
    """Smallest horizontal distance of the camera from the table centre (metres)."""
    radius_max: float = 1.6
    """Largest horizontal distance of the camera from the table centre (metres)."""
    height_min: float = 1.05
    """Lowest camera height above the floor (metres); the table top is at 0.76."""
    height_max: float = 1.6
    """Highest camera height above the floor (metres)."""
    revolutions: float = 1.0
    """Turns around the table over the whole path."""
    look_jitter: float = 0.04
    """Amplitude (metres) of the smooth wobble of the look-at point around the table centre."""
    rate_hz: float = 10.0
    """Frame rate used for the frames' stamps."""
    start_ns: int = 1_700_000_000_000_000_000
    """Stamp of the first frame (nanoseconds since the epoch)."""

    def validate(self) -> None:
        """Raise ValueError naming the first field that is out of range."""
        if self.num_frames < 1:
            raise ValueError(f"SceneConfig.num_frames must be >= 1, got {self.num_frames}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"SceneConfig image size must be at least 8x8, got {self.width}x{self.height}")
        if not 1.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"SceneConfig.fov_deg must be in [1, 150], got {self.fov_deg}")
        if not 0.5 <= self.radius_min <= self.radius_max:
            raise ValueError(
                f"SceneConfig radius range must satisfy 0.5 <= radius_min <= radius_max, "
                f"got [{self.radius_min}, {self.radius_max}]"
            )
        if not TABLE_TOP_Z + 0.1 <= self.height_min <= self.height_max:
            raise ValueError(
                f"SceneConfig height range must satisfy {TABLE_TOP_Z + 0.1:.2f} <= height_min <= height_max, "
                f"got [{self.height_min}, {self.height_max}]"
            )
        if self.rate_hz <= 0:
            raise ValueError(f"SceneConfig.rate_hz must be > 0, got {self.rate_hz}")


@dataclass
class RenderedView:
    """One rendered image with its exact depth and ids."""

    rgb: np.ndarray
    """[H, W, 3] uint8 RGB."""
    depth: np.ndarray
    """[H, W] float32 z-depth in metres, 0 on the background."""
    objects: np.ndarray
    """[H, W] uint16 object id (0 = background)."""
    parts: np.ndarray
    """[H, W] uint16 part id (0 = not on a part)."""


@dataclass(frozen=True)
class ObjectInfo:
    """Summary of one annotated object or part, in world coordinates."""

    id: int
    name: str
    parent_id: int | None
    """Object id a part belongs to; None for objects."""
    centre: np.ndarray
    """[3] centre of ``bbox_min``..``bbox_max``."""
    bbox_min: np.ndarray
    """[3] corner of a (slightly conservative) axis-aligned bounding box."""
    bbox_max: np.ndarray
    """[3] opposite corner."""


# --------------------------------------------------------------------------------------------------------------------
# Procedural textures: albedo(p_local [n, 3], n_local [n, 3]) -> [n, 3] float in [0, 1]
# --------------------------------------------------------------------------------------------------------------------


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice coordinates [n] -> deterministic pseudo-random values in [0, 1) (a murmur-style mix)."""
    h = (
        ix.astype(np.int64).astype(np.uint64) * np.uint64(73856093)
        ^ iy.astype(np.int64).astype(np.uint64) * np.uint64(19349663)
        ^ iz.astype(np.int64).astype(np.uint64) * np.uint64(83492791)
        ^ np.uint64((seed * 2654435761) & 0xFFFFFFFF)
    )
    h ^= h >> np.uint64(13)
    h *= np.uint64(0x5BD1E995)
    h ^= h >> np.uint64(15)
    h *= np.uint64(0x2545F491)
    h ^= h >> np.uint64(17)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(1 << 24)


def value_noise(p: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth lattice noise in [0, 1) at points ``p`` [n, 3] with cells of ``1/scale`` metres -> [n]."""
    q = p * scale
    i = np.floor(q)
    f = q - i
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: continuous derivative at cell borders
    ix, iy, iz = (i[:, k].astype(np.int64) for k in range(3))
    out = np.zeros(len(p))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                out += wx * wy * wz * _hash01(ix + dx, iy + dy, iz + dz, seed)
    return out


def _rgb(c: tuple[float, float, float]) -> np.ndarray:
    return np.asarray(c, dtype=np.float64)


@dataclass(frozen=True)
class Solid:
    """One flat colour."""

    color: tuple[float, float, float]

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        return np.broadcast_to(_rgb(self.color), p.shape).copy()


@dataclass(frozen=True)
class Checker:
    """3D checkerboard of cubes of side ``size`` (the floor tiles)."""

    c0: tuple[float, float, float]
    c1: tuple[float, float, float]
    size: float

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        cell = np.floor(p / self.size).astype(np.int64).sum(axis=1) % 2
        return np.where(cell[:, None] == 0, _rgb(self.c0), _rgb(self.c1))


@dataclass(frozen=True)
class SphereChecker:
    """Latitude/longitude checkerboard (the soccer ball)."""

    c0: tuple[float, float, float]
    c1: tuple[float, float, float]
    n_lat: int
    n_lon: int

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        r = np.linalg.norm(p, axis=1) + 1e-12
        lat = np.floor((np.arccos(np.clip(p[:, 2] / r, -1.0, 1.0)) / math.pi) * self.n_lat).astype(np.int64)
        lon = np.floor(((np.arctan2(p[:, 1], p[:, 0]) + math.pi) / (2 * math.pi)) * self.n_lon).astype(np.int64)
        return np.where(((lat + lon) % 2)[:, None] == 0, _rgb(self.c0), _rgb(self.c1))


@dataclass(frozen=True)
class Bands:
    """A base colour with bands ``[(lo, hi), ...]`` of another colour along local ``axis`` (stripes, labels)."""

    base: tuple[float, float, float]
    band: tuple[float, float, float]
    bands: tuple[tuple[float, float], ...]
    axis: int = 2

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        x = p[:, self.axis]
        inside = np.zeros(len(p), dtype=bool)
        for lo, hi in self.bands:
            inside |= (x >= lo) & (x < hi)
        return np.where(inside[:, None], _rgb(self.band), _rgb(self.base))


@dataclass(frozen=True)
class Wood:
    """Growth rings around a line parallel to local x, distorted by noise, plus fine grain (the table)."""

    light: tuple[float, float, float]
    dark: tuple[float, float, float]
    ring_spacing: float
    seed: int
    core: tuple[float, float] = (0.05, -0.35)
    """(y, z) of the tree's core line in local coordinates."""

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        r = np.hypot(p[:, 1] - self.core[0], p[:, 2] - self.core[1])
        r = r + 0.6 * self.ring_spacing * value_noise(p * np.array([0.15, 1.0, 1.0]), 12.0, self.seed)
        ring = 0.5 + 0.5 * np.cos(2 * math.pi * r / self.ring_spacing)
        grain = value_noise(p * np.array([0.05, 1.0, 1.0]), 300.0, self.seed + 1)
        t = np.clip(0.75 * ring**3 + 0.25 * grain, 0.0, 1.0)[:, None]
        return (1.0 - t) * _rgb(self.light) + t * _rgb(self.dark)


@dataclass(frozen=True)
class Speckles:
    """A base colour shaded by soft noise, with small dots of ``speck`` colours (apple skin, sprinkles)."""

    base: tuple[float, float, float]
    specks: tuple[tuple[float, float, float], ...]
    cell: float
    density: float
    seed: int
    shade: float = 0.25

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        tone = 1.0 - self.shade * value_noise(p, 25.0, self.seed)
        out = _rgb(self.base)[None, :] * tone[:, None]
        cells = np.floor(p / self.cell).astype(np.int64)
        pick = _hash01(cells[:, 0], cells[:, 1], cells[:, 2], self.seed + 7)
        # A dot is a ball of radius cell/3 around the cell centre, so specks stay round and sparse.
        centre = (cells + 0.5) * self.cell
        dot = (pick < self.density) & (np.linalg.norm(p - centre, axis=1) < self.cell / 3)
        if self.specks:
            which = np.floor(_hash01(cells[:, 0], cells[:, 1], cells[:, 2], self.seed + 11) * len(self.specks))
            colors = np.asarray(self.specks)[which.astype(np.int64)]
            out = np.where(dot[:, None], colors, out)
        return out


@dataclass(frozen=True)
class Icing:
    """Donut: dough below a wavy line, icing with sprinkles above it."""

    dough: tuple[float, float, float]
    icing: Speckles
    level: float
    seed: int

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        wave = 0.006 * np.sin(9.0 * np.arctan2(p[:, 1], p[:, 0]))
        top = p[:, 2] > self.level + wave
        out = np.broadcast_to(_rgb(self.dough), p.shape).copy()
        out *= (0.85 + 0.15 * value_noise(p, 60.0, self.seed))[:, None]
        if top.any():
            out[top] = self.icing.albedo(p[top], n[top])
        return out


@dataclass(frozen=True)
class InsideOutside:
    """Different materials for the inner and outer surface of a shell (the bowl), split at radius ``split``."""

    inner: Solid
    outer: Bands
    split: float

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        inner = np.linalg.norm(p, axis=1) < self.split
        return np.where(inner[:, None], self.inner.albedo(p, n), self.outer.albedo(p, n))


@dataclass(frozen=True)
class BookCover:
    """A closed book: cover colour with a title band on the large faces and the spine (-x), page lines elsewhere."""

    cover: tuple[float, float, float]
    title: tuple[float, float, float]
    pages: tuple[float, float, float]
    half: tuple[float, float, float]

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        hx, hy, hz = self.half
        # Which face: the coordinate closest to its bound (normals of boxes are axis-aligned).
        on_z = np.abs(np.abs(p[:, 2]) - hz) < 1e-4
        on_spine = np.abs(p[:, 0] + hx) < 1e-4
        page_lines = 0.85 + 0.15 * (np.floor(p[:, 2] / 0.002) % 2)
        out = _rgb(self.pages)[None, :] * page_lines[:, None]
        cover = on_z | on_spine
        title = cover & (np.abs(p[:, 1]) < 0.25 * hy) & (np.abs(p[:, 0]) < 0.8 * hx)
        out = np.where(cover[:, None], _rgb(self.cover), out)
        return np.where(title[:, None], _rgb(self.title), out)


@dataclass(frozen=True)
class WheelTexture:
    """A tyre with a grey hub on its flat faces."""

    tyre: tuple[float, float, float]
    hub: tuple[float, float, float]
    hub_radius: float

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        hub = (np.abs(n[:, 2]) > 0.5) & (np.hypot(p[:, 0], p[:, 1]) < self.hub_radius)
        return np.where(hub[:, None], _rgb(self.hub), _rgb(self.tyre))


# --------------------------------------------------------------------------------------------------------------------
# Shapes in local coordinates: intersect(o [n, 3], d [n, 3] unit) -> (t [n] (inf = miss), normal [n, 3]); sdf(p)
# --------------------------------------------------------------------------------------------------------------------


def _nearest(candidates: list[np.ndarray], normals: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Closest valid candidate per ray: ``candidates`` k x [n] (inf/nan = invalid), ``normals`` k x [n, 3]."""
    t = np.stack(candidates, axis=1)  # [n, k]
    t = np.where(np.isfinite(t) & (t > _T_MIN), t, np.inf)
    k = np.argmin(t, axis=1)
    rows = np.arange(len(t))
    return t[rows, k], np.stack(normals, axis=1)[rows, k]


def _roots(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roots of ``a t^2 + 2 b t + c = 0`` (small root first), nan where there is none."""
    disc = b * b - a * c
    ok = (disc >= 0) & (np.abs(a) > 1e-14)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    safe_a = np.where(ok, a, 1.0)
    t0 = np.where(ok, (-b - sq) / safe_a, np.nan)
    t1 = np.where(ok, (-b + sq) / safe_a, np.nan)
    return np.minimum(t0, t1), np.maximum(t0, t1)


def _plane_z(o: np.ndarray, d: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Parameter of the plane ``z`` and the hit points (nan where the ray is parallel)."""
    dz = d[:, 2]
    ok = np.abs(dz) > 1e-14
    t = np.where(ok, (z - o[:, 2]) / np.where(ok, dz, 1.0), np.nan)
    return t, o + t[:, None] * d


def _at(o: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
    return o + np.nan_to_num(t, nan=0.0, posinf=0.0)[:, None] * d


def _mask(t: np.ndarray, ok: np.ndarray) -> np.ndarray:
    return np.where(ok, t, np.inf)


def _radial(p: np.ndarray, sign: float = 1.0) -> np.ndarray:
    """Outward horizontal unit normal of a z-axis cylinder at points ``p`` [n, 3]."""
    r = np.hypot(p[:, 0], p[:, 1]) + 1e-12
    return sign * np.stack([p[:, 0] / r, p[:, 1] / r, np.zeros(len(p))], axis=1)


def _const(n: int, v: tuple[float, float, float]) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, dtype=np.float64), (n, 3))


def _sdf_capped_cylinder(p: np.ndarray, radius: float, z0: float, z1: float) -> np.ndarray:
    dr = np.hypot(p[:, 0], p[:, 1]) - radius
    dz = np.maximum(z0 - p[:, 2], p[:, 2] - z1)
    outside = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
    return outside + np.minimum(np.maximum(dr, dz), 0.0)


@dataclass(frozen=True)
class Box:
    """Axis-aligned box centred at the local origin with half extents ``half``."""

    half: tuple[float, float, float]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        h = np.asarray(self.half)
        return -h, h

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = np.asarray(self.half)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) > 1e-14, d, 1e-14)
            t1 = (-h - o) * inv
            t2 = (h - o) * inv
        tmin = np.minimum(t1, t2)
        tmax = np.maximum(t1, t2)
        axis = np.argmax(tmin, axis=1)
        t_near = tmin[np.arange(len(o)), axis]
        t_far = tmax.min(axis=1)
        hit = (t_near <= t_far) & (t_near > _T_MIN)
        normal = np.zeros_like(o)
        normal[np.arange(len(o)), axis] = -np.sign(d[np.arange(len(o)), axis])
        return _mask(t_near, hit), normal

    def sdf(self, p: np.ndarray) -> np.ndarray:
        q = np.abs(p) - np.asarray(self.half)
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


@dataclass(frozen=True)
class Cylinder:
    """Solid cylinder around local z from ``z0`` to ``z1``."""

    radius: float
    z0: float
    z1: float

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.radius
        return np.array([-r, -r, self.z0]), np.array([r, r, self.z1])

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(o)
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - self.radius**2
        cands, norms = [], []
        for t in _roots(a, b, c):
            p = _at(o, d, t)
            cands.append(_mask(t, (p[:, 2] >= self.z0) & (p[:, 2] <= self.z1)))
            norms.append(_radial(p))
        for z, nz in ((self.z0, -1.0), (self.z1, 1.0)):
            t, p = _plane_z(o, d, z)
            cands.append(_mask(t, np.hypot(p[:, 0], p[:, 1]) <= self.radius))
            norms.append(_const(n, (0.0, 0.0, nz)))
        return _nearest(cands, norms)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return _sdf_capped_cylinder(p, self.radius, self.z0, self.z1)


@dataclass(frozen=True)
class Cup:
    """Open cylinder (mug body): outer radius ``ro``, inner ``ri``, from z=0 to ``height``, floor ``floor`` thick."""

    ro: float
    ri: float
    height: float
    floor: float

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.ro
        return np.array([-r, -r, 0.0]), np.array([r, r, self.height])

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(o)
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        rr = o[:, 0] ** 2 + o[:, 1] ** 2
        cands, norms = [], []
        for radius, zlo, sign in ((self.ro, 0.0, 1.0), (self.ri, self.floor, -1.0)):
            for t in _roots(a, b, rr - radius**2):
                p = _at(o, d, t)
                cands.append(_mask(t, (p[:, 2] >= zlo) & (p[:, 2] <= self.height)))
                norms.append(_radial(p, sign))
        for z, rlo, rhi, nz in (
            (self.height, self.ri, self.ro, 1.0),
            (0.0, 0.0, self.ro, -1.0),
            (self.floor, 0.0, self.ri, 1.0),
        ):
            t, p = _plane_z(o, d, z)
            r = np.hypot(p[:, 0], p[:, 1])
            cands.append(_mask(t, (r >= rlo) & (r <= rhi)))
            norms.append(_const(n, (0.0, 0.0, nz)))
        return _nearest(cands, norms)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        outer = _sdf_capped_cylinder(p, self.ro, 0.0, self.height)
        cavity = _sdf_capped_cylinder(p, self.ri, self.floor, self.height + 1.0)
        return np.maximum(outer, -cavity)


@dataclass(frozen=True)
class Bowl:
    """Spherical shell (radii ``ri`` < ``ro`` about the local origin) between planes ``z_base`` and ``z_rim``."""

    ro: float
    ri: float
    z_rim: float
    z_base: float

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.ro
        return np.array([-r, -r, self.z_base]), np.array([r, r, self.z_rim])

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(o)
        b = (o * d).sum(axis=1)
        oo = (o * o).sum(axis=1)
        a = np.ones(n)
        cands, norms = [], []
        for radius, sign in ((self.ro, 1.0), (self.ri, -1.0)):
            for t in _roots(a, b, oo - radius**2):
                p = _at(o, d, t)
                cands.append(_mask(t, (p[:, 2] <= self.z_rim) & (p[:, 2] >= self.z_base)))
                norms.append(sign * p / radius)
        for z, nz, rlo in ((self.z_rim, 1.0, self.ri), (self.z_base, -1.0, 0.0)):
            t, p = _plane_z(o, d, z)
            r = np.linalg.norm(p, axis=1)
            cands.append(_mask(t, (r >= rlo) & (r <= self.ro)))
            norms.append(_const(n, (0.0, 0.0, nz)))
        return _nearest(cands, norms)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        r = np.linalg.norm(p, axis=1)
        return np.maximum.reduce([r - self.ro, self.ri - r, p[:, 2] - self.z_rim, self.z_base - p[:, 2]])


@dataclass(frozen=True)
class Cone:
    """Solid cone frustum around local z: radius ``r0`` at ``z0``, ``r1`` at ``z1``."""

    r0: float
    r1: float
    z0: float
    z1: float

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = max(self.r0, self.r1)
        return np.array([-r, -r, self.z0]), np.array([r, r, self.z1])

    def _line(self) -> tuple[float, float]:
        slope = (self.r1 - self.r0) / (self.z1 - self.z0)
        return self.r0 - slope * self.z0, slope  # radius(z) = a + slope z

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(o)
        a0, s = self._line()
        ro = a0 + s * o[:, 2]
        a = d[:, 0] ** 2 + d[:, 1] ** 2 - (s * d[:, 2]) ** 2
        b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1] - s * d[:, 2] * ro
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - ro**2
        cands, norms = [], []
        for t in _roots(a, b, c):
            p = _at(o, d, t)
            rad = a0 + s * p[:, 2]
            cands.append(_mask(t, (p[:, 2] >= self.z0) & (p[:, 2] <= self.z1) & (rad >= 0)))
            g = np.stack([p[:, 0], p[:, 1], -s * rad], axis=1)
            norms.append(g / (np.linalg.norm(g, axis=1, keepdims=True) + 1e-12))
        for z, radius, nz in ((self.z0, self.r0, -1.0), (self.z1, self.r1, 1.0)):
            t, p = _plane_z(o, d, z)
            cands.append(_mask(t, np.hypot(p[:, 0], p[:, 1]) <= radius))
            norms.append(_const(n, (0.0, 0.0, nz)))
        return _nearest(cands, norms)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        a0, s = self._line()
        side = (np.hypot(p[:, 0], p[:, 1]) - (a0 + s * p[:, 2])) / math.sqrt(1.0 + s * s)
        return np.maximum.reduce([side, self.z0 - p[:, 2], p[:, 2] - self.z1])


@dataclass(frozen=True)
class Sphere:
    """Solid sphere about the local origin."""

    radius: float

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.radius
        return np.full(3, -r), np.full(3, r)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b = (o * d).sum(axis=1)
        t0, t1 = _roots(np.ones(len(o)), b, (o * o).sum(axis=1) - self.radius**2)
        t = np.where(t0 > _T_MIN, t0, t1)
        p = _at(o, d, t)
        return _mask(t, np.isfinite(t)), p / self.radius

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p, axis=1) - self.radius


@dataclass(frozen=True)
class Torus:
    """Ring of radius ``major`` in the local xy-plane with tube radius ``minor``; optionally kept only where
    local x >= ``clip_x`` (the mug handle, whose cut face is hidden inside the mug wall)."""

    major: float
    minor: float
    clip_x: float | None = None

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.major + self.minor
        lo = np.array([-r if self.clip_x is None else self.clip_x, -r, -self.minor])
        return lo, np.array([r, r, self.minor])

    def sdf(self, p: np.ndarray) -> np.ndarray:
        ring = np.hypot(np.hypot(p[:, 0], p[:, 1]) - self.major, p[:, 2]) - self.minor
        return ring if self.clip_x is None else np.maximum(ring, self.clip_x - p[:, 0])

    def _normal(self, p: np.ndarray) -> np.ndarray:
        rxy = np.hypot(p[:, 0], p[:, 1]) + 1e-12
        k = (rxy - self.major) / rxy
        g = np.stack([p[:, 0] * k, p[:, 1] * k, p[:, 2]], axis=1)
        g /= np.linalg.norm(g, axis=1, keepdims=True) + 1e-12
        if self.clip_x is not None:
            ring = np.hypot(rxy - self.major, p[:, 2]) - self.minor
            cut = (self.clip_x - p[:, 0]) > ring
            g[cut] = (-1.0, 0.0, 0.0)
        return g

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Sphere tracing the exact SDF never overshoots; start where the ray enters the bounding sphere.
        bound = self.major + self.minor
        b = (o * d).sum(axis=1)
        t_in, t_out = _roots(np.ones(len(o)), b, (o * o).sum(axis=1) - bound**2)
        t_hit = np.full(len(o), np.inf)
        active = np.flatnonzero(np.isfinite(t_in) & (t_out > _T_MIN))
        t = np.maximum(t_in[active], 0.0)
        for _ in range(200):
            if len(active) == 0:
                break
            s = self.sdf(o[active] + t[:, None] * d[active])
            done = s < 1e-7
            t_hit[active[done]] = t[done]
            keep = ~done & (t + s <= t_out[active])
            active, t = active[keep], t[keep] + s[keep]
        p = _at(o, d, t_hit)
        return t_hit, self._normal(p)


Shape = Box | Cylinder | Cup | Bowl | Cone | Sphere | Torus


# --------------------------------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Primitive:
    """A shape placed in the world (``local -> world``: ``x_w = R @ x_l + t``) with its ids and material."""

    shape: Shape
    R: np.ndarray
    """[3, 3] rotation local -> world."""
    t: np.ndarray
    """[3] position of the local origin in world."""
    object_id: int
    part_id: int
    material: object
    """Anything with ``albedo(p_local [n, 3], n_local [n, 3]) -> [n, 3]``."""

    def to_local(self, x: np.ndarray) -> np.ndarray:
        """World points ``x`` [n, 3] -> local coordinates."""
        return (x - self.t) @ self.R

    def world_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.shape.bounds()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        w = corners @ self.R.T + self.t
        return w.min(axis=0), w.max(axis=0)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        lo, hi = self.shape.bounds()
        centre_local = 0.5 * (lo + hi)
        return self.R @ centre_local + self.t, float(0.5 * np.linalg.norm(hi - lo)) + 1e-6


@dataclass
class Scene:
    """Primitives plus the names of every object and part."""

    seed: int
    primitives: list[Primitive]
    labels: SceneLabels
    light_dir: np.ndarray = field(default_factory=lambda: _unit(np.array([0.45, 0.3, 1.0])))
    """[3] unit vector towards the directional light (world)."""
    ambient: float = 0.35
    """Ambient share of the shading."""
    diffuse: float = 0.75
    """Lambert share of the shading."""
    background_top: tuple[float, float, float] = (0.74, 0.82, 0.92)
    """Colour of the wall/sky for rays pointing up."""
    background_bottom: tuple[float, float, float] = (0.93, 0.93, 0.9)
    """Colour of the wall/sky for rays at or below the horizon."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_AXIS_Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation taking local z to y (wheels: a z-axis cylinder becomes an axle along the car's y)."""
_AXIS_Z_TO_MINUS_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Rotation taking local z to -y and local y to z (the handle's ring lies in the mug's xz-plane)."""

OBJECT_NAMES = {
    1: "table",
    2: "floor",
    3: "mug",
    4: "toy car",
    5: "bowl",
    6: "soccer ball",
    7: "book",
    8: "traffic cone",
    9: "water bottle",
    10: "donut",
    11: "apple",
}
"""Object id -> name (ids are fixed; the seed only moves, turns and tints the objects)."""

_SLOTS = {
    3: (-0.30, 0.22),
    4: (0.06, -0.20),
    5: (-0.02, 0.22),
    6: (0.36, 0.20),
    7: (-0.38, -0.20),
    8: (0.38, -0.20),
    9: (0.16, 0.08),
    10: (-0.18, -0.02),
    11: (0.34, 0.00),
}
"""Nominal (x, y) on the table of each object; far enough apart that the seeded jitter never makes them touch."""

_JITTER = 0.02
"""Largest seeded shift (metres) of an object from its slot along x and y."""


def _tint(rng: np.random.Generator, color: tuple[float, float, float], amount: float = 0.06) -> tuple:
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.0, 1.0)) for c in color)


def build_scene(seed: int = 0) -> Scene:
    """The table scene for ``seed``: same seed, same scene (positions jitter by <= 2 cm, yaw and shades vary)."""
    rng = np.random.default_rng(seed)
    prims: list[Primitive] = []
    parts: dict[int, tuple[str, int]] = {}
    next_part = [100]

    def new_part(name: str, object_id: int) -> int:
        next_part[0] += 1
        parts[next_part[0]] = (name, object_id)
        return next_part[0]

    def add(shape, R, t, oid, material, part=0) -> None:
        prims.append(Primitive(shape, np.asarray(R, float), np.asarray(t, float), oid, part, material))

    eye = np.eye(3)
    top_half = 0.02
    # Table (1): a wooden top and four legs (parts).
    add(
        Box((0.6, 0.4, top_half)),
        eye,
        (0.0, 0.0, TABLE_TOP_Z - top_half),
        1,
        Wood((0.76, 0.56, 0.36), (0.52, 0.33, 0.18), 0.035, seed),
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            add(
                Cylinder(0.03, 0.0, TABLE_TOP_Z - 2 * top_half),
                eye,
                (sx * 0.53, sy * 0.33, 0.0),
                1,
                Wood((0.6, 0.42, 0.26), (0.42, 0.27, 0.15), 0.02, seed + 3),
                new_part("table leg", 1),
            )
    # Floor (2): grey/beige tiles, 6 m square, top at z = 0.
    add(Box((3.0, 3.0, 0.01)), eye, (0.0, 0.0, -0.01), 2, Checker((0.62, 0.6, 0.56), (0.42, 0.41, 0.4), 0.5))

    def place(oid: int) -> tuple[np.ndarray, np.ndarray]:
        x, y = _SLOTS[oid]
        x += rng.uniform(-_JITTER, _JITTER)
        y += rng.uniform(-_JITTER, _JITTER)
        return _rot_z(rng.uniform(0.0, 2 * math.pi)), np.array([x, y, TABLE_TOP_Z])

    def local(R: np.ndarray, t: np.ndarray, offset, R_local=eye) -> tuple[np.ndarray, np.ndarray]:
        return R @ R_local, t + R @ np.asarray(offset, float)

    # Mug (3): striped cup with a handle (part).
    R, t = place(3)
    ro = 0.045
    add(
        Cup(ro, ro - 0.005, 0.10, 0.008),
        R,
        t,
        3,
        Bands(
            _tint(rng, (0.93, 0.93, 0.9)), _tint(rng, (0.8, 0.15, 0.15)), ((0.02, 0.035), (0.05, 0.065), (0.08, 0.1))
        ),
    )
    add(
        Torus(0.03, 0.008, clip_x=0.0),
        *local(R, t, (ro - 0.003, 0.0, 0.055), _AXIS_Z_TO_MINUS_Y),
        3,
        Solid(_tint(rng, (0.8, 0.15, 0.15))),
        new_part("handle", 3),
    )

    # Toy car (4): red body, blue cabin, four wheels (parts).
    R, t = place(4)
    add(Box((0.1, 0.05, 0.025)), *local(R, t, (0.0, 0.0, 0.045)), 4, Solid(_tint(rng, (0.85, 0.12, 0.1))))
    add(
        Box((0.05, 0.044, 0.02)),
        *local(R, t, (-0.01, 0.0, 0.09)),
        4,
        Bands((0.25, 0.45, 0.75), (0.85, 0.12, 0.1), ((-0.06, -0.045), (0.025, 0.04)), axis=0),
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            add(
                Cylinder(0.028, -0.01, 0.01),
                *local(R, t, (sx * 0.065, sy * 0.06, 0.028), _AXIS_Z_TO_Y),
                4,
                WheelTexture((0.08, 0.08, 0.08), (0.7, 0.7, 0.72), 0.014),
                new_part("wheel", 4),
            )

    # Bowl (5): spherical shell, cream inside, glazed blue outside with a white band.
    R, t = place(5)
    bowl = Bowl(0.09, 0.082, 0.03, -0.085)
    add(
        bowl,
        *local(R, t, (0.0, 0.0, -bowl.z_base)),
        5,
        InsideOutside(
            Solid((0.95, 0.92, 0.84)), Bands(_tint(rng, (0.2, 0.35, 0.7)), (0.95, 0.95, 0.95), ((0.0, 0.012),)), 0.086
        ),
    )

    # Soccer ball (6).
    R, t = place(6)
    add(Sphere(0.11), *local(R, t, (0.0, 0.0, 0.11)), 6, SphereChecker((0.95, 0.95, 0.95), (0.1, 0.1, 0.1), 6, 10))

    # Book (7).
    R, t = place(7)
    half = (0.11, 0.075, 0.02)
    add(
        Box(half),
        *local(R, t, (0.0, 0.0, half[2])),
        7,
        BookCover(_tint(rng, (0.15, 0.45, 0.25)), (0.95, 0.85, 0.3), (0.95, 0.93, 0.85), half),
    )

    # Traffic cone (8): orange with white bands on a square base.
    R, t = place(8)
    add(Box((0.07, 0.07, 0.008)), *local(R, t, (0.0, 0.0, 0.008)), 8, Solid((0.95, 0.42, 0.05)))
    add(
        Cone(0.055, 0.012, 0.016, 0.30),
        R,
        t,
        8,
        Bands((0.97, 0.45, 0.06), (0.97, 0.97, 0.97), ((0.11, 0.15), (0.2, 0.235))),
    )

    # Water bottle (9): translucent-looking blue body, white label, shoulder, cap (part).
    R, t = place(9)
    add(Cylinder(0.035, 0.0, 0.19), R, t, 9, Bands(_tint(rng, (0.45, 0.7, 0.9)), (0.96, 0.96, 0.96), ((0.07, 0.13),)))
    add(Cone(0.035, 0.015, 0.19, 0.22), R, t, 9, Solid((0.5, 0.74, 0.92)))
    add(Cylinder(0.017, 0.22, 0.25), R, t, 9, Solid(_tint(rng, (0.1, 0.3, 0.85))), new_part("bottle cap", 9))

    # Donut (10): dough with pink icing and sprinkles on top.
    R, t = place(10)
    sprinkles = Speckles(
        _tint(rng, (0.95, 0.55, 0.7)),
        ((1.0, 1.0, 1.0), (0.2, 0.6, 0.95), (0.98, 0.85, 0.2)),
        0.008,
        0.45,
        seed + 5,
        shade=0.1,
    )
    add(Torus(0.055, 0.025), *local(R, t, (0.0, 0.0, 0.025)), 10, Icing((0.82, 0.6, 0.34), sprinkles, 0.004, seed))

    # Apple (11): speckled red sphere with a stem (part).
    R, t = place(11)
    add(
        Sphere(0.045),
        *local(R, t, (0.0, 0.0, 0.045)),
        11,
        Speckles(_tint(rng, (0.78, 0.1, 0.1)), ((0.95, 0.8, 0.4),), 0.006, 0.25, seed + 9),
    )
    add(
        Cylinder(0.006, 0.04, 0.07), *local(R, t, (0.0, 0.0, 0.045)), 11, Solid((0.35, 0.22, 0.1)), new_part("stem", 11)
    )

    labels = SceneLabels(objects=dict(OBJECT_NAMES), parts=parts)
    return Scene(seed=seed, primitives=prims, labels=labels)


# --------------------------------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------------------------------


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """[3, 3] pinhole matrix with horizontal field of view ``fov_deg``, square pixels, centred principal point."""
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def camera_rays(K: np.ndarray, pose_c2w: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """World ray origin [3] and unit directions [H*W, 3] (row-major pixels) through the pixel centres."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)  # [N, 3]
    d_cam = pix @ np.linalg.inv(K).T
    d_world = d_cam @ pose_c2w[:3, :3].T
    return pose_c2w[:3, 3].copy(), d_world / np.linalg.norm(d_world, axis=1, keepdims=True)


def _background(scene: Scene, d: np.ndarray) -> np.ndarray:
    up = np.clip(d[:, 2], 0.0, 1.0)[:, None] ** 0.7
    return (1.0 - up) * _rgb(scene.background_bottom) + up * _rgb(scene.background_top)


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
    for index, prim in enumerate(scene.primitives):
        # Bounding-sphere cull in world: all rays share one origin, so this is one dot product per ray.
        centre, radius = prim.bounding_sphere()
        oc = centre - origin
        proj = d @ oc
        dist2 = oc @ oc - proj * proj
        near = np.flatnonzero((dist2 <= radius * radius) & (proj + radius > 0))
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


# --------------------------------------------------------------------------------------------------------------------
# Camera path and frames
# --------------------------------------------------------------------------------------------------------------------


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """[4, 4] optical-frame-to-world pose at ``eye`` [3] with +z towards ``target`` [3], image rows down (world -z)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    z = _unit(np.asarray(target, float) - np.asarray(eye, float))
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to 'up'")
    x = _unit(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def camera_path(config: SceneConfig) -> list[np.ndarray]:
    """Optical-frame-to-world poses [4, 4] for ``config.num_frames`` frames: a smooth orbit of the table whose
    radius and height oscillate between their bounds, looking at the table centre with a slow seeded wobble."""
    config.validate()
    rng = np.random.default_rng(10_000 + config.seed)
    phases = rng.uniform(0.0, 2 * math.pi, size=6)
    r_mid = 0.5 * (config.radius_min + config.radius_max)
    r_amp = 0.5 * (config.radius_max - config.radius_min)
    h_mid = 0.5 * (config.height_min + config.height_max)
    h_amp = 0.5 * (config.height_max - config.height_min)
    target0 = np.array([0.0, 0.0, TABLE_TOP_Z])
    poses = []
    for i in range(config.num_frames):
        s = i / config.num_frames  # one period of every oscillation, so a full orbit closes smoothly
        angle = 2 * math.pi * config.revolutions * s + phases[0]
        radius = r_mid + r_amp * math.sin(2 * math.pi * 2 * s + phases[1])
        height = h_mid + h_amp * math.sin(2 * math.pi * 3 * s + phases[2])
        eye = np.array([radius * math.cos(angle), radius * math.sin(angle), height])
        wobble = config.look_jitter * np.array(
            [
                math.sin(2 * math.pi * 5 * s + phases[3]),
                math.sin(2 * math.pi * 4 * s + phases[4]),
                0.5 * math.sin(2 * math.pi * 3 * s + phases[5]),
            ]
        )
        poses.append(look_at(eye, target0 + wobble))
    return poses


def frame_stamp_ns(config: SceneConfig, index: int) -> int:
    """Stamp of frame ``index``: ``start_ns + index / rate_hz``."""
    return int(config.start_ns + round(index * 1e9 / config.rate_hz))


def generate_frames(config: SceneConfig | None = None) -> tuple[Iterator[Frame], SceneLabels]:
    """Lazily rendered frames along ``camera_path(config)`` (with depth and ground-truth ids) and the labels."""
    config = SceneConfig() if config is None else config
    config.validate()
    scene = build_scene(config.seed)
    K = intrinsics(config.width, config.height, config.fov_deg)
    poses = camera_path(config)

    def frames() -> Iterator[Frame]:
        for i, pose in enumerate(poses):
            view = render_view(scene, K, pose, config.width, config.height)
            yield Frame(
                index=i,
                stamp_ns=frame_stamp_ns(config, i),
                rgb=view.rgb,
                K=K.copy(),
                pose_c2w=pose,
                depth=view.depth,
                gt_objects=view.objects,
                gt_parts=view.parts,
                frame_id=OPTICAL_FRAME_ID,
            )

    return frames(), scene.labels


# --------------------------------------------------------------------------------------------------------------------
# Ground-truth geometry queries
# --------------------------------------------------------------------------------------------------------------------


def _primitives_of(scene: Scene, gid: int) -> list[Primitive]:
    if gid in scene.labels.objects:
        return [p for p in scene.primitives if p.object_id == gid]
    if gid in scene.labels.parts:
        return [p for p in scene.primitives if p.part_id == gid]
    known = sorted(scene.labels.objects) + sorted(scene.labels.parts)
    raise ValueError(f"scene has no object or part with id {gid}; known ids: {known}")


def scene_summary(scene: Scene) -> dict[int, ObjectInfo]:
    """id -> name, parent, centre and world bounding box, for every object and part."""
    out: dict[int, ObjectInfo] = {}
    entries = [(oid, name, None) for oid, name in scene.labels.objects.items()]
    entries += [(pid, name, oid) for pid, (name, oid) in scene.labels.parts.items()]
    for gid, name, parent in sorted(entries):
        bounds = [p.world_bounds() for p in _primitives_of(scene, gid)]
        lo = np.min([b[0] for b in bounds], axis=0)
        hi = np.max([b[1] for b in bounds], axis=0)
        out[gid] = ObjectInfo(gid, name, parent, 0.5 * (lo + hi), lo, hi)
    return out


def signed_distance(scene: Scene, gid: int, points: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside; a lower bound of the true distance outside) of ``points`` [N, 3] to the
    object or part ``gid`` -> [N]."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    dist = np.full(len(points), np.inf)
    for prim in _primitives_of(scene, gid):
        dist = np.minimum(dist, prim.shape.sdf(prim.to_local(points)))
    return dist


def object_contains(scene: Scene, object_id: int, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Whether each of ``points`` [N, 3] lies inside (or within ``margin`` metres of) object or part ``object_id``
    -> [N] bool."""
    return signed_distance(scene, object_id, points) <= margin
