"""Per-pixel features (LSeg-like, the background level): a coarse grid of noisy, blurred name embeddings of the
object under each cell, drifting to the generic embedding and to a distractor, in the image modality."""

from __future__ import annotations

import numpy as np

from opennerf_core.backends.base import PixelFeatureExtractor
from opennerf_core.backends.simulated.encoder import apply_modality_gap
from opennerf_core.backends.simulated.world import BACKEND_NAME, TAG_PIXELS, Component, SimWorld, unit
from opennerf_core.types import Frame


class SimulatedPixelFeatures(Component, PixelFeatureExtractor):
    """A coarse grid of noisy, blurred name embeddings of the object under each cell (LSeg-like)."""

    name = f"{BACKEND_NAME}-pixel-features"

    def __init__(self, world: SimWorld):
        super().__init__(world)
        self.embedding_dim = int(world.text_encoder.embedding_dim)

    def grid_shape(self, height: int, width: int) -> tuple[int, int]:
        s = self._world.config.pixel_stride
        return -(-height // s), -(-width // s)

    def extract(self, frame: Frame) -> np.ndarray:
        info = self._world.info(frame)
        world, cfg = self._world, self._world.config
        h, w = info.objects.shape
        s = cfg.pixel_stride
        rows = np.minimum(np.arange(0, h, s) + s // 2, h - 1)
        cols = np.minimum(np.arange(0, w, s) + s // 2, w - 1)
        cells = info.objects[np.ix_(rows, cols)]  # [h', w'] object id under each cell centre
        uniq, inv = np.unique(cells, return_inverse=True)
        region = world.embed([world.name(int(i)) for i in uniq])  # [U, D]
        quality = np.full(uniq.size, cfg.pixel_quality)
        if cfg.pixel_view_effects:
            quality *= np.array([info.q_angle.get(int(i), 1.0) for i in uniq])
        # What a cell drifts to: the generic embedding, plus (for objects) this view's distractor of the object.
        drift = np.repeat(world.generic_embedding()[None], uniq.size, axis=0)  # [U, D]
        for j, oid in enumerate(uniq.tolist()):
            if oid and cfg.pixel_distractor_weight > 0:
                pool = world.distractor_pool(info, "object", oid, oid)
                pick = world.rng(frame.index, TAG_PIXELS, oid).random()
                wd = cfg.pixel_distractor_weight
                distractor = world.pick_similar(world.name(oid), pool, pick)
                drift[j] = (1.0 - wd) * drift[j] + wd * world.embed([distractor])[0]
        mixed = quality[:, None] * region + (1.0 - quality[:, None]) * drift  # [U, D]
        feats = mixed[inv.reshape(cells.shape)]  # [h', w', D]
        if cfg.pixel_noise_std > 0:
            noise = world.rng(frame.index, TAG_PIXELS).standard_normal(feats.shape) / np.sqrt(feats.shape[-1])
            feats = feats + cfg.pixel_noise_std * noise
        if cfg.pixel_blur_sigma > 0:
            from scipy import ndimage  # imported here: importing the backend stays cheap

            feats = ndimage.gaussian_filter(
                feats, sigma=(cfg.pixel_blur_sigma, cfg.pixel_blur_sigma, 0), mode="nearest"
            )
        feats = unit(feats)
        if cfg.modality_gap_cosine > 0:
            feats = apply_modality_gap(feats, world.modality_direction(), cfg.modality_gap_cosine)
        return feats.astype(np.float32)
