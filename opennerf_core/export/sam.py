"""Export SAM (vit_h, vit_l, vit_b) and MobileSAM to the ONNX pair that samexporter and Meta's SamOnnxModel write.

Encoder ``input_image`` [1, 3, 1024, 1024] (resized longest side 1024, normalised with SAM's pixel mean/std, zero
padded bottom/right) -> ``image_embeddings`` [1, 256, 64, 64].
Decoder ``image_embeddings`` [1, 256, 64, 64], ``point_coords`` [B, N, 2] (1024-space), ``point_labels`` [B, N]
(1 = foreground, 0 = background, 2/3 = box corners, -1 = padding), ``mask_input`` [1, 1, 256, 256],
``has_mask_input`` [1], ``orig_im_size`` [2] (h, w) -> ``masks`` [B, 4, h, w], ``iou_predictions`` [B, 4],
``low_res_masks`` [B, 4, 256, 256] (mask logits; all four mask tokens, token 0 is the single-mask output).

Differences from Meta's export script, all compatible with its inputs and outputs: the prompt batch axis B is dynamic
(boxes are decoded in one call), all four masks are returned (the run time picks), and the crop in the mask
postprocessing stays a graph operation (Meta's ``int()`` freezes it to the dummy image's aspect ratio).

Needs torch, onnx and segment-anything (MobileSAM: also the ``mobile_sam`` package); the run time needs neither.
Without a checkpoint the architecture is built with random weights (tests, benchmarks).
"""

from __future__ import annotations

import importlib
import sys
import types
from pathlib import Path
from typing import Any

SAM_VARIANTS = ("vit_h", "vit_l", "vit_b", "mobile")
"""Architectures :func:`build_sam_model` knows (``mobile`` = MobileSAM's TinyViT encoder with SAM's decoder)."""

SAM_PIXEL_MEAN = (123.675, 116.28, 103.53)
SAM_PIXEL_STD = (58.395, 57.12, 57.375)
SAM_IMAGE_SIZE = 1024

ENCODER_INPUTS = {"input_image": [1, 3, 1024, 1024]}
ENCODER_OUTPUTS = {"image_embeddings": [1, 256, 64, 64]}
DECODER_INPUTS = {
    "image_embeddings": [1, 256, 64, 64],
    "point_coords": ["num_prompts", "num_points", 2],
    "point_labels": ["num_prompts", "num_points"],
    "mask_input": [1, 1, 256, 256],
    "has_mask_input": [1],
    "orig_im_size": [2],
}
DECODER_OUTPUTS = {
    "masks": ["num_prompts", 4, "height", "width"],
    "iou_predictions": ["num_prompts", 4],
    "low_res_masks": ["num_prompts", 4, 256, 256],
}
_EXTERNAL_DATA_BYTES = 1_800_000_000  # protobuf's 2 GiB limit: vit_h's encoder keeps its weights beside the graph


def _segment_anything():
    """Import segment_anything (its package init wants torchvision for transforms the export does not use)."""
    from opennerf_core.export.torchvision_shim import import_with_torchvision

    try:
        import_with_torchvision("segment_anything")
    except ImportError as exc:
        raise ImportError(f"exporting SAM needs segment-anything (requirements/models-sam.txt): {exc}") from None
    build = importlib.import_module("segment_anything.build_sam")
    onnx_utils = importlib.import_module("segment_anything.utils.onnx")
    return build, onnx_utils


def _timm_stub() -> None:
    """MobileSAM's TinyViT imports four helpers from timm (which needs torchvision); serve equivalents when absent.

    Only for building the module: DropPath is the identity at inference and the rest are plain helpers.
    """
    try:
        importlib.import_module("timm.models.layers")
        return
    except Exception:  # timm missing, or present without a working torchvision
        for name in [n for n in sys.modules if n == "timm" or n.startswith("timm.")]:
            del sys.modules[name]
    import torch

    class DropPath(torch.nn.Module):
        def __init__(self, drop_prob: float = 0.0) -> None:
            super().__init__()
            self.drop_prob = drop_prob

        def forward(self, x):
            return x

    layers = types.ModuleType("timm.models.layers")
    layers.DropPath = DropPath
    layers.to_2tuple = lambda x: tuple(x) if isinstance(x, (tuple, list)) else (x, x)
    layers.trunc_normal_ = torch.nn.init.trunc_normal_
    registry = types.ModuleType("timm.models.registry")
    registry.register_model = lambda fn: fn
    models = types.ModuleType("timm.models")
    models.layers, models.registry = layers, registry
    timm = types.ModuleType("timm")
    timm.models = models
    sys.modules.update({"timm": timm, "timm.models": models, "timm.models.layers": layers,
                        "timm.models.registry": registry})


def _build_mobile_sam():
    from opennerf_core.export.torchvision_shim import import_with_torchvision

    _timm_stub()
    try:
        import_with_torchvision("mobile_sam")
    except ImportError as exc:
        raise ImportError(f"exporting MobileSAM needs mobile_sam (requirements/models-sam.txt): {exc}") from None
    return importlib.import_module("mobile_sam.build_sam").build_sam_vit_t(checkpoint=None)


def build_sam_model(variant: str, checkpoint: str | Path | None = None):
    """Build SAM ``variant`` (one of :data:`SAM_VARIANTS`) in eval mode; random weights when ``checkpoint`` is None."""
    import torch

    if variant not in SAM_VARIANTS:
        raise ValueError(f"SAM variant {variant!r}: expected one of {', '.join(SAM_VARIANTS)}")
    if variant == "mobile":
        sam = _build_mobile_sam()
    else:
        build, _ = _segment_anything()
        sam = build.sam_model_registry[variant](checkpoint=None)
    if checkpoint is not None:
        path = Path(checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"SAM checkpoint {path}: no such file (expected a {variant} state dict .pth)")
        state = torch.load(path, map_location="cpu", weights_only=True)
        try:
            sam.load_state_dict(state)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise ValueError(f"SAM checkpoint {path} does not fit the {variant} architecture: {first}") from None
    return sam.eval()


