"""The explore layout's second table: a grey desk with seven objects that the demo table does not have (laptop,
potted plant, teddy bear, table lamp, colour-puzzle cube, banana, alarm clock).

The desk is meant to be seen from its local -x side (the laptop's screen, the bear's face and the clock's dial face
-x); the seed jitters positions by <= 2 cm, yaw and shades.
"""

from __future__ import annotations

import math

import numpy as np

from opennerf_core.scene.model import TABLE_TOP_Z, SceneBuilder, rot_z, tint
from opennerf_core.scene.shapes import Box, Cone, Cylinder, Sphere, Torus
from opennerf_core.scene.textures import (
    BananaSkin,
    ClockFace,
    CubeFaces,
    Keyboard,
    Lampshade,
    LaptopScreen,
    PotSoil,
    Solid,
    Speckles,
)

DESK_HALF = (0.55, 0.35)
"""Half extents (x, y) of the desk top (metres)."""

DESK_ALIASES = {
    "desk": ("office desk", "a grey desk with metal legs"),
    "desk leg": ("leg of the desk", "a grey metal desk support"),
    "laptop": ("notebook computer", "an open portable computer"),
    "screen": ("laptop display", "the lit screen of the computer"),
    "potted plant": ("houseplant", "a green plant in a clay pot"),
    "leaves": ("foliage", "the green leaves of the plant"),
    "teddy bear": ("stuffed bear", "a brown plush toy"),
    "table lamp": ("desk lamp", "a small lamp with a fabric shade"),
    "lampshade": ("lamp shade", "the cream cone over the bulb"),
    "rubik's cube": ("puzzle cube", "a colourful cube puzzle toy"),
    "banana": ("yellow banana", "a curved yellow fruit"),
    "alarm clock": ("clock", "a round red clock with a white dial"),
}
"""Name -> (a second name, a short description) of the desk and its objects and parts, for paraphrase queries;
the simulated backend never sees them."""

DESK_OBJECTS = ("laptop", "potted plant", "teddy bear", "table lamp", "rubik's cube", "banana", "alarm clock")
"""The desk's objects, in the order of their ids."""
SECOND_TABLE = frozenset(DESK_OBJECTS) | {"desk"}
"""The explore layout's second table: the desk and the objects on it (benches score them apart from the first's)."""

_SLOTS = {
    "laptop": (0.05, -0.12),
    "potted plant": (0.40, -0.24),
    "teddy bear": (0.08, 0.22),
    "table lamp": (0.38, 0.20),
    "rubik's cube": (-0.32, 0.20),
    "banana": (-0.32, -0.17),
    "alarm clock": (-0.17, 0.06),
}
"""Nominal (x, y) on the desk of each object, relative to the desk centre."""

_FACING = {"laptop": 0.25, "teddy bear": 0.4, "alarm clock": 0.35}
"""Largest seeded yaw (radians) of the objects that face the -x side; the others turn freely."""

_JITTER = 0.02
"""Largest seeded shift (metres) of an object from its slot along x and y."""

_AXIS_Z_TO_MINUS_X = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
"""Rotation taking local z to -x (the clock's dial faces -x)."""


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def add_desk(b: SceneBuilder, seed: int, centre_xy: tuple[float, float]) -> int:
    """The desk (a laminate top and four metal legs, the legs as parts) centred at ``centre_xy``; returns its id."""
    cx, cy = centre_xy
    hx, hy = DESK_HALF
    top_half = 0.02
    oid = b.new_object("desk")
    laminate = Speckles((0.72, 0.72, 0.7), ((0.55, 0.55, 0.56), (0.85, 0.85, 0.83)), 0.01, 0.25, seed + 21, 0.12)
    b.add(Box((hx, hy, top_half)), np.eye(3), (cx, cy, TABLE_TOP_Z - top_half), oid, laminate)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.add(
                Cylinder(0.025, 0.0, TABLE_TOP_Z - 2 * top_half),
                np.eye(3),
                (cx + sx * (hx - 0.06), cy + sy * (hy - 0.06), 0.0),
                oid,
                Solid((0.3, 0.3, 0.33)),
                b.new_part("desk leg", oid),
            )
    return oid


