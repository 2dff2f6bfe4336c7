"""The demo's table: a wooden table with nine everyday objects (mug, toy car, bowl, soccer ball, book, traffic
cone, water bottle, donut, apple), placed at seeded jittered slots; and the demo scene (that table on a floor)."""

from __future__ import annotations

import math

import numpy as np

from opennerf_core.scene.model import (
    AXIS_Z_TO_MINUS_Y,
    AXIS_Z_TO_Y,
    TABLE_TOP_Z,
    Scene,
    SceneBuilder,
    rot_z,
    tint,
)
from opennerf_core.scene.shapes import Bowl, Box, Cone, Cup, Cylinder, Sphere, Torus
from opennerf_core.scene.textures import (
    Bands,
    BookCover,
    Checker,
    Icing,
    InsideOutside,
    Solid,
    Speckles,
    SphereChecker,
    WheelTexture,
    Wood,
)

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
"""Object id -> name in the demo scene (ids are fixed; the seed only moves, turns and tints the objects)."""

TABLE_ALIASES = {
    "table": ("wooden table", "a brown wooden table with four legs"),
    "floor": ("tiled floor", "the grey checkered ground"),
    "mug": ("coffee cup", "a white striped cup with a red handle"),
    "toy car": ("little red car", "a small red toy vehicle with black wheels"),
    "bowl": ("blue bowl", "a blue ceramic dish for soup"),
    "soccer ball": ("football", "a black and white ball"),
    "book": ("green book", "a closed hardcover book"),
    "traffic cone": ("orange cone", "a striped orange road cone"),
    "water bottle": ("drinking bottle", "a blue plastic bottle with a cap"),
    "donut": ("doughnut", "a pink iced pastry with sprinkles"),
    "apple": ("red apple", "a round red fruit"),
    "table leg": ("leg of the table", "a wooden table support"),
    "handle": ("mug handle", "the loop on the side of the cup"),
    "wheel": ("tyre", "a black wheel of the toy car"),
    "bottle cap": ("bottle lid", "the blue lid on top of the bottle"),
    "stem": ("apple stalk", "the small brown stalk on top of the apple"),
}
"""Name -> (a second name, a short description) of every object and part of the table, for paraphrase queries;
the simulated backend never sees them."""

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
"""Nominal (x, y) on the table (relative to its centre) of each object, by its demo id; far enough apart that the
seeded jitter never makes them touch."""

_JITTER = 0.02
"""Largest seeded shift (metres) of an object from its slot along x and y."""


