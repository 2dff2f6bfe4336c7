"""The explore layout: a room (floor, walls, ceiling) with the demo's table and, 4.5 m further along x, a desk with
other objects; the camera arcs in front of the table (on the side away from the desk, so the desk stays out of
view), walks over to the desk, turning towards it only after half of the bag, and arcs in front of the desk.

``repeat`` > 1 strings copies of the table and desk along a corridor (one copy every 9 m of x) and walks through
all of them: after each desk the camera walks on to the next copy's table, passing it to arc on its far side.
Copy 0 is the single layout's scene (same ids, same objects); later copies are seeded by (seed, copy).
"""

from __future__ import annotations

import math

import numpy as np

from opennerf_core.scene.camera import look_at
from opennerf_core.scene.config import SceneConfig
from opennerf_core.scene.desk import DESK_ALIASES, add_desk, add_desk_objects
from opennerf_core.scene.model import TABLE_TOP_Z, Scene, SceneBuilder
from opennerf_core.scene.shapes import Box
from opennerf_core.scene.table import TABLE_ALIASES, add_floor, add_table, add_table_objects
from opennerf_core.scene.textures import Plaster

TABLE_TO_DESK = 4.5
"""Distance (metres, along x) from the table's centre to the desk's."""
COPY_SPACING = 9.0
"""Distance (metres, along x) between the tables of consecutive copies."""
ROOM_HALF_WIDTH = 2.2
"""Half of the room's inside width (metres, along y)."""
ROOM_HEIGHT = 2.6
"""Height of the ceiling (metres)."""
ROOM_END_MARGIN = 2.0
"""Free floor (metres, along x) behind the first table and beyond the last desk."""
ARC_HALF_DEG = 80.0
"""Each arc covers +-this angle around the table's side that faces the camera's approach."""

SEGMENT_WEIGHTS = {"arc_table": 0.45, "walk_to_desk": 0.25, "arc_desk": 0.3, "walk_on": 0.25}
"""Share of the frames per segment of one copy (``walk_on`` only between copies): the table's arc ends before
the middle of a single-copy bag, and the camera turns towards the desk only after 30% of the walk."""

ROOM_ALIASES = {
    "wall": ("room wall", "the painted wall with a skirting board"),
    "ceiling": ("room ceiling", "the white ceiling overhead"),
}
"""Name -> (a second name, a short description) of the room's surfaces."""


def copy_centres(repeat: int) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """(table centre, desk centre) in world (x, y) for each copy."""
    return [((k * COPY_SPACING, 0.0), (k * COPY_SPACING + TABLE_TO_DESK, 0.0)) for k in range(repeat)]


def _add_room(b: SceneBuilder, seed: int, x0: float, x1: float) -> None:
    """Walls around x in [x0, x1], |y| <= ROOM_HALF_WIDTH, and the ceiling; the floor is added with the first table."""
    wall = b.new_object("wall")
    half_h = 0.5 * ROOM_HEIGHT
    paint = Plaster((0.86, 0.84, 0.78), (0.35, 0.3, 0.26), -half_h + 0.1, seed + 41)
    xc, half_x = 0.5 * (x0 + x1), 0.5 * (x1 - x0)
    thick = 0.05
    for sy in (-1, 1):
        b.add(
            Box((half_x + 2 * thick, thick, half_h)),
            np.eye(3),
            (xc, sy * (ROOM_HALF_WIDTH + thick), half_h),
            wall,
            paint,
        )
    for x in (x0 - thick, x1 + thick):
        b.add(Box((thick, ROOM_HALF_WIDTH, half_h)), np.eye(3), (x, 0.0, half_h), wall, paint)
    ceiling = b.new_object("ceiling")
    plain = Plaster((0.93, 0.93, 0.92), (0.93, 0.93, 0.92), -1.0, seed + 43)
    b.add(
        Box((half_x + 2 * thick, ROOM_HALF_WIDTH + 2 * thick, thick)),
        np.eye(3),
        (xc, 0.0, ROOM_HEIGHT + thick),
        ceiling,
        plain,
    )


def build_explore_scene(seed: int = 0, repeat: int = 1) -> Scene:
    """The explore room with ``repeat`` copies of the table (the demo's, ids 1 and 3-11 in copy 0; the floor is 2)
    and the desk; same seed, same scene."""
    if repeat < 1:
        raise ValueError(f"build_explore_scene: repeat must be >= 1, got {repeat}")
    objects_per_copy = 1 + 9 + 1 + 7
    part_base = 100 if 3 + repeat * objects_per_copy < 100 else 1000
    if 3 + repeat * objects_per_copy >= part_base:
        raise ValueError(f"build_explore_scene: repeat must be <= 55, got {repeat}")
    b = SceneBuilder({**TABLE_ALIASES, **DESK_ALIASES, **ROOM_ALIASES}, part_base=part_base)
    centres = copy_centres(repeat)
    x0 = centres[0][0][0] - ROOM_END_MARGIN
    x1 = centres[-1][1][0] + ROOM_END_MARGIN
    for k, (table_xy, desk_xy) in enumerate(centres):
        rng = np.random.default_rng(seed if k == 0 else [seed, k])
        add_table(b, seed + 100 * k, table_xy)
        if k == 0:
            add_floor(b, (0.5 * (x0 + x1), 0.0), (0.5 * (x1 - x0), ROOM_HALF_WIDTH))
        add_table_objects(b, rng, seed + 100 * k, table_xy)
        add_desk(b, seed + 100 * k, desk_xy)
        add_desk_objects(b, rng, seed + 100 * k, desk_xy)
        if k == 0:
            _add_room(b, seed, x0, x1)
    return b.build(seed)


