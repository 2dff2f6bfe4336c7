"""Camera poses: ``look_at`` and the demo's orbit of the table."""

from __future__ import annotations

import math

import numpy as np

from opennerf_core.scene.config import SceneConfig
from opennerf_core.scene.model import TABLE_TOP_Z, unit


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """[4, 4] optical-frame-to-world pose at ``eye`` [3] with +z towards ``target`` [3], image rows down (world -z)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    z = unit(np.asarray(target, float) - np.asarray(eye, float))
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to 'up'")
    x = unit(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def orbit_path(config: SceneConfig) -> list[np.ndarray]:
    """Optical-frame-to-world poses [4, 4] for ``config.num_frames`` frames: a smooth orbit of the table whose
    radius and height oscillate between their bounds, looking at the table centre with a slow seeded wobble."""
    config.validate()
    rng = np.random.default_rng(10_000 + config.seed)
    phases = rng.uniform(0.0, 2 * math.pi, size=6)
    r_mid = 0.5 * (config.radius_min + config.radius_max)
    r_amp = 0.5 * (config.radius_max - config.radius_min)
    h_mid = 0.5 * (config.height_min + config.height_max)
    h_amp = 0.5 * (config.height_max - config.height_min)
    target0 = np.array([0.0, 0.0, TABLE_TOP_Z])
    poses = []
    for i in range(config.num_frames):
        s = i / config.num_frames  # one period of every oscillation, so a full orbit closes smoothly
        angle = 2 * math.pi * config.revolutions * s + phases[0]
        radius = r_mid + r_amp * math.sin(2 * math.pi * 2 * s + phases[1])
        height = h_mid + h_amp * math.sin(2 * math.pi * 3 * s + phases[2])
        eye = np.array([radius * math.cos(angle), radius * math.sin(angle), height])
        wobble = config.look_jitter * np.array(
            [
                math.sin(2 * math.pi * 5 * s + phases[3]),
                math.sin(2 * math.pi * 4 * s + phases[4]),
                0.5 * math.sin(2 * math.pi * 3 * s + phases[5]),
            ]
        )
        poses.append(look_at(eye, target0 + wobble))
    return poses
