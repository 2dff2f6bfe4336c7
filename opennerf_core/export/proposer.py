"""Export the open-vocabulary detector (OWLv2, or OWL-ViT v1) as two ONNX graphs: image side and text side.

Why OWLv2 (of GroundingDINO, OWLv2/OWL-ViT and YOLO-World):
- its classifier is a dot product between per-patch class embeddings and text embeddings (plus a learned per-patch
  shift and scale), so the image graph runs once per frame and the object-level and part-level vocabularies are
  scored against it in numpy, for any prompts chosen at run time; GroundingDINO fuses text into the image backbone
  (one full run per vocabulary, and its multi-scale deformable attention exports poorly) and YOLO-World needs
  ultralytics and its own CLIP text tower;
- OWLv2 has a class-agnostic objectness head: generic object proposals without any vocabulary;
- ``transformers`` (already a dependency) builds the exact architecture from a config, so tests export it with
  random weights offline; real weights come from the hub (``google/owlv2-base-patch16-ensemble``) or a local
  ``save_pretrained`` directory;
- its tokenizer is CLIP's BPE, which the project already runs without torch (:class:`ClipTokenizer`).

Files (manifest keys ``detector_image`` and ``detector_text``):
- ``detector_image.onnx``: ``pixel_values`` [1, 3, S, S] -> ``class_embeds`` [1, P, D] (L2-normalised),
  ``logit_shift`` [1, P, 1], ``logit_scale`` [1, P, 1] (after ELU + 1), ``pred_boxes`` [1, P, 4] (cx, cy, w, h in
  [0, 1] of the model's square input), ``objectness_logits`` [1, P] (zeros for OWL-ViT v1);
- ``detector_text.onnx``: ``input_ids``, ``attention_mask`` [N, 16] int64 -> ``text_embeds`` [N, D] (projected,
  not normalised); plus the CLIP BPE vocabulary ``clip_bpe_vocab.txt.gz``.
Logits are ``(class_embeds . normalise(text_embeds) + logit_shift) * logit_scale``, as the model's class head.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path
from typing import Any

DETECTOR_VARIANTS: dict[str, dict[str, Any]] = {
    "owlv2": {"hub": "google/owlv2-base-patch16-ensemble", "image_size": 960, "patch_size": 16, "pad_square": True},
    "owlvit": {"hub": "google/owlvit-base-patch32", "image_size": 768, "patch_size": 32, "pad_square": False},
}
"""Known detectors: default hub checkpoint and the input geometry of its image processor."""

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
TEXT_LENGTH = 16
"""OWL's text context (its processor pads every query to 16 tokens)."""
VOCAB_FILE = "clip_bpe_vocab.txt.gz"
IMAGE_OUTPUTS = ["class_embeds", "logit_shift", "logit_scale", "pred_boxes", "objectness_logits"]


def _classes(variant: str):
    import transformers

    if variant == "owlv2":
        return transformers.Owlv2Config, transformers.Owlv2ForObjectDetection
    if variant == "owlvit":
        return transformers.OwlViTConfig, transformers.OwlViTForObjectDetection
    raise ValueError(f"detector variant {variant!r}: expected one of {', '.join(DETECTOR_VARIANTS)}")


def build_detector(variant: str = "owlv2", checkpoint: str | Path | None = None, *,
                   text_config: dict | None = None, vision_config: dict | None = None, projection_dim: int = 512):
    """The torch detector in eval mode: ``checkpoint`` (hub id or ``save_pretrained`` directory) or, when None, the
    variant's architecture with random weights (``text_config`` / ``vision_config`` override sizes, for tests)."""
    config_cls, model_cls = _classes(variant)
    if checkpoint is not None:
        model = model_cls.from_pretrained(str(checkpoint), attn_implementation="eager")
        return model.eval()
    geometry = DETECTOR_VARIANTS[variant]
    vision = {"image_size": geometry["image_size"], "patch_size": geometry["patch_size"], **(vision_config or {})}
    config = config_cls(text_config=dict(text_config or {}), vision_config=vision, projection_dim=projection_dim)
    config._attn_implementation = "eager"  # plain matmul attention: traces the same on every torch version
    return model_cls(config).eval()


def _owl(model):
    return model.owlv2 if hasattr(model, "owlv2") else model.owlvit