def add_table(b: SceneBuilder, seed: int, centre_xy: tuple[float, float] = (0.0, 0.0)) -> int:
    """The wooden table (top and four legs, the legs as parts) centred at ``centre_xy``; returns its id."""
    eye = np.eye(3)
    cx, cy = centre_xy
    top_half = 0.02
    oid = b.new_object("table")
    b.add(
        Box((0.6, 0.4, top_half)),
        eye,
        (cx, cy, TABLE_TOP_Z - top_half),
        oid,
        Wood((0.76, 0.56, 0.36), (0.52, 0.33, 0.18), 0.035, seed),
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.add(
                Cylinder(0.03, 0.0, TABLE_TOP_Z - 2 * top_half),
                eye,
                (cx + sx * 0.53, cy + sy * 0.33, 0.0),
                oid,
                Wood((0.6, 0.42, 0.26), (0.42, 0.27, 0.15), 0.02, seed + 3),
                b.new_part("table leg", oid),
            )
    return oid


def add_floor(b: SceneBuilder, centre_xy: tuple[float, float], half_xy: tuple[float, float]) -> int:
    """Grey/beige 0.5 m tiles, top at z = 0, covering ``centre_xy`` +- ``half_xy``; returns its id."""
    oid = b.new_object("floor")
    cx, cy = centre_xy
    b.add(
        Box((half_xy[0], half_xy[1], 0.01)),
        np.eye(3),
        (cx, cy, -0.01),
        oid,
        Checker((0.62, 0.6, 0.56), (0.42, 0.41, 0.4), 0.5),
    )
    return oid


def add_table_objects(
    b: SceneBuilder, rng: np.random.Generator, seed: int, centre_xy: tuple[float, float] = (0.0, 0.0)
) -> dict[int, int]:
    """The nine objects on the table centred at ``centre_xy``; returns demo id -> id in ``b``."""
    o = {demo_id: b.new_object(OBJECT_NAMES[demo_id]) for demo_id in sorted(_SLOTS)}
    eye = np.eye(3)
    cx, cy = centre_xy

    def place(demo_id: int) -> tuple[np.ndarray, np.ndarray]:
        x, y = _SLOTS[demo_id]
        x += rng.uniform(-_JITTER, _JITTER)
        y += rng.uniform(-_JITTER, _JITTER)
        return rot_z(rng.uniform(0.0, 2 * math.pi)), np.array([cx + x, cy + y, TABLE_TOP_Z])

    def local(R: np.ndarray, t: np.ndarray, offset, R_local=eye) -> tuple[np.ndarray, np.ndarray]:
        return R @ R_local, t + R @ np.asarray(offset, float)

    # Mug (3): striped cup with a handle (part).
    R, t = place(3)
    ro = 0.045
    b.add(
        Cup(ro, ro - 0.005, 0.10, 0.008),
        R,
        t,
        o[3],
        Bands(tint(rng, (0.93, 0.93, 0.9)), tint(rng, (0.8, 0.15, 0.15)), ((0.02, 0.035), (0.05, 0.065), (0.08, 0.1))),
    )
    b.add(
        Torus(0.03, 0.008, clip_x=0.0),
        *local(R, t, (ro - 0.003, 0.0, 0.055), AXIS_Z_TO_MINUS_Y),
        o[3],
        Solid(tint(rng, (0.8, 0.15, 0.15))),
        b.new_part("handle", o[3]),
    )

    # Toy car (4): red body, blue cabin, four wheels (parts).
    R, t = place(4)
    b.add(Box((0.1, 0.05, 0.025)), *local(R, t, (0.0, 0.0, 0.045)), o[4], Solid(tint(rng, (0.85, 0.12, 0.1))))
    b.add(
        Box((0.05, 0.044, 0.02)),
        *local(R, t, (-0.01, 0.0, 0.09)),
        o[4],
        Bands((0.25, 0.45, 0.75), (0.85, 0.12, 0.1), ((-0.06, -0.045), (0.025, 0.04)), axis=0),
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.add(
                Cylinder(0.028, -0.01, 0.01),
                *local(R, t, (sx * 0.065, sy * 0.06, 0.028), AXIS_Z_TO_Y),
                o[4],
                WheelTexture((0.08, 0.08, 0.08), (0.7, 0.7, 0.72), 0.014),
                b.new_part("wheel", o[4]),
            )

    # Bowl (5): spherical shell, cream inside, glazed blue outside with a white band.
    R, t = place(5)
    bowl = Bowl(0.09, 0.082, 0.03, -0.085)
    b.add(
        bowl,
        *local(R, t, (0.0, 0.0, -bowl.z_base)),
        o[5],
        InsideOutside(
            Solid((0.95, 0.92, 0.84)), Bands(tint(rng, (0.2, 0.35, 0.7)), (0.95, 0.95, 0.95), ((0.0, 0.012),)), 0.086
        ),
    )

    # Soccer ball (6).
    R, t = place(6)
    b.add(Sphere(0.11), *local(R, t, (0.0, 0.0, 0.11)), o[6], SphereChecker((0.95, 0.95, 0.95), (0.1, 0.1, 0.1), 6, 10))

    # Book (7).
    R, t = place(7)
    half = (0.11, 0.075, 0.02)
    b.add(
        Box(half),
        *local(R, t, (0.0, 0.0, half[2])),
        o[7],
        BookCover(tint(rng, (0.15, 0.45, 0.25)), (0.95, 0.85, 0.3), (0.95, 0.93, 0.85), half),
    )

    # Traffic cone (8): orange with white bands on a square base.
    R, t = place(8)
    b.add(Box((0.07, 0.07, 0.008)), *local(R, t, (0.0, 0.0, 0.008)), o[8], Solid((0.95, 0.42, 0.05)))
    b.add(
        Cone(0.055, 0.012, 0.016, 0.30),
        R,
        t,
        o[8],
        Bands((0.97, 0.45, 0.06), (0.97, 0.97, 0.97), ((0.11, 0.15), (0.2, 0.235))),
    )

    # Water bottle (9): translucent-looking blue body, white label, shoulder, cap (part).
    R, t = place(9)
    b.add(
        Cylinder(0.035, 0.0, 0.19), R, t, o[9], Bands(tint(rng, (0.45, 0.7, 0.9)), (0.96, 0.96, 0.96), ((0.07, 0.13),))
    )
    b.add(Cone(0.035, 0.015, 0.19, 0.22), R, t, o[9], Solid((0.5, 0.74, 0.92)))
    b.add(Cylinder(0.017, 0.22, 0.25), R, t, o[9], Solid(tint(rng, (0.1, 0.3, 0.85))), b.new_part("bottle cap", o[9]))

    # Donut (10): dough with pink icing and sprinkles on top.
    R, t = place(10)
    sprinkles = Speckles(
        tint(rng, (0.95, 0.55, 0.7)),
        ((1.0, 1.0, 1.0), (0.2, 0.6, 0.95), (0.98, 0.85, 0.2)),
        0.008,
        0.45,
        seed + 5,
        shade=0.1,
    )
    b.add(Torus(0.055, 0.025), *local(R, t, (0.0, 0.0, 0.025)), o[10], Icing((0.82, 0.6, 0.34), sprinkles, 0.004, seed))

    # Apple (11): speckled red sphere with a stem (part).
    R, t = place(11)
    b.add(
        Sphere(0.045),
        *local(R, t, (0.0, 0.0, 0.045)),
        o[11],
        Speckles(tint(rng, (0.78, 0.1, 0.1)), ((0.95, 0.8, 0.4),), 0.006, 0.25, seed + 9),
    )
    b.add(
        Cylinder(0.006, 0.04, 0.07),
        *local(R, t, (0.0, 0.0, 0.045)),
        o[11],
        Solid((0.35, 0.22, 0.1)),
        b.new_part("stem", o[11]),
    )
    return o


def build_scene(seed: int = 0) -> Scene:
    """The demo scene for ``seed``: the table on a 6 m floor; same seed, same scene (positions jitter by <= 2 cm,
    yaw and shades vary)."""
    rng = np.random.default_rng(seed)
    b = SceneBuilder(TABLE_ALIASES)
    add_table(b, seed)
    add_floor(b, (0.0, 0.0), (3.0, 3.0))
    add_table_objects(b, rng, seed)
    return b.build(seed)
