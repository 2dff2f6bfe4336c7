"""Shapes in local coordinates, intersected analytically (the torus by sphere tracing its exact SDF).

Each shape has ``bounds() -> (lo [3], hi [3])``, ``intersect(o [n, 3], d [n, 3] unit) -> (t [n] (inf = miss),
normal [n, 3])`` and ``sdf(p [n, 3]) -> [n]`` (negative inside).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

T_MIN = 1e-6
"""Smallest accepted ray parameter (metres): hits closer than this are the ray's own origin."""


def _nearest(candidates: list[np.ndarray], normals: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Closest valid candidate per ray: ``candidates`` k x [n] (inf/nan = invalid), ``normals`` k x [n, 3]."""
    t = np.stack(candidates, axis=1)  # [n, k]
    t = np.where(np.isfinite(t) & (t > T_MIN), t, np.inf)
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
        hit = (t_near <= t_far) & (t_near > T_MIN)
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
        t = np.where(t0 > T_MIN, t0, t1)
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
        active = np.flatnonzero(np.isfinite(t_in) & (t_out > T_MIN))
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
