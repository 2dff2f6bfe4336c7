"""The engine's configuration: one dataclass of everything that shapes a pipeline, its device, and its round trip
through plain dicts (checkpoints carry it as JSON)."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass

import torch

from opennerf_core.field import FieldConfig
from opennerf_core.knowledge import KnowledgeConfig
from opennerf_core.query import QueryConfig
from opennerf_core.scene_map import MapConfig
from opennerf_core.training import TrainerConfig


@dataclass
class EngineConfig:
    """Everything that shapes one pipeline."""

    backend: str = "simulated"
    """2D backend by name ("simulated", "onnx")."""
    backend_options: dict = dataclasses.field(default_factory=dict)
    """Keyword options of the backend factory (e.g. models_dir for "onnx")."""
    knowledge: KnowledgeConfig = dataclasses.field(default_factory=KnowledgeConfig)
    """The 2D stage (integration on/off)."""
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    """The embedding field."""
    trainer: TrainerConfig = dataclasses.field(default_factory=TrainerConfig)
    """Optimisation."""
    query: QueryConfig = dataclasses.field(default_factory=QueryConfig)
    """Relevancy and decomposition."""
    device: str = "auto"
    """"auto" (CUDA when available), "cpu" or "cuda[:N]"."""
    train_max_width: int = 320
    """Keyframes wider than this are downscaled for training and the 2D stage's maps."""
    knowledge_max_width: int = 640
    """The 2D stage (proposals, masks, crops, tracking) sees keyframes at up to this width (the camera's own when
    narrower), independent of ``train_max_width``; its maps are then resampled to the training resolution."""
    map: MapConfig = dataclasses.field(default_factory=MapConfig)
    """How the map grows (block allocation, memory cap, eviction) and what joins the surface cloud."""
    scene_box: tuple[float, ...] | None = None
    """Box (xmin, ymin, zmin, xmax, ymax, zmax) in the fixed frame allocated when the field is built (it fixes the
    voxel size with ``field.resolution``); None: bound the first keyframes. The map grows beyond it either way."""
    focus_radius: float = 0.6
    """Automatic first bound: when the cameras look at a common point, keep depth within this factor of the median
    camera distance from it (0: bound all depth)."""
    cloud_stride: int = 2
    """Pixel stride when back-projecting keyframe depth into the surface cloud."""
    triangulate: bool = True
    """Keyframes without sensor depth get sparse geometry from feature matches triangulated with their known poses
    (pycolmap): density seeds, DS-NeRF depth targets weighted by reprojection error, and map blocks around them."""
    triangulate_min_size: int = 0
    """``SfmOptions.sfm_min_size`` of that triangulation: keyframes smaller than this are matched upsampled (0: at
    their own size). Measured on the demo without depth (seed 0, 300 steps): 400 triangulated 7024 points instead of
    ~2030 in 133 s instead of 10 s, and the AUPRC fell to 77.4 (FPR95 21.3) from 80.3 (8.2), so 0."""
    triangulate_threads: int = -1
    """``SfmOptions.num_threads`` of that triangulation (-1: all cores). COLMAP's threaded matching differs from run to
    run, and so do the points: the demo floor's plane from 24 views tilted 0.04-1.7 degrees over 8 runs; 1 thread
    gives the same points every run (the tests use it)."""
    stereo_depth: bool = True
    """Keyframes without sensor depth also get dense depth targets where two stereo partners agree (OpenCV's
    rectification and semi-global matching with their known poses; ``sfm/stereo.py``), between the triangulated
    points."""
    plane_target_weight: float = 0.5
    """Without sensor depth, a keyframe's masks whose depth targets lie on a bounding plane (a floor or a wall that
    every camera sees from one side; ``sfm/bounding_planes.py``) give their pixels without a target the plane's depth,
    with this weight (stereo's; 0: none). A tiled floor gets almost no targets of its own: its periodic texture
    repeats along the epipolar lines, and half of the few it got on the demo were wrong."""
    triangulate_window: int = 32
    """Triangulate over at most this many of the latest keyframes without depth at a time (the node runs it
    incrementally, off the callback threads)."""
    rendered_cloud_after_steps: int = 60
    """A keyframe without sensor depth joins the surface cloud with depth rendered from the field this many training
    steps after it joined the training set (``rendered_cloud.py``)."""
    rendered_cloud_samples: int = 64
    """Density samples per ray of that render (over the ray's occupied bins). Measured on node checkpoints without
    depth: 64 samples put the surface where 128 do (median depth error 1.81 against 1.69 %, the same share within
    10 %) in half the time (0.63 against 1.28 s a keyframe of 200x150 at stride 2 on this CPU); 32 lose accuracy."""
    rendered_cloud_refresh_steps: int = 0
    """Render it again this many steps after it joined, the new surface replacing the first in the cloud (at most
    ``rendered_cloud_after_steps``, the default: rendered once). Off by default: in the node on the table bag without
    depth a second render at 240 steps took 2-3 of 9 answers 0.4-1.5 m off the table (the field grows floaters above
    it with training, which the second render found and its neighbours' depth did not contradict)."""
    tracker_rendered_depth: bool = False
    """Give trackers that warp masks between views (the onnx backend's) depth rendered from the field for frames
    without sensor depth. A whole-view render: seconds per keyframe on a CPU, so off by default; turn on with CUDA."""
    eval_chunk: int = 8192
    """Rays per chunk when rendering a whole view (offline evaluation)."""
    eval_coarse_samples: int = 128
    """Density-only samples per ray that locate the surface before the rendering pass (views without depth)."""
    snapshot_every: int = 0
    """Refresh the query snapshot every this many training steps from the training thread (0: only on demand;
    the node sets it)."""
    seed: int = 0
    """Seed of ray sampling and the backend."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available; use 'auto' or 'cpu'")
    return dev


def config_to_dict(config: EngineConfig) -> dict:
    return asdict(config)


def dataclass_from_dict(cls: type, data: dict, defaults: object | None = None) -> object:
    """Rebuild a (nested) config dataclass from :func:`dataclasses.asdict` output; unknown keys are ignored (a
    checkpoint from a newer version still loads), missing ones take ``defaults``' values (for a nested config, the
    parent's default for that field: ``TrainerConfig.sampling`` differs from a bare ``SamplingConfig()``) and lists
    become tuples where the field's default is a tuple."""
    kwargs = {}
    defaults = cls() if defaults is None else defaults
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, current = data[f.name], getattr(defaults, f.name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            value = dataclass_from_dict(type(current), value, current)
        elif isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)
        elif f.name == "scene_box" and value is not None:
            value = tuple(value)
        kwargs[f.name] = value
    return dataclasses.replace(defaults, **kwargs)


def config_from_dict(data: dict, overrides: dict) -> EngineConfig:
    return dataclass_from_dict(EngineConfig, {**data, **overrides})  # type: ignore[return-value]


__all__ = ["EngineConfig", "config_from_dict", "config_to_dict", "dataclass_from_dict", "resolve_device"]
