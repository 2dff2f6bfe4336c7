"""``make_simulated_backend``: the components built over one shared :class:`~.world.SimWorld`."""

from __future__ import annotations

import dataclasses

from opennerf_core.backends.base import Backend2D, TextEncoder
from opennerf_core.backends.simulated.config import SimulatedConfig
from opennerf_core.backends.simulated.encoder import SimulatedImageEncoder
from opennerf_core.backends.simulated.masks import SimulatedMaskGenerator
from opennerf_core.backends.simulated.pixels import SimulatedPixelFeatures
from opennerf_core.backends.simulated.proposer import SimulatedRegionProposer
from opennerf_core.backends.simulated.tracker import SimulatedTracker
from opennerf_core.backends.simulated.world import BACKEND_NAME, SimWorld
from opennerf_core.types import SceneLabels


def make_simulated_backend(
    config: SimulatedConfig | None = None,
    text_encoder: TextEncoder | None = None,
    labels: SceneLabels | None = None,
    **overrides,
) -> Backend2D:
    """Build the simulated backend; ``overrides`` replace fields of ``config`` (e.g. ``seed=3, drop_prob=0``).

    ``text_encoder`` defaults to the process-wide :func:`~opennerf_core.backends.minilm.shared_minilm_encoder`.
    """
    config = config or SimulatedConfig()
    if overrides:
        fields = {f.name for f in dataclasses.fields(SimulatedConfig)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise ValueError(f"simulated backend: unknown option(s) {unknown}; SimulatedConfig has {sorted(fields)}")
        config = dataclasses.replace(config, **overrides)
    if text_encoder is None:
        from opennerf_core.backends.minilm import shared_minilm_encoder

        text_encoder = shared_minilm_encoder()
    world = SimWorld(config, text_encoder)
    if labels is not None:
        world.set_labels(labels)
    return Backend2D(
        name=BACKEND_NAME,
        proposer=SimulatedRegionProposer(world),
        masks=SimulatedMaskGenerator(world),
        image_encoder=SimulatedImageEncoder(world),
        text_encoder=text_encoder,
        tracker=SimulatedTracker(world),
        pixel_features=SimulatedPixelFeatures(world),
    )
