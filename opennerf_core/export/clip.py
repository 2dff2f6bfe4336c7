"""Export an open_clip model to three ONNX files and its tokenizer vocabulary.

- ``clip_image.onnx``: ``image`` [N, 3, S, S] (resized, normalised) -> ``image_embeds`` [N, D] (not normalised);
- ``clip_text.onnx``: ``input_ids`` int64 [N, L] (open_clip's BPE tokens) -> ``text_embeds`` [N, D];
- ``clip_dense.onnx``: ``image`` [N, 3, H, W] -> ``patch_embeds`` [N, H/p, W/p, D], MaskCLIP-style per-patch value
  embeddings projected into the joint space (the background level: no extra weights);
- ``clip_bpe_vocab.txt.gz``: the BPE merges that ship with open_clip, so that tokenising needs neither torch nor
  open_clip at run time (:class:`opennerf_core.backends.onnx_clip.ClipTokenizer`).

Default model: ``ViT-B-32-quickgelu`` with the ``laion400m_e32`` weights (the paper's). Any open_clip model name works
for the image and text towers (a path to an open_clip model-config JSON too); the dense tower needs open_clip's own
ViT (``VisionTransformer`` with standard attention blocks). Needs torch and open_clip_torch (requirements/models.txt);
open_clip's torchvision import is served by :mod:`.torchvision_shim` where no working torchvision exists.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from opennerf_core.backends.manifest import ModelEntry, make_entry, sha256_file, update_manifest
from opennerf_core.export.onnx_export import DEFAULT_OPSET, checked_difference, export_module

DEFAULT_MODEL = "ViT-B-32-quickgelu"
DEFAULT_PRETRAINED = "laion400m_e32"
DEFAULT_DENSE_SIZE = (384, 512)
"""(H, W) of the dense tower's input: 4:3 like most robot cameras; 12 x 16 patches for a /32 ViT."""
VOCAB_FILE = "clip_bpe_vocab.txt.gz"
VERIFY_TOLERANCE = 1e-3
"""Export fails when onnxruntime and torch differ by more than this on the trace inputs (the tests ask 1e-4)."""


class ClipExportError(ValueError):
    """The model cannot be exported as asked (unsupported architecture or tokenizer, missing weights)."""


def load_open_clip():
    """The open_clip module (imported with torchvision real or stubbed)."""
    from opennerf_core.export.torchvision_shim import import_with_torchvision

    try:
        return import_with_torchvision("open_clip")
    except ImportError as exc:
        raise ImportError(
            f"exporting CLIP needs open_clip_torch: pip install -r requirements/models.txt ({exc})"
        ) from None


def resolve_model_name(model_name: str) -> str:
    """An open_clip model name; a path to a model-config JSON is registered first and named by its stem."""
    open_clip = load_open_clip()
    path = Path(model_name)
    if path.suffix == ".json":
        if not path.is_file():
            raise ClipExportError(f"open_clip model config {path}: no such file")
        open_clip.add_model_config(path)
        return path.stem
    if model_name not in open_clip.list_models():
        raise ClipExportError(
            f"unknown open_clip model {model_name!r}; e.g. {DEFAULT_MODEL}, ViT-B-16, ViT-L-14 "
            "(all: python -c 'import open_clip; print(open_clip.list_models())'), or a model-config .json"
        )
    return model_name


