"""CLIP through onnxruntime: mask-crop image embeddings, text embeddings and dense (background) features.

Run time needs onnxruntime, numpy, pillow and ``regex`` (``ftfy`` if installed): no torch, no open_clip. The files
and their settings come from a models directory (:mod:`.manifest`, written by ``opennerf models export --clip``).

Crops follow the paper's sub-images: the image is cut along the mask's box (a square around it, widened by a small
margin), pixels outside the mask are blanked (the normalisation mean colour by default, which the model sees as
zero), then resized to the model's input size (its own interpolation) and normalised with its mean/std.
"""

from __future__ import annotations

import gzip
import html
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from opennerf_core.backends.base import ImageEncoder, PixelFeatureExtractor, TextEncoder
from opennerf_core.backends.manifest import REQUIRED_SIGNATURES, Manifest, ModelDirError, load_manifest
from opennerf_core.backends.onnx_runtime import OnnxModel
from opennerf_core.types import Frame

BLANK_MODES = ("mean", "zero")
"""Fill of the pixels outside a mask: the model's mean colour (normalises to 0) or black."""


def l2_normalise(x: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """``x / |x|`` along ``axis`` in float32; all-zero vectors stay zero."""
    x = np.asarray(x, dtype=np.float32)
    norm = np.linalg.norm(x, axis=axis, keepdims=True)
    return (x / np.maximum(norm, eps)).astype(np.float32)


# --- image preprocessing (numpy + pillow) ----------------------------------------------------------------------------

_PIL_FILTERS = {"bicubic": 3, "bilinear": 2, "nearest": 0, "lanczos": 1, "box": 4, "hamming": 5}


@dataclass(frozen=True)
class ImagePreprocess:
    """The model's own resize and normalisation (from the manifest)."""

    size: tuple[int, int]
    """(H, W) of the model input."""
    mean: tuple[float, float, float]
    """Per-channel mean of [0, 1] RGB."""
    std: tuple[float, float, float]
    """Per-channel standard deviation of [0, 1] RGB."""
    interpolation: str = "bicubic"
    """Resize filter (open_clip's name: bicubic, bilinear, ...)."""

    def blank_colour(self, mode: str) -> np.ndarray:
        """[3] uint8 fill colour for ``mode`` in :data:`BLANK_MODES`."""
        if mode == "mean":
            return np.round(np.asarray(self.mean) * 255.0).astype(np.uint8)
        if mode == "zero":
            return np.zeros(3, np.uint8)
        raise ValueError(f"blank={mode!r}: expected one of {', '.join(BLANK_MODES)}")

    def __call__(self, images: list[np.ndarray]) -> np.ndarray:
        """``images`` (each [h, w, 3] uint8 RGB) -> ``[N, 3, H, W] float32`` resized and normalised."""
        from PIL import Image

        if self.interpolation not in _PIL_FILTERS:
            raise ValueError(f"interpolation {self.interpolation!r}: expected one of {', '.join(_PIL_FILTERS)}")
        h, w = self.size
        out = np.empty((len(images), 3, h, w), np.float32)
        mean = np.asarray(self.mean, np.float32)[:, None, None]
        std = np.asarray(self.std, np.float32)[:, None, None]
        for i, img in enumerate(images):
            if img.shape[:2] != (h, w):
                img = np.asarray(Image.fromarray(img).resize((w, h), _PIL_FILTERS[self.interpolation]))
            out[i] = (img.transpose(2, 0, 1).astype(np.float32) / 255.0 - mean) / std
        return out


def square_box(mask: np.ndarray, margin: float) -> tuple[int, int, int] | None:
    """The square ``(x0, y0, side)`` centred on ``mask``'s bounding box, each side widened by ``margin`` times the
    box's longer side; None for an empty mask. The square may extend past the image (that part is blank)."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    side = max(int(np.ceil(max(y1 - y0, x1 - x0) * (1.0 + 2.0 * margin))), 1)
    cy, cx = (y0 + y1) / 2.0, (x0 + x1) / 2.0
    return int(np.floor(cx - side / 2.0)), int(np.floor(cy - side / 2.0)), side


def masked_crop(rgb: np.ndarray, mask: np.ndarray, margin: float, blank: np.ndarray) -> np.ndarray | None:
    """``rgb`` [H, W, 3] uint8, ``mask`` [H, W] bool -> ``[S, S, 3] uint8`` sub-image: the square around the mask
    (:func:`square_box`) with every pixel outside the mask set to ``blank`` [3]; None for an empty mask."""
    box = square_box(mask, margin)
    if box is None:
        return None
    x0, y0, side = box
    h, w = mask.shape
    crop = np.empty((side, side, 3), np.uint8)
    crop[:] = blank
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, w), min(y0 + side, h)
    m = mask[sy0:sy1, sx0:sx1]
    crop[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0][m] = rgb[sy0:sy1, sx0:sx1][m]
    return crop


# --- tokenizer (open_clip's CLIP BPE without torch) ------------------------------------------------------------------

@lru_cache
def _bytes_to_unicode() -> dict[int, str]:
    """CLIP's reversible byte -> printable unicode map (the BPE works on these characters)."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, (chr(c) for c in cs)))


class ClipTokenizer:
    """open_clip's ``SimpleTokenizer`` (the CLIP BPE) re-implemented on numpy, reading the vocabulary that the
    exporter copies from open_clip; tests check it token for token against ``open_clip.tokenize``."""

    def __init__(self, vocab_path: str | Path, context_length: int = 77, clean: str = "lower",
                 sot_token_id: int | None = None, eot_token_id: int | None = None) -> None:
        import regex

        path = Path(vocab_path)
        if not path.is_file():
            raise ModelDirError(f"{path}: CLIP BPE vocabulary missing (export the CLIP model again)")
        merges = gzip.open(path).read().decode("utf-8").split("\n")[1:49152 - 256 - 2 + 1]
        pairs = [tuple(m.split()) for m in merges]
        vocab = list(_bytes_to_unicode().values())
        vocab = vocab + [v + "</w>" for v in vocab] + ["".join(p) for p in pairs] + ["<start_of_text>", "<end_of_text>"]
        self.encoder = {t: i for i, t in enumerate(vocab)}
        self.bpe_ranks = {p: i for i, p in enumerate(pairs)}
        self.sot = self.encoder["<start_of_text>"] if sot_token_id is None else int(sot_token_id)
        self.eot = self.encoder["<end_of_text>"] if eot_token_id is None else int(eot_token_id)
        self.context_length = int(context_length)
        if clean not in ("lower", "whitespace", "canonicalize"):
            raise ValueError(f"tokenizer clean={clean!r}: expected lower, whitespace or canonicalize")
        self.clean = clean
        self.pattern = regex.compile(
            r"""<start_of_text>|<end_of_text>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""",
            regex.IGNORECASE,
        )
        self._cache: dict[str, str] = {"<start_of_text>": "<start_of_text>", "<end_of_text>": "<end_of_text>"}

    def _clean(self, text: str) -> str:
        try:
            import ftfy

            text = ftfy.fix_text(text)
        except ImportError:  # ftfy only repairs mojibake; plain queries are unchanged without it
            pass
        text = html.unescape(html.unescape(text)).strip()
        if self.clean == "canonicalize":
            import string

            text = text.replace("_", " ").translate(str.maketrans("", "", string.punctuation)).lower()
        text = " ".join(text.split()).strip()
        return text.lower() if self.clean == "lower" else text

    def _bpe(self, token: str) -> str:
        if token in self._cache:
            return self._cache[token]
        word = tuple(token[:-1]) + (token[-1] + "</w>",)
        while len(word) > 1:
            pairs = {(a, b) for a, b in zip(word[:-1], word[1:])}
            best = min(pairs, key=lambda p: self.bpe_ranks.get(p, float("inf")))
            if best not in self.bpe_ranks:
                break
            merged, i = [], 0
            while i < len(word):
                if i < len(word) - 1 and (word[i], word[i + 1]) == best:
                    merged.append(word[i] + word[i + 1])
                    i += 2
                else:
                    merged.append(word[i])
                    i += 1
            word = tuple(merged)
        out = " ".join(word)
        self._cache[token] = out
        return out

    def encode(self, text: str) -> list[int]:
        byte_map = _bytes_to_unicode()
        ids = []
        for token in self.pattern.findall(self._clean(text)):
            token = "".join(byte_map[b] for b in token.encode("utf-8"))
            ids.extend(self.encoder[t] for t in self._bpe(token).split(" "))
        return ids

    def __call__(self, texts: list[str]) -> np.ndarray:
        """``texts`` (N) -> ``[N, context_length] int64`` (sot, tokens, eot, zeros; long texts truncated)."""
        out = np.zeros((len(texts), self.context_length), np.int64)
        for i, text in enumerate(texts):
            ids = [self.sot] + self.encode(text) + [self.eot]
            if len(ids) > self.context_length:
                ids = ids[: self.context_length]
                ids[-1] = self.eot
            out[i, : len(ids)] = ids
        return out


# --- the encoders ----------------------------------------------------------------------------------------------------

def _manifest(models_dir: str | Path | Manifest) -> Manifest:
    return models_dir if isinstance(models_dir, Manifest) else load_manifest(models_dir)


def _model(manifest: Manifest, key: str, providers: list[str] | None, threads: int | None) -> OnnxModel:
    entry = manifest.entry(key)
    return OnnxModel.from_entry(manifest.root, entry, REQUIRED_SIGNATURES[key], providers=providers,
                                intra_op_threads=threads)


def _run_batched(model: OnnxModel, name: str, x: np.ndarray, batch_size: int) -> np.ndarray:
    """Run ``model`` on ``x`` [N, ...] in chunks of ``batch_size`` (bounded memory); returns the first output."""
    parts = [next(iter(model.run({name: x[i:i + batch_size]}).values())) for i in range(0, len(x), batch_size)]
    return np.concatenate(parts, axis=0)


class ClipImageEncoder(ImageEncoder):
    """Embeds mask crops with ``clip_image.onnx``; see the module docstring for the crop."""

    name = "clip_onnx"

    def __init__(self, models_dir: str | Path | Manifest, providers: list[str] | None = None, batch_size: int = 16,
                 margin: float = 0.1, blank: str = "mean", intra_op_threads: int | None = None) -> None:
        """``batch_size``: crops per onnxruntime call; ``margin``: widening of the crop square on each side, as a
        fraction of the mask box's longer side; ``blank``: fill outside the mask (:data:`BLANK_MODES`)."""
        manifest = _manifest(models_dir)
        entry = manifest.entry("clip_image")
        cfg = entry.config
        size = int(cfg["image_size"])
        self.preprocess = ImagePreprocess((size, size), tuple(cfg["mean"]), tuple(cfg["std"]),
                                          cfg.get("interpolation", "bicubic"))
        self.embedding_dim = int(cfg["embedding_dim"])
        self.blank = self.preprocess.blank_colour(blank)
        self.margin = float(margin)
        self.batch_size = int(batch_size)
        self.model = _model(manifest, "clip_image", providers, intra_op_threads)

    def load(self) -> ClipImageEncoder:
        self.model.load()
        return self

    def encode_images(self, images: np.ndarray) -> np.ndarray:
        """``images`` [N, 3, S, S] float32 (already resized and normalised) -> ``[N, D]`` L2-normalised."""
        if len(images) == 0:
            return np.zeros((0, self.embedding_dim), np.float32)
        return l2_normalise(_run_batched(self.model, "image", np.ascontiguousarray(images, np.float32),
                                         self.batch_size))

    def encode_crops(self, crops: list[np.ndarray]) -> np.ndarray:
        """``crops`` (each [h, w, 3] uint8 RGB) -> ``[N, D]`` L2-normalised (the model's resize and normalisation)."""
        if not crops:
            return np.zeros((0, self.embedding_dim), np.float32)
        out = [self.encode_images(self.preprocess(crops[i:i + self.batch_size]))
               for i in range(0, len(crops), self.batch_size)]
        return np.concatenate(out, axis=0)

    def encode_masks(self, frame: Frame, masks: np.ndarray) -> np.ndarray:
        """``masks`` [K, H, W] bool -> ``[K, D]`` L2-normalised; an empty mask gets a zero row (nothing to embed,
        and a zero adds nothing when fused)."""
        masks = np.asarray(masks, bool)
        if masks.ndim != 3 or masks.shape[1:] != frame.rgb.shape[:2]:
            raise ValueError(f"masks: expected [K, {frame.height}, {frame.width}] bool, got shape {masks.shape}")
        out = np.zeros((len(masks), self.embedding_dim), np.float32)
        crops = [masked_crop(frame.rgb, m, self.margin, self.blank) for m in masks]
        keep = [i for i, c in enumerate(crops) if c is not None]
        if keep:
            out[keep] = self.encode_crops([crops[i] for i in keep])
        return out


class ClipTextEncoder(TextEncoder):
    """Embeds texts with ``clip_text.onnx`` after tokenising with :class:`ClipTokenizer`."""

    name = "clip_onnx"

    def __init__(self, models_dir: str | Path | Manifest, providers: list[str] | None = None, batch_size: int = 64,
                 intra_op_threads: int | None = None) -> None:
        manifest = _manifest(models_dir)
        cfg = manifest.entry("clip_text").config
        self.embedding_dim = int(cfg["embedding_dim"])
        self.batch_size = int(batch_size)
        self.tokenizer = ClipTokenizer(manifest.path(cfg["vocab_file"]), int(cfg["context_length"]),
                                       cfg.get("clean", "lower"), cfg.get("sot_token_id"), cfg.get("eot_token_id"))
        self.model = _model(manifest, "clip_text", providers, intra_op_threads)

    def load(self) -> ClipTextEncoder:
        self.model.load()
        return self

    def encode_tokens(self, input_ids: np.ndarray) -> np.ndarray:
        """``input_ids`` [N, L] int64 -> ``[N, D]`` L2-normalised."""
        if len(input_ids) == 0:
            return np.zeros((0, self.embedding_dim), np.float32)
        return l2_normalise(_run_batched(self.model, "input_ids", np.asarray(input_ids, np.int64), self.batch_size))

    def encode_text(self, texts: list[str]) -> np.ndarray:
        if isinstance(texts, str):
            raise TypeError("encode_text takes a list of strings, got one str")
        return self.encode_tokens(self.tokenizer(list(texts)))


class ClipDenseFeatures(PixelFeatureExtractor):
    """Per-patch CLIP-space features of the whole frame (``clip_dense.onnx``: MaskCLIP value embeddings).

    The frame is resized to the model's fixed input (H, W) (stretched if its aspect differs: the grid must cover
    the whole image) and normalised; the output grid is ``[H/p, W/p, D]``, L2-normalised.
    """

    name = "maskclip_onnx"
    key = "clip_dense"
    """Manifest entry of the model (a subclass reads another dense model of the same layout)."""
    output = "patch_embeds"
    """Its output tensor."""

    def __init__(self, models_dir: str | Path | Manifest, providers: list[str] | None = None,
                 intra_op_threads: int | None = None) -> None:
        manifest = _manifest(models_dir)
        cfg = manifest.entry(self.key).config
        h, w = (int(v) for v in cfg["input_size"])
        self.preprocess = ImagePreprocess((h, w), tuple(cfg["mean"]), tuple(cfg["std"]),
                                          cfg.get("interpolation", "bicubic"))
        self.embedding_dim = int(cfg["embedding_dim"])
        self.grid = tuple(int(v) for v in cfg.get("grid", (h // cfg["patch_size"], w // cfg["patch_size"])))
        self.model = _model(manifest, self.key, providers, intra_op_threads)

    def load(self) -> ClipDenseFeatures:
        self.model.load()
        return self

    def extract(self, frame: Frame) -> np.ndarray:
        """``frame.rgb`` [H, W, 3] -> ``[h, w, D] float32`` L2-normalised patch features."""
        x = self.preprocess([np.ascontiguousarray(frame.rgb[..., :3])])
        return l2_normalise(self.model.run({"image": x})[self.output][0])
