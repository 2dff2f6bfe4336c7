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
"""Mask granularities produced by the region proposer, in the order the paper names them. The field's embedding
levels add the paper's third, "background" (per-pixel features, no masks): ``opennerf_core.field.EMBED_LEVELS``."""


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
    gt_depth: np.ndarray | None = None
    """[H, W] float32 ground-truth depth (z, metres; 0/NaN = none) from the annotations: the scene's 3D for the
    simulated backend's viewing-angle and occlusion effects where the bag has no depth camera. Nothing else reads
    it (the field never trains on it); None when the source has none."""
    frame_id: str = ""
    """The image's ROS frame_id, kept for messages built from results."""

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


LABELS_SHAPE = '{"objects": {"<id>": "<name>"}, "parts": {"<id>": {"name": "<name>", "object": <id>}}}'
"""The labels JSON's shape, for error messages."""
MAX_LABEL_ID = 65535
"""Largest id: the id images are 16-bit."""


class LabelsError(ValueError):
    """Labels JSON that breaks the annotation contract; the message names the field and what was expected."""


def _clip(text: str, width: int = 60) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def _label_id(value: object, what: str) -> int:
    """A JSON key ("12") or number (12) -> the id; LabelsError unless it is an integer in 1..MAX_LABEL_ID."""
    if isinstance(value, str) and value.isascii() and value.isdigit() and len(value) <= 5:
        gid = int(value)
    elif isinstance(value, int) and not isinstance(value, bool):
        gid = value
    else:
        raise LabelsError(f"/opennerf/gt/labels: {_clip(what)}: expected an integer id in 1..{MAX_LABEL_ID}")
    if not 1 <= gid <= MAX_LABEL_ID:
        raise LabelsError(f"/opennerf/gt/labels: {_clip(what)}: id {gid} outside 1..{MAX_LABEL_ID} (0 means none)")
    return gid


def _label_name(value: object, what: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise LabelsError(f"/opennerf/gt/labels: {what}: name {_clip(repr(value))}; expected a non-empty string")
    return value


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
        """Parse the labels JSON (the README's annotation contract)::

            {"objects": {"<id>": "<name>"}, "parts": {"<id>": {"name": "<name>", "object": <id>}}}

        Ids are decimal integers in 1..65535 (the id images are 16-bit, 0 = none), names non-empty strings, and an
        id names an object or a part, not both; either mapping may be absent, and an optional ``"aliases"``
        mapping gives other phrasings per id (``{"<id>": ["<name>", ...]}``). Anything else raises
        :class:`LabelsError` naming the field and what was expected."""
        what = "/opennerf/gt/labels"
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise LabelsError(f"{what}: not valid JSON ({exc})") from None
        except RecursionError:
            raise LabelsError(f"{what}: JSON nested too deeply; expected {LABELS_SHAPE}") from None
        if not isinstance(data, dict):
            raise LabelsError(f"{what}: expected an object {LABELS_SHAPE}, got {type(data).__name__}")
        unknown = sorted(set(data) - {"objects", "parts", "aliases"})
        if unknown:
            raise LabelsError(f"{what}: unknown keys {unknown[:5]}; expected {LABELS_SHAPE}")
        objects_in, parts_in = data.get("objects", {}), data.get("parts", {})
        if not isinstance(objects_in, dict):
            raise LabelsError(f'{what}: "objects" is a {type(objects_in).__name__}; expected {{"<id>": "<name>"}}')
        if not isinstance(parts_in, dict):
            raise LabelsError(f'{what}: "parts" is a {type(parts_in).__name__}; expected '
                              '{"<id>": {"name": "<name>", "object": <id>}}')
        objects = {_label_id(k, f"object id {k!r}"): _label_name(v, f"object {k}") for k, v in objects_in.items()}
        parts = {}
        for k, v in parts_in.items():
            pid = _label_id(k, f"part id {k!r}")
            if not isinstance(v, dict) or set(v) != {"name", "object"}:
                raise LabelsError(f'{what}: part {k}: expected {{"name": "<name>", "object": <id>}}, got '
                                  f"{_clip(repr(v))}")
            parts[pid] = (_label_name(v["name"], f"part {k}"), _label_id(v["object"], f"part {k}'s object"))
        clash = set(objects) & set(parts)
        if clash:
            raise LabelsError(f"{what}: ids {sorted(clash)[:10]} name both an object and a part")
        aliases_in = data.get("aliases") or {}
        if not isinstance(aliases_in, dict):
            raise LabelsError(f'{what}: "aliases" is a {type(aliases_in).__name__}; expected {{"<id>": ["<name>"]}}')
        aliases = {}
        for k, v in aliases_in.items():
            if not isinstance(v, list) or not all(isinstance(a, str) for a in v):
                raise LabelsError(f"{what}: aliases of {_clip(k)} must be a list of strings, got {_clip(repr(v))}")
            aliases[_label_id(k, f"aliases id {k!r}")] = list(v)
        return cls(objects=objects, parts=parts, aliases=aliases)

    def merge(self, other: SceneLabels) -> None:
        """Add ``other``'s names; an id it renames keeps its newer kind too (objects and parts never share an id)."""
        for gid in other.objects:
            self.parts.pop(gid, None)
        for gid in other.parts:
            self.objects.pop(gid, None)
        self.objects.update(other.objects)
        self.parts.update(other.parts)
        self.aliases.update(other.aliases)

    def name_of(self, gid: int) -> str | None:
        if gid in self.objects:
            return self.objects[gid]
        if gid in self.parts:
            return self.parts[gid][0]
        return None
