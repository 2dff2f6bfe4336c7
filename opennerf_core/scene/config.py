"""What to render: :class:`SceneConfig` (layout, seed, image size, camera path)."""

from __future__ import annotations

from dataclasses import dataclass

from opennerf_core.scene.model import TABLE_TOP_Z

LAYOUTS = ("table", "explore")
"""``table``: the demo, one table seen from all sides; ``explore``: a room with a table and a desk 4.5 m apart, the
camera looks at the table, walks over and looks at the desk (repeated along a corridor with ``repeat``)."""


@dataclass
class SceneConfig:
    """What to render: the layout and its seed, the image size and the camera's path."""

    seed: int = 0
    """Seed of the layout (object positions, yaw, colour shades) and of the camera path's phases."""
    layout: str = "table"
    """Scene and camera path, one of ``LAYOUTS``."""
    repeat: int = 1
    """Copies of the explore layout's table and desk along a corridor (9 m apart), walked through in turn."""
    num_frames: int = 72
    """Number of frames along the whole path (the table layout: one orbit of the table)."""
    width: int = 200
    """Image width in pixels."""
    height: int = 150
    """Image height in pixels."""
    fov_deg: float = 60.0
    """Horizontal field of view in degrees (square pixels, principal point at the image centre)."""
    radius_min: float = 1.1
    """Smallest horizontal distance of the camera from the centre of the table it looks at (metres)."""
    radius_max: float = 1.6
    """Largest horizontal distance of the camera from the centre of the table it looks at (metres)."""
    height_min: float = 1.05
    """Lowest camera height above the floor (metres); the table top is at 0.76."""
    height_max: float = 1.6
    """Highest camera height above the floor (metres)."""
    revolutions: float = 1.0
    """Turns around the table over the whole path (table layout)."""
    look_jitter: float = 0.04
    """Amplitude (metres) of the smooth wobble of the look-at point around the table centre."""
    rate_hz: float = 10.0
    """Frame rate used for the frames' stamps."""
    start_ns: int = 1_700_000_000_000_000_000
    """Stamp of the first frame (nanoseconds since the epoch)."""

    def validate(self) -> None:
        """Raise ValueError naming the first field that is out of range."""
        if self.layout not in LAYOUTS:
            raise ValueError(f"SceneConfig.layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if self.repeat < 1 or (self.repeat > 1 and self.layout != "explore"):
            raise ValueError(f"SceneConfig.repeat must be >= 1 (and 1 unless layout is explore), got {self.repeat}")
        if self.num_frames < 1:
            raise ValueError(f"SceneConfig.num_frames must be >= 1, got {self.num_frames}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"SceneConfig image size must be at least 8x8, got {self.width}x{self.height}")
        if not 1.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"SceneConfig.fov_deg must be in [1, 150], got {self.fov_deg}")
        if not 0.5 <= self.radius_min <= self.radius_max:
            raise ValueError(
                f"SceneConfig radius range must satisfy 0.5 <= radius_min <= radius_max, "
                f"got [{self.radius_min}, {self.radius_max}]"
            )
        if not TABLE_TOP_Z + 0.1 <= self.height_min <= self.height_max:
            raise ValueError(
                f"SceneConfig height range must satisfy {TABLE_TOP_Z + 0.1:.2f} <= height_min <= height_max, "
                f"got [{self.height_min}, {self.height_max}]"
            )
        if self.rate_hz <= 0:
            raise ValueError(f"SceneConfig.rate_hz must be > 0, got {self.rate_hz}")
