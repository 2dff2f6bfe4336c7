"""Interfaces of the 2D stage: region proposals, box-prompted masks, crop and text embeddings, tracking and
per-pixel (background-level) features.

Every method is batched and takes and returns numpy arrays. Implementations load their models lazily (on the first
call or in an explicit ``load()``), so importing a backend module is cheap and needs no weights.
All embeddings live in one space shared by image and text encoders and are L2-normalised (float32).
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from opennerf_core.types import Frame, SceneLabels


class RegionProposer(ABC):
    """Boxes around candidate regions of one frame at a granularity ("object" or "part")."""

    name: str = "proposer"

    @abstractmethod
    def propose(self, frame: Frame, level: str) -> np.ndarray:
        """Return ``[K, 4] float32`` boxes ``x0, y0, x1, y1`` in pixels (x1, y1 exclusive)."""


class MaskGenerator(ABC):
    """SAM-style masks from box prompts."""

    name: str = "masks"

    @abstractmethod
    def segment(self, frame: Frame, boxes: np.ndarray) -> np.ndarray:
        """``boxes`` [K, 4] -> ``[K, H, W] bool`` masks, one per box (an empty mask where none fits)."""


class ImageEncoder(ABC):
    """Embeds image regions: crops along each mask with the background blanked (the paper's sub-images)."""

    name: str = "image_encoder"
    embedding_dim: int = 0

    @abstractmethod
    def encode_masks(self, frame: Frame, masks: np.ndarray) -> np.ndarray:
        """``masks`` [K, H, W] bool -> ``[K, D] float32`` L2-normalised embeddings."""


class TextEncoder(ABC):
    """Embeds queries into the image encoder's space."""

    name: str = "text_encoder"
    embedding_dim: int = 0

    @abstractmethod
    def encode_text(self, texts: list[str]) -> np.ndarray:
        """``texts`` (N) -> ``[N, D] float32`` L2-normalised embeddings."""


class Tracker(ABC):
    """Labels the pixels of each frame with ids that persist across frames (per granularity).

    The engine does not use the tracker's own masks: each proposal mask takes the id that is most frequent inside it
    (:func:`opennerf_core.tracking.majority_vote_ids`).
    """

    name: str = "tracker"

    @abstractmethod
    def track(self, frame: Frame, level: str, masks: np.ndarray, embeddings: np.ndarray) -> np.ndarray:
        """Return ``[H, W] int32`` track ids (0 = untracked) for ``frame`` at ``level``.

        ``masks`` [K, H, W] and ``embeddings`` [K, D] are this frame's proposals, for trackers that propagate or
        match them; frames arrive in order, so a tracker may keep state between calls.
        """

    def reset(self) -> None:  # noqa: B027 - optional hook, stateless trackers keep the default
        """Forget all tracks (a new scene)."""


class PixelFeatureExtractor(ABC):
    """Dense per-pixel embeddings (LSeg-like), used where no mask covers a pixel: the background level."""

    name: str = "pixel_features"
    embedding_dim: int = 0

    @abstractmethod
    def extract(self, frame: Frame) -> np.ndarray:
        """Return ``[h, w, D] float32`` L2-normalised features on a grid covering the image (h, w may be coarser
        than the image; callers resample bilinearly)."""


@dataclass
class Backend2D:
    """The set of 2D models one pipeline uses, built once and shared by the data side and the query side."""

    name: str
    proposer: RegionProposer
    masks: MaskGenerator
    image_encoder: ImageEncoder
    text_encoder: TextEncoder
    tracker: Tracker
    pixel_features: PixelFeatureExtractor

    @property
    def embedding_dim(self) -> int:
        return int(self.text_encoder.embedding_dim)

    def set_labels(self, labels: SceneLabels) -> None:
        """Hand annotation labels to backends that use them (the simulated one); real backends ignore them."""
        for part in (self.proposer, self.masks, self.image_encoder, self.tracker, self.pixel_features):
            hook = getattr(part, "set_labels", None)
            if hook is not None:
                hook(labels)


_REGISTRY: dict[str, str] = {
    "simulated": "opennerf_core.backends.simulated:make_simulated_backend",
    "onnx": "opennerf_core.backends.onnx:make_onnx_backend",
}


def register_backend(name: str, target: str | Callable[..., Backend2D]) -> None:
    """Register a backend factory as a callable or a lazy ``"module:function"`` path."""
    _REGISTRY[name] = target  # type: ignore[assignment]


def available_backends() -> list[str]:
    return sorted(_REGISTRY)


def make_backend(name: str, **options: Any) -> Backend2D:
    """Build the backend registered as ``name``; its module is imported only now."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown 2D backend {name!r}; available: {', '.join(available_backends())}")
    target = _REGISTRY[name]
    if callable(target):
        return target(**options)
    module_name, func_name = target.split(":")
    factory = getattr(importlib.import_module(module_name), func_name)
    return factory(**options)
