"""2D knowledge behind small interfaces (see :mod:`.base`); backends are selected by name and load lazily."""

from opennerf_core.backends.base import (
    Backend2D,
    ImageEncoder,
    MaskGenerator,
    PixelFeatureExtractor,
    RegionProposer,
    TextEncoder,
    Tracker,
    available_backends,
    make_backend,
    register_backend,
)

__all__ = [
    "Backend2D",
    "ImageEncoder",
    "MaskGenerator",
    "PixelFeatureExtractor",
    "RegionProposer",
    "TextEncoder",
    "Tracker",
    "available_backends",
    "make_backend",
    "register_backend",
]