def _smooth(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def _keyed(keys: list[tuple[float, float]], s: float) -> float:
    """Value at ``s`` of a curve through (position, value) ``keys``, eased (zero slope) at every key."""
    for (s0, v0), (s1, v1) in zip(keys, keys[1:]):
        if s <= s1:
            return v0 + (v1 - v0) * _smooth((s - s0) / (s1 - s0))
    return keys[-1][1]


class _Arc:
    """An arc of the camera around ``centre`` from angle ``theta0`` to ``theta1`` (radians), radius and height
    oscillating within the config's bounds, looking at the table top's centre with a slow wobble."""

    def __init__(self, config: SceneConfig, centre: tuple[float, float], theta0: float, theta1: float, rng) -> None:
        self.config, self.centre, self.theta = config, np.array([*centre, TABLE_TOP_Z]), (theta0, theta1)
        self.phases = rng.uniform(0.0, 2 * math.pi, size=5)

    def eye_target(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        c, ph = self.config, self.phases
        theta = self.theta[0] + (self.theta[1] - self.theta[0]) * s
        radius = 0.5 * (c.radius_min + c.radius_max) + 0.5 * (c.radius_max - c.radius_min) * math.sin(
            2 * math.pi * s + ph[0]
        )
        height = 0.5 * (c.height_min + c.height_max) + 0.5 * (c.height_max - c.height_min) * math.sin(
            3 * math.pi * s + ph[1]
        )
        eye = self.centre + np.array([radius * math.cos(theta), radius * math.sin(theta), height - TABLE_TOP_Z])
        wobble = c.look_jitter * np.array(
            [
                math.sin(2 * math.pi * 3 * s + ph[2]),
                math.sin(2 * math.pi * 2 * s + ph[3]),
                0.5 * math.sin(2 * math.pi * 2 * s + ph[4]),
            ]
        )
        return eye, self.centre + wobble


def _yaw_pitch(v: np.ndarray) -> tuple[float, float]:
    return math.atan2(v[1], v[0]), math.atan2(v[2], math.hypot(v[0], v[1]))


class _Walk:
    """A walk from the end of one arc to the start of the next: the eye eases along the straight line, the gaze
    keeps the first table for the walk's first 30%, turns to the walking direction and then to the next table."""

    def __init__(self, start: tuple[np.ndarray, np.ndarray], end: tuple[np.ndarray, np.ndarray]) -> None:
        (self.eye0, target0), (self.eye1, target1) = start, end
        yaw0, pitch0 = _yaw_pitch(target0 - self.eye0)
        yaw1, pitch1 = _yaw_pitch(target1 - self.eye1)
        heading = math.atan2(*(self.eye1 - self.eye0)[1::-1])
        yaws = np.unwrap([yaw0, heading, yaw1])
        self.yaw_keys = [(0.0, yaws[0]), (0.3, yaws[0]), (0.62, yaws[1]), (1.0, yaws[2])]
        self.pitch_keys = [(0.0, pitch0), (0.3, pitch0), (0.62, math.radians(-12.0)), (1.0, pitch1)]

    def eye_target(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        eye = self.eye0 + _smooth(s) * (self.eye1 - self.eye0)
        yaw, pitch = _keyed(self.yaw_keys, s), _keyed(self.pitch_keys, s)
        gaze = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
        return eye, eye + gaze


def explore_segments(config: SceneConfig) -> list[tuple[str, float, object]]:
    """(segment kind, weight, segment) along the whole path, in walking order."""
    rng = np.random.default_rng(20_000 + config.seed)
    half = math.radians(ARC_HALF_DEG)
    segments: list[tuple[str, float, object]] = []
    for table_xy, desk_xy in copy_centres(config.repeat):
        arc_table = _Arc(config, table_xy, half, -half, rng)  # on the table's +x side, the desk behind the camera
        arc_desk = _Arc(config, desk_xy, -math.pi + half, -math.pi - half, rng)  # on the desk's -x side
        if segments:
            segments.append(
                (
                    "walk_on",
                    SEGMENT_WEIGHTS["walk_on"],
                    _Walk(segments[-1][2].eye_target(1.0), arc_table.eye_target(0.0)),
                )
            )
        segments.append(("arc_table", SEGMENT_WEIGHTS["arc_table"], arc_table))
        segments.append(
            (
                "walk_to_desk",
                SEGMENT_WEIGHTS["walk_to_desk"],
                _Walk(arc_table.eye_target(1.0), arc_desk.eye_target(0.0)),
            )
        )
        segments.append(("arc_desk", SEGMENT_WEIGHTS["arc_desk"], arc_desk))
    return segments


def explore_path(config: SceneConfig) -> list[np.ndarray]:
    """Optical-frame-to-world poses [4, 4] for ``config.num_frames`` frames spread evenly (in segment weight) over
    the explore path, from the first arc's start to the last arc's end."""
    config.validate()
    segments = explore_segments(config)
    total = sum(w for _, w, _ in segments)
    starts = np.cumsum([0.0] + [w for _, w, _ in segments])
    poses = []
    for i in range(config.num_frames):
        t = total * i / max(config.num_frames - 1, 1)
        k = min(int(np.searchsorted(starts, t, side="right")) - 1, len(segments) - 1)
        _, weight, segment = segments[k]
        poses.append(look_at(*segment.eye_target(min((t - starts[k]) / weight, 1.0))))
    return poses
