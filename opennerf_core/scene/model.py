"""The scene model: primitives placed in the world with their ids, the scene that holds them with its labels and
light, a builder that numbers objects and parts, and the exact ground-truth geometry queries.

Conventions (those of :mod:`opennerf_core.types`):
- world: z up, metres; the floor is z = 0, table tops are at ``TABLE_TOP_Z``;
- object ids are below ``Scene.part_base`` (100 unless a scene has more objects), part ids are above it; a part's
  pixels also carry its object's id in the object image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from opennerf_core.scene.shapes import Shape
from opennerf_core.types import SceneLabels

TABLE_TOP_Z = 0.76
"""Height of the table tops above the floor (metres)."""

OPTICAL_FRAME_ID = "camera_optical_frame"
"""frame_id given to the rendered frames."""


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` scaled to length 1."""
    return v / np.linalg.norm(v)


def rot_z(yaw: float) -> np.ndarray:
    """[3, 3] rotation by ``yaw`` radians about world z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tint(rng: np.random.Generator, color: tuple[float, float, float], amount: float = 0.06) -> tuple:
    """``color`` with each channel shifted by a seeded amount in [-amount, amount] (clipped to [0, 1])."""
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.0, 1.0)) for c in color)


AXIS_Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation taking local z to y (wheels: a z-axis cylinder becomes an axle along the car's y)."""
AXIS_Z_TO_MINUS_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Rotation taking local z to -y and local y to z (the handle's ring lies in the mug's xz-plane)."""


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
    """Object or part id."""
    name: str
    """Its label."""
    parent_id: int | None
    """Object id a part belongs to; None for objects."""
    centre: np.ndarray
    """[3] centre of ``bbox_min``..``bbox_max``."""
    bbox_min: np.ndarray
    """[3] corner of a (slightly conservative) axis-aligned bounding box."""
    bbox_max: np.ndarray
    """[3] opposite corner."""


@dataclass(frozen=True)
class Primitive:
    """A shape placed in the world (``local -> world``: ``x_w = R @ x_l + t``) with its ids and material."""

    shape: Shape
    R: np.ndarray
    """[3, 3] rotation local -> world."""
    t: np.ndarray
    """[3] position of the local origin in world."""
    object_id: int
    """Id of the object this piece belongs to (the object image's value)."""
    part_id: int
    """Id of the part it makes up, 0 when it is no part."""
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
    """Seed the layout was built from."""
    primitives: list[Primitive]
    """Every placed shape, in the order they were added."""
    labels: SceneLabels
    """Names (and aliases) of the objects and parts the primitives' ids refer to."""
    light_dir: np.ndarray = field(default_factory=lambda: unit(np.array([0.45, 0.3, 1.0])))
    """[3] unit vector towards the directional light (world)."""
    ambient: float = 0.35
    """Ambient share of the shading."""
    diffuse: float = 0.75
    """Lambert share of the shading."""
    background_top: tuple[float, float, float] = (0.74, 0.82, 0.92)
    """Colour of the wall/sky for rays pointing up."""
    background_bottom: tuple[float, float, float] = (0.93, 0.93, 0.9)
    """Colour of the wall/sky for rays at or below the horizon."""


class SceneBuilder:
    """Collects primitives and numbers objects (1, 2, ...) and parts (``part_base + 1``, ...) in the order they are
    created, with their names and aliases (second names and short descriptions for paraphrase queries)."""

    def __init__(self, aliases: dict[str, tuple[str, ...]], part_base: int = 100) -> None:
        self.aliases = aliases
        # name -> its other phrasings, given to every object or part of that name
        self.part_base = part_base
        self.primitives: list[Primitive] = []
        self.labels = SceneLabels()

    def _name(self, gid: int, name: str) -> None:
        if name not in self.aliases:
            raise ValueError(f"scene: {name!r} has no aliases (every object and part needs other phrasings)")
        self.labels.aliases[gid] = list(self.aliases[name])

    def new_object(self, name: str) -> int:
        """Register an object and return its id (the next free one below ``part_base``)."""
        oid = len(self.labels.objects) + 1
        if oid >= self.part_base:
            raise ValueError(f"scene: more than {self.part_base - 1} objects; raise part_base")
        self.labels.objects[oid] = name
        self._name(oid, name)
        return oid

    def new_part(self, name: str, object_id: int) -> int:
        """Register a part of ``object_id`` and return its id (above ``part_base``)."""
        pid = self.part_base + len(self.labels.parts) + 1
        self.labels.parts[pid] = (name, object_id)
        self._name(pid, name)
        return pid

    def add(self, shape: Shape, R, t, object_id: int, material, part_id: int = 0) -> None:
        """Place ``shape`` (local -> world ``R`` [3, 3], ``t`` [3]) as a piece of ``object_id`` (and ``part_id``)."""
        self.primitives.append(
            Primitive(shape, np.asarray(R, float), np.asarray(t, float), object_id, part_id, material)
        )

    def build(self, seed: int, **scene_fields) -> Scene:
        return Scene(seed=seed, primitives=self.primitives, labels=self.labels, **scene_fields)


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
