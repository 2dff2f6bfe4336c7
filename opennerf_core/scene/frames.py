"""Frames of a layout: the scene and camera path that a :class:`SceneConfig` names, rendered lazily."""

from __future__ import annotations

from collections.abc import Iterator

from opennerf_core.scene.camera import orbit_path
from opennerf_core.scene.config import SceneConfig
from opennerf_core.scene.explore import build_explore_scene, explore_path
from opennerf_core.scene.model import OPTICAL_FRAME_ID, Scene
from opennerf_core.scene.renderer import intrinsics, render_view
from opennerf_core.scene.table import build_scene
from opennerf_core.types import Frame, SceneLabels


def build_layout(config: SceneConfig) -> Scene:
    """The scene of ``config.layout`` for ``config.seed`` (and ``config.repeat``)."""
    config.validate()
    if config.layout == "explore":
        return build_explore_scene(config.seed, config.repeat)
    return build_scene(config.seed)


def camera_path(config: SceneConfig) -> list:
    """Optical-frame-to-world poses [4, 4] of ``config.layout``'s path, ``config.num_frames`` of them: the
    table layout orbits the table; the explore layout is :func:`~opennerf_core.scene.explore.explore_path`."""
    config.validate()
    if config.layout == "explore":
        return explore_path(config)
    return orbit_path(config)


def frame_stamp_ns(config: SceneConfig, index: int) -> int:
    """Stamp of frame ``index``: ``start_ns + index / rate_hz``."""
    return int(config.start_ns + round(index * 1e9 / config.rate_hz))


def generate_frames(config: SceneConfig | None = None) -> tuple[Iterator[Frame], SceneLabels]:
    """Lazily rendered frames along ``camera_path(config)`` (with depth and ground-truth ids) and the labels."""
    config = SceneConfig() if config is None else config
    config.validate()
    scene = build_layout(config)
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
                gt_depth=view.depth,  # the same array: what the simulator sees when a bench drops ``depth``
                frame_id=OPTICAL_FRAME_ID,
            )

    return frames(), scene.labels