def _image_module(model):
    import torch

    class DetectorImageGraph(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, pixel_values):
            feature_map = self.model.image_embedder(pixel_values=pixel_values)[0]  # [1, h, w, C]
            b, h, w, c = feature_map.shape
            feats = feature_map.reshape(b, h * w, c)
            head = self.model.class_head
            embeds = head.dense0(feats)
            embeds = embeds / (torch.linalg.norm(embeds, dim=-1, keepdim=True) + 1e-6)
            shift = head.logit_shift(feats)
            scale = head.elu(head.logit_scale(feats)) + 1
            boxes = self.model.box_predictor(feats, feature_map)
            if hasattr(self.model, "objectness_predictor"):
                objectness = self.model.objectness_predictor(feats)
            else:
                objectness = torch.zeros_like(shift[..., 0])
            return embeds, shift, scale, boxes, objectness

    return DetectorImageGraph().eval()


def _text_module(model):
    import torch

    class DetectorTextGraph(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.owl = _owl(model)

        def forward(self, input_ids, attention_mask):
            pooled = self.owl.text_model(input_ids=input_ids, attention_mask=attention_mask).pooler_output
            return self.owl.text_projection(pooled)

    return DetectorTextGraph().eval()


def _copy_vocab(out: Path) -> None:
    """The CLIP BPE merges that OWL's tokenizer uses (the same file open_clip ships)."""
    if (out / VOCAB_FILE).is_file():
        return
    spec = importlib.util.find_spec("open_clip")  # only the package's data file: no import (it wants torchvision)
    source = Path(next(iter(spec.submodule_search_locations))) / "bpe_simple_vocab_16e6.txt.gz" if spec else None
    if source is None or not source.is_file():
        raise ImportError("exporting the detector needs open_clip_torch (its CLIP BPE vocabulary file)")
    shutil.copyfile(source, out / VOCAB_FILE)


def export_detector_model(model, out_dir: str | Path, *, variant: str, config: dict[str, Any] | None = None,
                          opset: int = 17) -> list:
    """Export a built torch OWL detector to ``detector_image.onnx`` / ``detector_text.onnx`` in ``out_dir``;
    returns their manifest entries (:class:`opennerf_core.backends.manifest.ModelEntry`)."""
    import torch

    from opennerf_core.backends.manifest import make_entry
    from opennerf_core.export.onnx_export import export_module

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _copy_vocab(out)
    vision = model.config.vision_config
    size = int(vision.image_size)
    pixels = torch.zeros(1, 3, size, size)
    export_module(_image_module(model), (pixels,), out / "detector_image.onnx", ["pixel_values"], IMAGE_OUTPUTS)
    ids = torch.zeros(2, TEXT_LENGTH, dtype=torch.int64)
    ids[:, 0], ids[:, 1], ids[:, 2] = 49406, 320, 49407
    mask = (ids > 0).to(torch.int64)
    mask[:, 0] = 1
    export_module(_text_module(model), (ids, mask), out / "detector_text.onnx", ["input_ids", "attention_mask"],
                  ["text_embeds"], {"input_ids": {0: "N"}, "attention_mask": {0: "N"}, "text_embeds": {0: "N"}},
                  opset)
    geometry = DETECTOR_VARIANTS[variant]
    common = {"variant": variant, **(config or {})}
    image_cfg = {**common, "image_size": size, "patch_size": int(vision.patch_size), "mean": list(CLIP_MEAN),
                 "std": list(CLIP_STD), "pad_square": geometry["pad_square"],
                 "has_objectness": hasattr(model, "objectness_predictor")}
    text_cfg = {**common, "context_length": TEXT_LENGTH, "vocab_file": VOCAB_FILE,
                "embedding_dim": int(model.config.projection_dim)}
    return [make_entry(out, "detector_image", "detector_image.onnx", image_cfg),
            make_entry(out, "detector_text", "detector_text.onnx", text_cfg)]


def export_detector(out_dir: str | Path, variant: str = "owlv2", checkpoint: str | Path | None = None, *,
                    update: bool = True, opset: int = 17, **sizes: Any) -> list:
    """Build the detector (random weights without ``checkpoint``), export it to ``out_dir`` and, with ``update``,
    merge its entries and vocabulary into ``manifest.json``. ``sizes`` go to :func:`build_detector` (tests)."""
    from opennerf_core.backends.manifest import sha256_file, update_manifest

    model = build_detector(variant, checkpoint, **sizes)
    weights = str(checkpoint) if checkpoint is not None else "random"
    entries = export_detector_model(model, out_dir, variant=variant, config={"weights": weights}, opset=opset)
    if update:
        update_manifest(out_dir, entries, assets={VOCAB_FILE: sha256_file(Path(out_dir) / VOCAB_FILE)},
                        info={"detector": {"variant": variant, "weights": weights}})
    return entries