def add_desk_objects(
    b: SceneBuilder, rng: np.random.Generator, seed: int, centre_xy: tuple[float, float]
) -> dict[str, int]:
    """The seven objects on the desk centred at ``centre_xy``; returns name -> id in ``b``."""
    ids = {name: b.new_object(name) for name in DESK_OBJECTS}
    cx, cy = centre_xy

    def place(name: str) -> tuple[np.ndarray, np.ndarray]:
        x, y = _SLOTS[name]
        x += rng.uniform(-_JITTER, _JITTER)
        y += rng.uniform(-_JITTER, _JITTER)
        limit = _FACING.get(name, math.pi)
        return rot_z(rng.uniform(-limit, limit)), np.array([cx + x, cy + y, TABLE_TOP_Z])

    def local(R, t, offset, R_local=None) -> tuple[np.ndarray, np.ndarray]:
        R_out = R if R_local is None else R @ R_local
        return R_out, t + R @ np.asarray(offset, float)

    # Laptop: a base with keys and a touchpad, the lid (part "screen") hinged at the +x edge, leaning back 15 deg.
    oid = ids["laptop"]
    R, t = place("laptop")
    metal = tint(rng, (0.75, 0.76, 0.78), 0.04)
    base = (0.11, 0.16, 0.009)
    b.add(Box(base), *local(R, t, (0.0, 0.0, base[2])), oid, Keyboard(metal, (0.12, 0.12, 0.13), base))
    lid = (0.005, 0.16, 0.105)
    tilt = _rot_y(math.radians(15.0))
    hinge = np.array([base[0] - lid[0], 0.0, 2 * base[2]])
    b.add(
        Box(lid),
        *local(R, t, hinge + tilt @ np.array([0.0, 0.0, lid[2]]), tilt),
        oid,
        LaptopScreen(metal, lid),
        b.new_part("screen", oid),
    )

    # Potted plant: a terracotta pot with soil, three leafy balls (part "leaves").
    oid = ids["potted plant"]
    R, t = place("potted plant")
    b.add(Cone(0.055, 0.075, 0.0, 0.13), R, t, oid, PotSoil(tint(rng, (0.75, 0.38, 0.22)), 0.11, 0.13, seed + 23))
    leaves = b.new_part("leaves", oid)
    leafy = Speckles(tint(rng, (0.22, 0.55, 0.2)), ((0.1, 0.35, 0.1), (0.45, 0.75, 0.3)), 0.012, 0.6, seed + 25, 0.3)
    for radius, offset in ((0.085, (0.0, 0.0, 0.215)), (0.06, (0.05, 0.03, 0.27)), (0.055, (-0.05, -0.03, 0.26))):
        b.add(Sphere(radius), *local(R, t, offset), oid, leafy, leaves)

    # Teddy bear: body, head, ears, snout, eyes, arms and legs of spheres in brown fur; it faces -x.
    oid = ids["teddy bear"]
    R, t = place("teddy bear")
    fur = Speckles(tint(rng, (0.55, 0.35, 0.18)), ((0.4, 0.24, 0.12),), 0.006, 0.35, seed + 27, 0.3)
    muzzle = Solid((0.85, 0.7, 0.5))
    spheres = [
        (0.07, (0.0, 0.0, 0.07), fur),
        (0.05, (0.0, 0.0, 0.17), fur),
        (0.02, (0.0, 0.038, 0.205), fur),
        (0.02, (0.0, -0.038, 0.205), fur),
        (0.022, (-0.045, 0.0, 0.16), muzzle),
        (0.008, (-0.04, 0.02, 0.185), Solid((0.05, 0.05, 0.05))),
        (0.008, (-0.04, -0.02, 0.185), Solid((0.05, 0.05, 0.05))),
        (0.026, (-0.02, 0.07, 0.1), fur),
        (0.026, (-0.02, -0.07, 0.1), fur),
        (0.03, (-0.05, 0.045, 0.03), fur),
        (0.03, (-0.05, -0.045, 0.03), fur),
    ]
    for radius, offset, material in spheres:
        b.add(Sphere(radius), *local(R, t, offset), oid, material)

    # Table lamp: a black base, a metal pole and a cream cone shade (part "lampshade") glowing underneath.
    oid = ids["table lamp"]
    R, t = place("table lamp")
    b.add(Cylinder(0.065, 0.0, 0.02), R, t, oid, Solid((0.08, 0.08, 0.09)))
    b.add(Cylinder(0.008, 0.02, 0.24), R, t, oid, Solid((0.7, 0.7, 0.72)))
    shade = Lampshade(tint(rng, (0.93, 0.88, 0.72), 0.04), (1.0, 0.96, 0.75), seed + 29)
    b.add(Cone(0.1, 0.045, 0.22, 0.34), R, t, oid, shade, b.new_part("lampshade", oid))

    # Colour-puzzle cube.
    oid = ids["rubik's cube"]
    R, t = place("rubik's cube")
    b.add(Box((0.03, 0.03, 0.03)), *local(R, t, (0.0, 0.0, 0.03)), oid, CubeFaces(0.03))

    # Banana: a 130 deg arc of a torus lying on the desk, its middle on the slot.
    oid = ids["banana"]
    R, t = place("banana")
    arc = Torus(0.075, 0.017, clip_x=0.03)
    b.add(arc, *local(R, t, (-0.06, 0.0, 0.017)), oid, BananaSkin(tint(rng, (0.95, 0.83, 0.25), 0.04), 1.0, seed + 31))

    # Alarm clock: a red drum lying with its dial towards -x, two bells on top.
    oid = ids["alarm clock"]
    R, t = place("alarm clock")
    case = tint(rng, (0.8, 0.12, 0.12))
    body_R, body_t = local(R, t, (0.0, 0.0, 0.062), _AXIS_Z_TO_MINUS_X)
    b.add(Cylinder(0.05, -0.02, 0.02), body_R, body_t, oid, ClockFace(case, 0.05, rng.uniform(0.0, 2 * math.pi)))
    for sy in (-1, 1):
        b.add(Sphere(0.018), *local(R, t, (0.0, sy * 0.03, 0.11)), oid, Solid((0.8, 0.8, 0.82)))
        b.add(Sphere(0.008), *local(R, t, (0.0, sy * 0.03, 0.006)), oid, Solid((0.15, 0.15, 0.15)))
    return ids
