"""Typed numpy containers passed between the frame sources, the 2D stage and the field.

Conventions used everywhere in the project:
- images are ``[H, W, 3] uint8`` RGB; depth is ``[H, W] float32`` metres with 0 or NaN where invalid;
- ``K`` is the ``[3, 3]`` pinhole matrix of the (undistorted) image;
- ``pose_c2w`` is the ``[4, 4]`` camera-to-world transform of the camera *optical* frame (REP 103 optical
  convention: x right, y down, z forward) expressed in the fixed frame;
- id images are ``[H, W]`` integers with 0 meaning "none"; object ids and part ids never collide.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

LEVELS = ("object", "part")
"""Mask granularities produced by the region proposer, in the order the paper names them."""


@dataclass
class Frame:
    """One posed camera frame, optionally with depth and ground-truth annotations."""

    index: int
    """Position of the frame in its source (0-based, in arrival order)."""
    stamp_ns: int
    """Capture time of the image, nanoseconds."""
    rgb: np.ndarray
    """[H, W, 3] uint8 RGB image (undistorted)."""
    K: np.ndarray
    """[3, 3] float64 intrinsics of ``rgb``."""
    pose_c2w: np.ndarray
    """[4, 4] float64 camera(optical)-to-world transform in the fixed frame."""
    depth: np.ndarray | None = None
    """[H, W] float32 metric depth along the optical axis (z), 0/NaN = invalid; None when the source has none."""
    gt_objects: np.ndarray | None = None
    """[H, W] uint16 ground-truth object id per pixel (0 = none); None when the source has none."""
    gt_parts: np.ndarray | None = None
    """[H, W] uint16 ground-truth part id per pixel (0 = none); None when the source has none."""
    frame_id: str = ""
    """The image's ROS frame_id, kept for messages built from results."""

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


@dataclass
class SceneLabels:
    """Names of the annotated objects and parts (the ``/opennerf/gt/labels`` JSON)."""

    objects: dict[int, str] = field(default_factory=dict)
    """object id -> name"""
    parts: dict[int, tuple[str, int]] = field(default_factory=dict)
    """part id -> (name, id of the object it belongs to)"""
    aliases: dict[int, list[str]] = field(default_factory=dict)
    """object or part id -> other phrasings (a second name, a short description) for paraphrase queries"""

    def to_json(self) -> str:
        data = {
            "objects": {str(k): v for k, v in sorted(self.objects.items())},
            "parts": {str(k): {"name": n, "object": o} for k, (n, o) in sorted(self.parts.items())},
        }
        if self.aliases:
            data["aliases"] = {str(k): list(v) for k, v in sorted(self.aliases.items())}
        return json.dumps(data)

    @classmethod
    def from_json(cls, text: str) -> SceneLabels:
        """Parse the labels JSON; raises ValueError naming what is wrong."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"/opennerf/gt/labels: not valid JSON ({exc})") from None
        if not isinstance(data, dict) or not isinstance(data.get("objects", {}), dict):
            raise ValueError('/opennerf/gt/labels: expected {"objects": {"<id>": "<name>"}, "parts": {...}}')
        objects = {int(k): str(v) for k, v in data.get("objects", {}).items()}
        parts = {}
        for k, v in data.get("parts", {}).items():
            if not isinstance(v, dict) or "name" not in v or "object" not in v:
                raise ValueError(f'/opennerf/gt/labels: part {k} must be {{"name": .., "object": <id>}}, got {v!r}')
            parts[int(k)] = (str(v["name"]), int(v["object"]))
        clash = set(objects) & set(parts)
        if clash:
            raise ValueError(f"/opennerf/gt/labels: ids {sorted(clash)} name both an object and a part")
        aliases = {}
        for k, v in (data.get("aliases") or {}).items():
            if not isinstance(v, list) or not all(isinstance(a, str) for a in v):
                raise ValueError(f"/opennerf/gt/labels: aliases of {k} must be a list of strings, got {v!r}")
            aliases[int(k)] = list(v)
        return cls(objects=objects, parts=parts, aliases=aliases)

    def merge(self, other: SceneLabels) -> None:
        self.objects.update(other.objects)
        self.parts.update(other.parts)
        self.aliases.update(other.aliases)

    def name_of(self, gid: int) -> str | None:
        if gid in self.objects:
            return self.objects[gid]
        if gid in self.parts:
            return self.parts[gid][0]
        return None