def build_clip_model(model_name: str = DEFAULT_MODEL, pretrained: str | None = DEFAULT_PRETRAINED,
                     checkpoint: str | Path | None = None, seed: int = 0):
    """The open_clip model in eval mode, fp32, CPU.

    Weights: ``checkpoint`` (a local file) if given, else the ``pretrained`` tag (downloaded from the model hubs,
    online only), else random (``pretrained`` None or ``"random"``; seeded, for tests and benchmarks).
    """
    import torch

    open_clip = load_open_clip()
    name = resolve_model_name(model_name)
    if checkpoint is not None:
        if not Path(checkpoint).is_file():
            raise ClipExportError(f"CLIP checkpoint {checkpoint}: no such file")
        source = str(checkpoint)
    elif pretrained in (None, "", "random"):
        source = None
    else:
        tags = open_clip.list_pretrained_tags_by_model(name)
        if pretrained not in tags:
            raise ClipExportError(f"{name}: no pretrained weights {pretrained!r}; known: {', '.join(tags) or 'none'}")
        source = pretrained
    torch.manual_seed(seed)
    try:
        model = open_clip.create_model(name, pretrained=source, device="cpu", precision="fp32")
    except (OSError, RuntimeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        hint = "" if checkpoint is not None else (
            " (weights download from the model hubs; offline, download them elsewhere and pass the file)"
        )
        raise ClipExportError(f"cannot load {name} weights {source}: {first}{hint}") from None
    return model.eval()


# --- torch modules that are exported ----------------------------------------------------------------------------------

def _towers():
    """The wrapper classes (defined lazily: this module imports without torch)."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    class ImageTower(nn.Module):
        """image [N, 3, S, S] -> image_embeds [N, D] (open_clip's ``encode_image``, unnormalised)."""

        def __init__(self, model) -> None:
            super().__init__()
            self.model = model

        def forward(self, image):
            return self.model.encode_image(image)

    class TextTower(nn.Module):
        """input_ids [N, L] -> text_embeds [N, D] (open_clip's ``encode_text``, unnormalised)."""

        def __init__(self, model) -> None:
            super().__init__()
            self.model = model

        def forward(self, input_ids):
            return self.model.encode_text(input_ids)

    class DenseTower(nn.Module):
        """image [N, 3, H, W] -> patch_embeds [N, H/p, W/p, D]: MaskCLIP's value embeddings.

        All blocks but the last run as usual; of the last, only the value path (ln_1, value projection, output
        projection) is kept, without the query-key attention, the residual and the MLP, which make patch tokens
        collapse to global image content (MaskCLIP, Zhou et al. 2022). Then ln_post and the joint-space projection.
        The positional embedding is resampled (bicubic) to the input grid once, here.
        """

        def __init__(self, visual, grid_hw: tuple[int, int]) -> None:
            super().__init__()
            self.visual = visual
            self.grid_hw = grid_hw
            self.register_buffer("pos_embed", resample_pos_embed(visual.positional_embedding.detach(), grid_hw))

        def forward(self, image):
            v = self.visual
            x = v.conv1(image)  # [N, width, gh, gw]
            n, width = x.shape[0], x.shape[1]
            x = x.reshape(n, width, -1).permute(0, 2, 1)  # [N, gh*gw, width]
            cls = v.class_embedding.reshape(1, 1, width).expand(n, 1, width).to(x.dtype)
            x = torch.cat([cls, x], dim=1) + self.pos_embed.to(x.dtype)
            x = v.ln_pre(x)
            batch_first = getattr(v.transformer, "batch_first", True)
            if not batch_first:
                x = x.transpose(0, 1)
            blocks = list(v.transformer.resblocks)
            for block in blocks[:-1]:
                x = block(x)
            last = blocks[-1]
            d = last.attn.embed_dim
            value = F.linear(last.ln_1(x), last.attn.in_proj_weight[2 * d:], last.attn.in_proj_bias[2 * d:])
            x = last.ls_1(last.attn.out_proj(value))
            if not batch_first:
                x = x.transpose(0, 1)
            tokens = v.ln_post(x[:, 1:])  # drop the class token
            if v.proj is not None:
                tokens = tokens @ v.proj
            return tokens.reshape(n, self.grid_hw[0], self.grid_hw[1], tokens.shape[-1])

    return ImageTower, TextTower, DenseTower


def resample_pos_embed(pos_embed, grid_hw: tuple[int, int]):
    """``pos_embed`` [1 + g*g, C] (class token first) -> [1 + gh*gw, C], the patch part resampled bicubically.

    At the native grid this is the identity (bicubic sampling at pixel centres).
    """
    import torch
    from torch.nn import functional as F

    cls, grid = pos_embed[:1], pos_embed[1:]
    g = int(round(grid.shape[0] ** 0.5))
    if g * g != grid.shape[0]:
        raise ClipExportError(f"positional embedding of {grid.shape[0]} patches is not a square grid")
    if tuple(grid_hw) == (g, g):
        return pos_embed.clone()
    img = grid.reshape(1, g, g, -1).permute(0, 3, 1, 2)
    img = F.interpolate(img, size=tuple(grid_hw), mode="bicubic", align_corners=False)
    return torch.cat([cls, img.permute(0, 2, 3, 1).reshape(-1, grid.shape[1])], dim=0)


def dense_support_problem(model) -> str | None:
    """Why the dense tower cannot be built for ``model`` (None: it can)."""
    open_clip = load_open_clip()
    visual = getattr(model, "visual", None)
    if not isinstance(visual, open_clip.transformer.VisionTransformer):
        return f"the image tower is {type(visual).__name__}, not open_clip's VisionTransformer"
    if getattr(visual, "attn_pool", None) is not None:
        return "the image tower pools with attention (CoCa-style); value embeddings are not defined for it"
    last = visual.transformer.resblocks[-1]
    attn = getattr(last, "attn", None)
    if getattr(attn, "in_proj_weight", None) is None or getattr(attn, "in_proj_bias", None) is None:
        return f"the last block ({type(last).__name__}) has no packed q/k/v projection with bias"
    return None


def tokenizer_config(model_name: str, model) -> dict[str, Any]:
    """Tokenizer settings for the manifest; only open_clip's CLIP BPE tokenizer (most open_clip models) is supported."""
    open_clip = load_open_clip()
    tokenizer = open_clip.get_tokenizer(model_name)
    if type(tokenizer).__name__ != "SimpleTokenizer" or getattr(tokenizer, "reduction_fn", None) is not None:
        raise ClipExportError(
            f"{model_name}: its tokenizer is {type(tokenizer).__name__}; only open_clip's CLIP BPE tokenizer "
            "(SimpleTokenizer) can be exported for torch-free tokenising"
        )
    cleans = {"_clean_lower": "lower", "_clean_whitespace": "whitespace", "_clean_canonicalize": "canonicalize"}
    clean = cleans.get(getattr(tokenizer.clean_fn, "__name__", ""), None)
    if clean is None:
        raise ClipExportError(f"{model_name}: unknown tokenizer text cleaning {tokenizer.clean_fn!r}")
    return {
        "tokenizer": "clip_bpe",
        "context_length": int(tokenizer.context_length or model.context_length),
        "clean": clean,
        "vocab_file": VOCAB_FILE,
        "sot_token_id": int(tokenizer.sot_token_id),
        "eot_token_id": int(tokenizer.eot_token_id),
        "vocab_size": int(tokenizer.vocab_size),
    }


def preprocess_config(model) -> dict[str, Any]:
    open_clip = load_open_clip()
    cfg = open_clip.get_model_preprocess_cfg(model)
    size = cfg.get("size", 224)
    size = tuple(size) if isinstance(size, (tuple, list)) else (int(size), int(size))
    if size[0] != size[1]:
        raise ClipExportError(f"image size {size} is not square; crops are resized to a square")
    return {
        "image_size": int(size[0]),
        "mean": [float(m) for m in cfg.get("mean", open_clip.OPENAI_DATASET_MEAN)],
        "std": [float(s) for s in cfg.get("std", open_clip.OPENAI_DATASET_STD)],
        "interpolation": str(cfg.get("interpolation", "bicubic")),
        "resize_mode": str(cfg.get("resize_mode", "shortest")),
    }


# --- the exporter ----------------------------------------------------------------------------------------------------

def export_clip(
    out_dir: str | Path,
    model_name: str = DEFAULT_MODEL,
    pretrained: str | None = DEFAULT_PRETRAINED,
    checkpoint: str | Path | None = None,
    *,
    model=None,
    dense: bool = True,
    dense_size: tuple[int, int] = DEFAULT_DENSE_SIZE,
    opset: int = DEFAULT_OPSET,
    verify: bool = True,
    seed: int = 0,
) -> list[ModelEntry]:
    """Export open_clip ``model_name`` to ``out_dir`` and record it in ``out_dir/manifest.json``.

    ``model``: an already built open_clip model (tests); otherwise built by :func:`build_clip_model`.
    ``dense``: also export the dense tower at ``dense_size`` (H, W), multiples of the patch size.
    ``verify``: compare onnxruntime with torch on the trace inputs and fail above :data:`VERIFY_TOLERANCE`.
    Returns the manifest entries written (``clip_image``, ``clip_text`` and ``clip_dense``).
    """
    import torch

    open_clip = load_open_clip()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = resolve_model_name(model_name)
    if model is None:
        model = build_clip_model(name, pretrained, checkpoint, seed=seed)
    model = model.eval().float()
    image_tower, text_tower, dense_tower = _towers()
    pre = preprocess_config(model)
    tok = tokenizer_config(name, model)
    with torch.no_grad():
        dim = int(model.encode_text(torch.zeros(1, tok["context_length"], dtype=torch.long)).shape[-1])
    if dense:
        problem = dense_support_problem(model)
        if problem:
            raise ClipExportError(f"{name}: no dense (background) tower: {problem}; export with dense=False")

    generator = torch.Generator().manual_seed(seed)
    s = pre["image_size"]
    entries = []
    checks = {}

    image = torch.randn(2, 3, s, s, generator=generator)
    module = image_tower(model)
    path = export_module(module, (image,), out / "clip_image.onnx", ["image"], ["image_embeds"],
                         {"image": {0: "batch"}, "image_embeds": {0: "batch"}}, opset)
    checks["clip_image"] = _verify(verify, path, module, (image,), ["image"])
    entries.append(make_entry(out, "clip_image", path.name, {**pre, "embedding_dim": dim}))

    ids = _example_tokens(tok, generator)
    module = text_tower(model)
    path = export_module(module, (ids,), out / "clip_text.onnx", ["input_ids"], ["text_embeds"],
                         {"input_ids": {0: "batch"}, "text_embeds": {0: "batch"}}, opset)
    checks["clip_text"] = _verify(verify, path, module, (ids,), ["input_ids"])
    shutil.copyfile(Path(open_clip.tokenizer.default_bpe()), out / VOCAB_FILE)
    entries.append(make_entry(out, "clip_text", path.name, {**tok, "embedding_dim": dim}))

    if dense:
        patch = _patch_size(model)
        h, w = (int(v) for v in dense_size)
        if h % patch or w % patch:
            raise ClipExportError(f"dense_size {h}x{w} must be a multiple of the patch size {patch}")
        module = dense_tower(model.visual, (h // patch, w // patch))
        image = torch.randn(1, 3, h, w, generator=generator)
        path = export_module(module, (image,), out / "clip_dense.onnx", ["image"], ["patch_embeds"],
                             {"image": {0: "batch"}, "patch_embeds": {0: "batch"}}, opset)
        checks["clip_dense"] = _verify(verify, path, module, (image,), ["image"])
        config = {"input_size": [h, w], "grid": [h // patch, w // patch], "patch_size": patch,
                  "mean": pre["mean"], "std": pre["std"], "interpolation": pre["interpolation"],
                  "method": "maskclip_value", "embedding_dim": dim}
        entries.append(make_entry(out, "clip_dense", path.name, config))

    random_weights = checkpoint is None and pretrained in (None, "", "random")
    weights = "checkpoint" if checkpoint is not None else ("random" if random_weights else "pretrained")
    info = {"clip": {
        "model": name, "pretrained": None if weights == "random" else pretrained,
        "checkpoint": str(checkpoint) if checkpoint is not None else None, "weights": weights,
        "open_clip": open_clip.__version__, "torch": torch.__version__, "opset": opset,
        "max_abs_difference_vs_torch": checks,
    }}
    update_manifest(out, entries, assets={VOCAB_FILE: sha256_file(out / VOCAB_FILE)}, info=info)
    return entries


def _verify(verify: bool, path: Path, module, args: tuple, names: list[str]) -> float | None:
    if not verify:
        return None
    return checked_difference(path, module, args, names, VERIFY_TOLERANCE, ClipExportError)


def _example_tokens(tok: dict[str, Any], generator):
    """Two token rows of different lengths (sot, words, eot, zero padding): argmax pooling sees both positions."""
    import torch

    length = tok["context_length"]
    ids = torch.zeros(2, length, dtype=torch.long)
    for row, n in enumerate((5, min(12, length - 2))):
        ids[row, 0] = tok["sot_token_id"]
        ids[row, 1:n + 1] = torch.randint(1, tok["sot_token_id"], (n,), generator=generator)
        ids[row, n + 1] = tok["eot_token_id"]
    return ids


def _patch_size(model) -> int:
    patch = model.visual.patch_size
    patch = patch[0] if isinstance(patch, (tuple, list)) else patch
    return int(patch)
