"""An engine's checkpoint: what :meth:`Engine.save_checkpoint` writes (the field, the fused table, the surface cloud,
the config, labels and views) and how :meth:`Engine.load_checkpoint` rebuilds an engine that answers at once. The
file format and its validation are :mod:`opennerf_core.checkpoint`'s."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from opennerf_core.engine_config import config_from_dict, config_to_dict
from opennerf_core.engine_geometry import plane_features
from opennerf_core.field import field_from_state, field_state
from opennerf_core.training import Trainer
from opennerf_core.types import SceneLabels

if TYPE_CHECKING:
    from opennerf_core.backends.base import Backend2D
    from opennerf_core.engine import Engine

CHECKPOINT_VERSION = 2
"""Schema of :meth:`Engine.save_checkpoint` (2: safetensors + JSON; 1 was a torch pickle, now refused)."""


def engine_state(engine: Engine) -> dict:
    """The engine's state as nested dicts of arrays and JSON values (taken under the engine lock)."""
    model = engine.ensure_field()
    points, colors = engine.cloud.arrays()
    with engine.locked():
        return {
            "views": list(engine.extra_views),
            "version": CHECKPOINT_VERSION,
            "engine_config": config_with_map_ranges(engine),
            "field": field_state(model),
            "knowledge": engine.kb.state_dict(),
            "cloud": {"points": points, "colors": colors},
            "labels": engine.labels.to_json(),
            "step": engine.step_count,
            "latest_view": engine._latest_view,
            "planes": planes_state(engine),
        }


def planes_state(engine: Engine) -> dict | None:
    """The bounding planes, how far each was seen and the field's features on each (what relevancy images need
    beyond the field), or None."""
    features = plane_features(engine)
    if features is None:
        return None
    return {"planes": engine.bounding_planes.numpy().astype(np.float32),
            "extents": engine.plane_extents.numpy().astype(np.float32),
            "features": features.numpy().astype(np.float32)}


def config_with_map_ranges(engine: Engine) -> dict:
    """The config with the map's resolved depth limit and frustum range (chosen from the first keyframes when
    left automatic), so a map loaded from the checkpoint allocates as the saved one did."""
    config = config_to_dict(engine.config)
    for key in ("max_depth", "frustum_range"):
        value = float(getattr(engine.map, key))
        if value > 0:
            config["map"][key] = value
    return config


def save_engine(engine: Engine, path: str) -> None:
    """See :meth:`Engine.save_checkpoint`."""
    from opennerf_core.checkpoint import write_checkpoint

    write_checkpoint(path, engine_state(engine), CHECKPOINT_VERSION)


def load_engine(cls: type[Engine], path: str, config_overrides: dict | None = None,
                backend: Backend2D | None = None) -> Engine:
    """See :meth:`Engine.load_checkpoint`."""
    from opennerf_core.checkpoint import CheckpointError, read_engine_checkpoint

    state = read_engine_checkpoint(path, CHECKPOINT_VERSION)
    where = f"checkpoint {path}"
    # The state is validated; what remains are values of the right types that the builders may still refuse
    # (a device name, a labels text): their errors become the checkpoint's.
    try:
        config = config_from_dict(state["engine_config"], config_overrides or {})
        engine = cls(config, backend=backend)
    except (ValueError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{where}: engine_config: {exc}") from None
    try:
        engine.labels = SceneLabels.from_json(state["labels"])
    except (ValueError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{where}: labels: {exc}") from None
    try:
        engine.kb.load_state_dict(state["knowledge"])
        engine.model = field_from_state(state["field"], engine.device)
    except (ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{where}: {exc}") from None
    if backend is not None and backend.embedding_dim != engine.model.embedding_dim:
        raise CheckpointError(f"{where}: the field's embeddings have {engine.model.embedding_dim} dimensions, "
                              f"the backend's {backend.embedding_dim}")
    engine.trainer = Trainer(engine.model, engine.kb, engine.store, config.trainer, seed=config.seed)
    engine.trainer.step_count = int(state["step"])
    engine.trainer._initialised = True
    engine.cloud.set(state["cloud"]["points"], state["cloud"]["colors"])
    engine._latest_view = state["latest_view"]
    planes = state.get("planes")  # absent in checkpoints written before the planes were kept, and without planes
    if planes is not None:
        engine.bounding_planes = torch.as_tensor(planes["planes"], dtype=torch.float32)
        engine.plane_extents = torch.as_tensor(planes["extents"], dtype=torch.float32)
        engine._plane_features = torch.as_tensor(planes["features"], dtype=torch.float32)
    engine.extra_views = list(state["views"])
    return engine


__all__ = ["CHECKPOINT_VERSION", "config_with_map_ranges", "engine_state", "load_engine", "planes_state", "save_engine"]