def _encoder_module(sam):
    import torch

    class SamEncoderOnnx(torch.nn.Module):
        """input_image [1, 3, 1024, 1024] (normalised, padded) -> image_embeddings [1, 256, 64, 64]."""

        def __init__(self) -> None:
            super().__init__()
            self.image_encoder = sam.image_encoder

        def forward(self, input_image):
            return self.image_encoder(input_image)

    return SamEncoderOnnx().eval()


def _decoder_module(sam):
    import torch
    from torch.nn import functional as F

    _, onnx_utils = _segment_anything()

    class SamDecoderOnnx(onnx_utils.SamOnnxModel):
        def mask_postprocessing(self, masks, orig_im_size):
            masks = F.interpolate(masks, size=(self.img_size, self.img_size), mode="bilinear", align_corners=False)
            # tensor-valued slice ends trace as graph inputs, so any image aspect ratio crops correctly
            prepadded = self.resize_longest_image_size(orig_im_size, self.img_size)
            masks = masks[..., : prepadded[0], : prepadded[1]]
            size = orig_im_size.to(torch.int64)
            return F.interpolate(masks, size=(size[0], size[1]), mode="bilinear", align_corners=False)

    return SamDecoderOnnx(sam, return_single_mask=False).eval()


def decoder_dummy_inputs() -> dict[str, Any]:
    """Inputs used for tracing the decoder (a landscape size unlike 4:3, so a frozen crop would show in tests)."""
    import torch

    g = torch.Generator().manual_seed(0)
    return {
        "image_embeddings": torch.randn(1, 256, 64, 64, generator=g),
        "point_coords": torch.randint(0, 1024, (2, 5, 2), generator=g).float(),
        "point_labels": torch.randint(0, 4, (2, 5), generator=g).float(),
        "mask_input": torch.randn(1, 1, 256, 256, generator=g),
        "has_mask_input": torch.tensor([1.0]),
        "orig_im_size": torch.tensor([1500.0, 2250.0]),
    }


def _export(module, args: tuple, path: Path, input_names, output_names, dynamic_axes, opset: int) -> None:
    from opennerf_core.export.onnx_export import export_module

    export_module(module, args, path, list(input_names), list(output_names), dynamic_axes, opset)
    n_bytes = sum(p.numel() * p.element_size() for p in module.parameters())
    if n_bytes > _EXTERNAL_DATA_BYTES:
        import onnx

        model = onnx.load(str(path))
        onnx.save(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                  location=path.name + ".data", size_threshold=1024)


def export_sam_model(sam, out_dir: str | Path, prefix: str = "sam", *, config: dict[str, Any] | None = None,
                     opset: int = 17) -> list:
    """Export a built torch ``sam`` as ``<prefix>_encoder.onnx`` and ``<prefix>_decoder.onnx`` in ``out_dir``.

    Returns the manifest entries (:class:`opennerf_core.backends.manifest.ModelEntry`) ``sam_encoder`` and
    ``sam_decoder``: signature read back from the files, sha256, and ``config`` (normalisation, image size, plus
    the given ``config``).
    """
    import torch

    from opennerf_core.backends.manifest import make_entry

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    enc_path, dec_path = out / f"{prefix}_encoder.onnx", out / f"{prefix}_decoder.onnx"
    with torch.no_grad():
        _export(_encoder_module(sam), (torch.zeros(1, 3, SAM_IMAGE_SIZE, SAM_IMAGE_SIZE),), enc_path,
                ENCODER_INPUTS, ENCODER_OUTPUTS, None, opset)
        dummy = decoder_dummy_inputs()
        axes = {name: {0: "num_prompts", 1: "num_points"} for name in ("point_coords", "point_labels")}
        _export(_decoder_module(sam), tuple(dummy.values()), dec_path, DECODER_INPUTS, DECODER_OUTPUTS, axes, opset)
    common = {"image_size": SAM_IMAGE_SIZE, "pixel_mean": list(SAM_PIXEL_MEAN), "pixel_std": list(SAM_PIXEL_STD),
              **(config or {})}
    return [
        make_entry(out, "sam_encoder", enc_path.name, {**common, "embedding_shape": [1, 256, 64, 64]}),
        make_entry(out, "sam_decoder", dec_path.name, {**common, "mask_threshold": float(sam.mask_threshold),
                                                       "num_masks": 4, "batched_prompts": True}),
    ]


def export_sam(out_dir: str | Path, variant: str, checkpoint: str | Path | None = None, *,
               update: bool = True, opset: int = 17) -> list:
    """Build SAM ``variant`` (random weights without ``checkpoint``) and export ``sam_encoder.onnx`` and
    ``sam_decoder.onnx`` to ``out_dir``; returns their manifest entries (see :func:`export_sam_model`), whose config
    records the variant and the weights (``"random"`` or the checkpoint path). With ``update`` they are also merged
    into ``out_dir/manifest.json``."""
    from opennerf_core.backends.manifest import update_manifest

    sam = build_sam_model(variant, checkpoint)
    weights = str(checkpoint) if checkpoint is not None else "random"
    entries = export_sam_model(sam, out_dir, "sam", config={"variant": variant, "weights": weights}, opset=opset)
    if update:
        update_manifest(out_dir, entries, info={"sam": {"variant": variant, "weights": weights}})
    return entries
