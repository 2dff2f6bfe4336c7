"""The ``onnx`` 2D backend: real foundation models from a models directory, run by onnxruntime.

- proposer: the open-vocabulary detector when the directory has one, else SAM's automatic point grid
  (:mod:`.onnx_proposer`);
- masks: SAM with box prompts (:mod:`.onnx_sam`);
- image and text encoders: CLIP (:mod:`.onnx_clip`), crops along each mask with the background blanked;
- pixel features (background level): MaskCLIP value embeddings of the same CLIP (:class:`.onnx_clip.ClipDenseFeatures`);
- tracker: :class:`opennerf_core.backends.geometric_tracker.GeometricTracker` (poses + depth + embedding check, the
  default), the video-segmentation :class:`opennerf_core.backends.propagation_tracker.PropagationTracker` (memory
  readout over ONNX keys, ``tracker="propagation"``), or any :class:`~opennerf_core.backends.base.Tracker` passed in.

Build it with ``make_backend("onnx", models_dir=DIR, ...)``; nothing is loaded before first use.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from opennerf_core.backends.base import Backend2D, Tracker
from opennerf_core.backends.manifest import MANIFEST_NAME, load_manifest, verify_checksums
from opennerf_core.backends.onnx_clip import ClipDenseFeatures, ClipImageEncoder, ClipTextEncoder

BACKEND_NAME = "onnx"
REQUIRED_MODELS = ("clip_image", "clip_text", "clip_dense", "sam_encoder", "sam_decoder")
"""Models the backend cannot do without (the detector is optional: SAM's point grid stands in)."""
DEFAULT_TRACKER = "opennerf_core.backends.geometric_tracker:GeometricTracker"
TRACKERS = ("geometric", "propagation")
"""Trackers the backend builds by name: the geometric one (no model) and the video-segmentation one (ONNX)."""


def make_onnx_backend(
    models_dir: str | Path,
    *,
    providers: list[str] | tuple[str, ...] | None = None,
    proposer: str = "auto",
    proposer_options: dict[str, Any] | None = None,
    sam_options: dict[str, Any] | None = None,
    clip_batch_size: int = 16,
    crop_margin: float = 0.1,
    crop_blank: str = "mean",
    intra_op_threads: int | None = None,
    tracker: Tracker | str | None = None,
    tracker_options: dict[str, Any] | None = None,
) -> Backend2D:
    """The onnx backend of ``models_dir``.

    ``providers``: onnxruntime execution providers for every model (None: CUDA when available, else CPU).
    ``proposer``: ``auto`` (detector if exported, else SAM grid), ``owl`` or ``sam_grid``; ``proposer_options`` go
    to its config (``OwlProposerConfig`` / ``SamGridConfig``). ``sam_options`` go to ``SamOnnxConfig``
    (``mask_threshold``, ``prompt_batch``, ...). ``clip_batch_size``, ``crop_margin``, ``crop_blank``: see
    :class:`ClipImageEncoder`. ``tracker``: a tracker instance, or the name of one of :data:`TRACKERS` built with
    ``tracker_options`` (None: ``geometric``).
    """
    manifest = load_manifest(models_dir)
    missing = [k for k in REQUIRED_MODELS if not manifest.has(k)]
    if missing:
        raise ValueError(
            f"{manifest.path(MANIFEST_NAME)}: the onnx backend needs {', '.join(missing)}; export them with "
            "`opennerf models export --out DIR --clip ViT-B-32-quickgelu:laion400m_e32 --sam vit_h --checkpoint FILE`"
        )
    verify_checksums(manifest)  # before any session: a changed or truncated file is refused, by name
    from opennerf_core.backends.onnx_proposer import make_region_proposer
    from opennerf_core.backends.onnx_sam import SamOnnxConfig

    prov = tuple(providers) if providers else None
    sam = SamOnnxConfig.from_models_dir(manifest.root, providers=prov, **(sam_options or {})).setup()
    region_proposer = make_region_proposer(manifest.root, sam=sam, kind=proposer,
                                           **_with_providers(proposer, manifest, proposer_options, prov))
    ort = {"providers": list(prov) if prov else None, "intra_op_threads": intra_op_threads}
    image_encoder = ClipImageEncoder(manifest, batch_size=clip_batch_size, margin=crop_margin, blank=crop_blank, **ort)
    text_encoder = ClipTextEncoder(manifest, **ort)
    pixel_features = ClipDenseFeatures(manifest, **ort)
    if tracker is None or isinstance(tracker, str):
        tracker = build_tracker(tracker or "geometric", manifest, prov, intra_op_threads, **(tracker_options or {}))
    return Backend2D(
        name=BACKEND_NAME,
        proposer=region_proposer,
        masks=sam,
        image_encoder=image_encoder,
        text_encoder=text_encoder,
        tracker=tracker,
        pixel_features=pixel_features,
    )


def _with_providers(kind: str, manifest, options: dict[str, Any] | None, providers) -> dict[str, Any]:
    """The detector's config takes ``providers`` too (the SAM grid shares SAM's sessions)."""
    options = dict(options or {})
    uses_detector = kind == "owl" or (kind == "auto" and manifest.has("detector_image"))
    if uses_detector and providers and "providers" not in options:
        options["providers"] = providers
    return options


def build_tracker(name: str, manifest, providers, intra_op_threads: int | None, **options: Any) -> Tracker:
    """The tracker called ``name`` (one of :data:`TRACKERS`) with its ``options``."""
    if name == "geometric":
        return build_default_tracker(**options)
    if name == "propagation":
        from opennerf_core.backends.propagation_tracker import PropagationTracker

        return PropagationTracker(manifest, providers=list(providers) if providers else None,
                                  intra_op_threads=intra_op_threads, **options)
    raise ValueError(f"tracker {name!r}: expected one of {', '.join(TRACKERS)} (or a Tracker instance)")


def build_default_tracker(**options: Any) -> Tracker:
    """The geometric tracker (needs no model); a clear error while that module is not there."""
    module_name, class_name = DEFAULT_TRACKER.split(":")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError):
        raise ValueError(
            f"the onnx backend's default tracker {module_name}.{class_name} is not available; pass tracker=..."
        ) from None
    return cls(**options)
