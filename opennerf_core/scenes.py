"""The procedural scenes, re-exported from :mod:`opennerf_core.scene` (split there by role) so that existing
``from opennerf_core.scenes import ...`` keeps working."""

from opennerf_core.scene import *  # noqa: F403
from opennerf_core.scene import __all__  # noqa: F401
