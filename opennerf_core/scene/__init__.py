"""Procedural scenes rendered exactly by a small numpy ray caster, deterministic for a seed and free of ROS.

Modules by role: ``shapes`` (analytic intersection and SDFs) and ``textures`` (materials); ``model`` (primitives,
scenes, the id-numbering builder, ground-truth geometry queries); ``renderer`` (rays, frustum culling, shading);
layouts ``table`` (the demo), ``desk`` and ``explore`` (a room with a table and a desk, optionally repeated along a
corridor); ``camera`` (look-at and the orbit), ``config`` and ``frames`` (a config's scene, path and frames).
"""

from opennerf_core.scene.camera import look_at, orbit_path
from opennerf_core.scene.config import LAYOUTS, SceneConfig
from opennerf_core.scene.desk import DESK_ALIASES, DESK_OBJECTS
from opennerf_core.scene.explore import build_explore_scene, copy_centres, explore_path
from opennerf_core.scene.frames import build_layout, camera_path, frame_stamp_ns, generate_frames
from opennerf_core.scene.model import (
    OPTICAL_FRAME_ID,
    TABLE_TOP_Z,
    ObjectInfo,
    Primitive,
    RenderedView,
    Scene,
    SceneBuilder,
    object_contains,
    scene_summary,
    signed_distance,
)
from opennerf_core.scene.renderer import camera_rays, candidate_rays, intrinsics, render_view, visible_primitives
from opennerf_core.scene.table import OBJECT_NAMES, TABLE_ALIASES, build_scene

__all__ = [
    "DESK_ALIASES",
    "DESK_OBJECTS",
    "LAYOUTS",
    "OBJECT_NAMES",
    "OPTICAL_FRAME_ID",
    "TABLE_ALIASES",
    "TABLE_TOP_Z",
    "ObjectInfo",
    "Primitive",
    "RenderedView",
    "Scene",
    "SceneBuilder",
    "SceneConfig",
    "build_explore_scene",
    "build_layout",
    "build_scene",
    "camera_path",
    "camera_rays",
    "candidate_rays",
    "copy_centres",
    "explore_path",
    "frame_stamp_ns",
    "generate_frames",
    "intrinsics",
    "look_at",
    "object_contains",
    "orbit_path",
    "render_view",
    "scene_summary",
    "signed_distance",
    "visible_primitives",
]
