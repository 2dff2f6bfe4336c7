"""Procedural textures of the scene's materials.

A material is anything with ``albedo(p_local [n, 3], n_local [n, 3]) -> [n, 3]`` float RGB in [0, 1], evaluated at
the hit points in the primitive's local coordinates (so a texture moves and turns with its object).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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


@dataclass(frozen=True)
class Plaster:
    """Painted wall: a base colour mottled by two scales of noise, with a skirting board below local ``skirting_z``."""

    paint: tuple[float, float, float]
    skirting: tuple[float, float, float]
    skirting_z: float
    seed: int

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        mottle = 0.88 + 0.08 * value_noise(p, 2.0, self.seed) + 0.04 * value_noise(p, 40.0, self.seed + 1)
        out = _rgb(self.paint)[None, :] * mottle[:, None]
        return np.where((p[:, 2] < self.skirting_z)[:, None], _rgb(self.skirting), out)


@dataclass(frozen=True)
class Keyboard:
    """Laptop base (a box of half extents ``half``): a grid of dark keys and a touchpad on the top face, metal
    elsewhere. The keys fill the half of the top face towards local +x (the hinge), the touchpad sits in front."""

    metal: tuple[float, float, float]
    keys: tuple[float, float, float]
    half: tuple[float, float, float]

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        hx, hy, _ = self.half
        out = np.broadcast_to(_rgb(self.metal), p.shape).copy()
        top = n[:, 2] > 0.5
        key_zone = top & (p[:, 0] > -0.1 * hx) & (p[:, 0] < 0.85 * hx) & (np.abs(p[:, 1]) < 0.9 * hy)
        pitch = 0.019  # a key and its gap, as on a real keyboard
        fx, fy = (p[:, 0] / pitch) % 1.0, (p[:, 1] / pitch) % 1.0
        on_key = key_zone & (fx > 0.15) & (fx < 0.85) & (fy > 0.15) & (fy < 0.85)
        pad = top & (p[:, 0] > -0.85 * hx) & (p[:, 0] < -0.3 * hx) & (np.abs(p[:, 1]) < 0.28 * hy)
        out[on_key] = _rgb(self.keys)
        out[pad] = 0.85 * _rgb(self.metal)
        return out


@dataclass(frozen=True)
class LaptopScreen:
    """Laptop lid (a box, thin along local x): on the -x face a lit display (a blue desktop with two windows) inside
    a black bezel; metal on the back with a round logo."""

    metal: tuple[float, float, float]
    half: tuple[float, float, float]

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        _, hy, hz = self.half
        y, z = p[:, 1] / hy, p[:, 2] / hz  # [-1, 1] across the lid
        out = np.broadcast_to(_rgb(self.metal), p.shape).copy()
        front = n[:, 0] < -0.5
        back = n[:, 0] > 0.5
        out[back & (np.hypot(y * hy, z * hz) < 0.02)] = (0.95, 0.95, 0.97)
        out[front] = (0.05, 0.05, 0.06)
        display = front & (np.abs(y) < 0.92) & (np.abs(z) < 0.88)
        sky = np.stack([0.15 + 0.1 * z, 0.35 + 0.15 * z, 0.75 + 0.1 * z], axis=1)
        out[display] = sky[display]
        window1 = display & (y > -0.75) & (y < -0.05) & (z > -0.3) & (z < 0.6)
        window2 = display & (y > 0.15) & (y < 0.8) & (z > -0.7) & (z < 0.1)
        out[window1] = (0.95, 0.95, 0.93)
        out[window2] = (0.98, 0.8, 0.35)
        return out


@dataclass(frozen=True)
class CubeFaces:
    """Colour-puzzle cube of half side ``half``: one colour per face (by the box normal) in a 3 x 3 grid of black
    lines."""

    half: float

    FACE_COLORS = {
        (0, 1): (0.85, 0.1, 0.1),
        (0, -1): (1.0, 0.5, 0.05),
        (1, 1): (0.1, 0.3, 0.85),
        (1, -1): (0.1, 0.65, 0.2),
        (2, 1): (0.96, 0.96, 0.96),
        (2, -1): (0.98, 0.88, 0.1),
    }

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        axis = np.argmax(np.abs(n), axis=1)
        sign = np.sign(n[np.arange(len(n)), axis]).astype(np.int64)
        out = np.zeros_like(p)
        for (a, s), color in self.FACE_COLORS.items():
            out[(axis == a) & (sign == s)] = color
        cell = ((p + self.half) / (2 * self.half / 3)) % 1.0  # position within a sticker, per coordinate
        line = np.zeros(len(p), dtype=bool)
        for a in range(3):
            in_face = axis != a  # only the two coordinates that run across the face draw lines
            line |= in_face & ((cell[:, a] < 0.1) | (cell[:, a] > 0.9))
        return np.where(line[:, None], 0.05, out)


@dataclass(frozen=True)
class ClockFace:
    """Alarm clock (a z-axis cylinder of radius ``radius``): a white dial with twelve hour marks and two hands on
    the +z cap, the case colour elsewhere."""

    case: tuple[float, float, float]
    radius: float
    hour: float
    """Angle of the hour hand (radians from local +y)."""

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        out = np.broadcast_to(_rgb(self.case), p.shape).copy()
        face = n[:, 2] > 0.5
        r = np.hypot(p[:, 0], p[:, 1]) / self.radius
        dial = face & (r < 0.82)
        out[dial] = (0.97, 0.97, 0.95)
        angle = np.arctan2(p[:, 0], p[:, 1])
        mark = dial & (r > 0.65) & (np.abs(((angle / (2 * math.pi / 12)) + 0.5) % 1.0 - 0.5) < 0.1)
        hands = np.zeros(len(p), dtype=bool)
        for hand_angle, length in ((self.hour, 0.45), (self.hour * 12.0, 0.65)):  # hour and minute hands
            along = p[:, 1] * math.cos(hand_angle) + p[:, 0] * math.sin(hand_angle)
            across = p[:, 0] * math.cos(hand_angle) - p[:, 1] * math.sin(hand_angle)
            hands |= (
                (np.abs(across) < 0.05 * self.radius) & (along > -0.05 * self.radius) & (along < length * self.radius)
            )
        hands &= dial
        out[mark | hands] = (0.08, 0.08, 0.08)
        return out


@dataclass(frozen=True)
class PotSoil:
    """Flower pot (a cone frustum whose top cap is at local ``top_z``): dark soil on the top cap, terracotta with a
    darker rim band on the sides."""

    clay: tuple[float, float, float]
    rim_z: float
    top_z: float
    seed: int

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        out = _rgb(self.clay)[None, :] * (0.9 + 0.1 * value_noise(p, 80.0, self.seed))[:, None]
        out = np.where((p[:, 2] > self.rim_z)[:, None], 0.8 * out, out)
        soil = (n[:, 2] > 0.5) & (p[:, 2] > self.top_z - 1e-4)
        dirt = (0.25 + 0.1 * value_noise(p, 150.0, self.seed + 1))[:, None] * np.array([1.0, 0.75, 0.5])
        return np.where(soil[:, None], dirt, out)


@dataclass(frozen=True)
class Lampshade:
    """Fabric lampshade (a cone frustum) whose open underside (the -z cap) glows warm white from the bulb."""

    fabric: tuple[float, float, float]
    glow: tuple[float, float, float]
    seed: int

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        weave = 0.92 + 0.08 * value_noise(p, 400.0, self.seed)
        out = _rgb(self.fabric)[None, :] * weave[:, None]
        return np.where((n[:, 2] < -0.5)[:, None], _rgb(self.glow), out)


@dataclass(frozen=True)
class BananaSkin:
    """Banana (an arc of a torus in the local xy-plane): yellow with soft noise, turning brown at the two tips
    (beyond ``tip_angle`` radians from local +x) and on the cut faces."""

    yellow: tuple[float, float, float]
    tip_angle: float
    seed: int

    def albedo(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        out = _rgb(self.yellow)[None, :] * (0.88 + 0.12 * value_noise(p, 60.0, self.seed))[:, None]
        tip = np.abs(np.arctan2(p[:, 1], p[:, 0])) > self.tip_angle
        return np.where(tip[:, None], np.array([0.35, 0.25, 0.1]), out)
