"""SAM masks from box (and point) prompts through onnxruntime, in the samexporter / Meta SamOnnxModel format.

Encoder ``input_image`` [1, 3, 1024, 1024] -> ``image_embeddings`` [1, 256, 64, 64]; decoder ``image_embeddings``,
``point_coords``, ``point_labels`` (2 and 3 are box corners), ``mask_input``, ``has_mask_input``, ``orig_im_size`` ->
``masks``, ``iou_predictions``, ``low_res_masks``. Works with vit_h / vit_l / vit_b and MobileSAM exports (the same
signature), with Meta's own decoder export (prompt batch fixed to 1, single or four masks) and with
:mod:`opennerf_core.export.sam`'s (batched prompts, four masks).

SAM's preprocessing (resize the longest side to 1024, pixel mean/std, zero padding) and its mask postprocessing
(bilinear upscaling of the 256x256 logits, crop, resize to the image) run here in numpy: the decoder's own ``masks``
output of Meta's export is cropped with the aspect ratio of its tracing dummy, so ``low_res_masks`` is the output
every export gets right. The image embedding is cached per frame, so both levels and every box reuse one encoder run.
Run time needs only onnxruntime, numpy and Pillow.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opennerf_core.backends.base import MaskGenerator
from opennerf_core.backends.manifest import REQUIRED_SIGNATURES, load_manifest
from opennerf_core.backends.onnx_runtime import OnnxModel
from opennerf_core.types import Frame

SAM_IMAGE_SIZE = 1024
SAM_LOW_RES = 256
SAM_PIXEL_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
SAM_PIXEL_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)

# ---------------------------------------------------------------------------------------------------- numpy helpers
def resized_shape(height: int, width: int, long_side: int = SAM_IMAGE_SIZE) -> tuple[int, int]:
    """SAM's ResizeLongestSide target size (h, w) for an image of ``height`` x ``width``."""
    scale = long_side / max(height, width)
    return int(height * scale + 0.5), int(width * scale + 0.5)


def preprocess_image(rgb: np.ndarray, long_side: int = SAM_IMAGE_SIZE, mean: np.ndarray = SAM_PIXEL_MEAN,
                     std: np.ndarray = SAM_PIXEL_STD) -> np.ndarray:
    """``rgb`` [H, W, 3] uint8 -> ``input_image`` [1, 3, L, L] float32: resized (PIL bilinear, as SAM's
    torchvision resize of a PIL image), normalised, zero-padded bottom/right."""
    from PIL import Image

    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"SAM image: expected [H, W, 3] uint8 RGB, got {rgb.shape} {rgb.dtype}")
    h, w = resized_shape(rgb.shape[0], rgb.shape[1], long_side)
    resized = np.asarray(Image.fromarray(rgb).resize((w, h), resample=Image.Resampling.BILINEAR), dtype=np.float32)
    out = np.zeros((1, 3, long_side, long_side), dtype=np.float32)
    out[0, :, :h, :w] = ((resized - mean) / std).transpose(2, 0, 1)
    return out


def transform_coords(xy: np.ndarray, orig_hw: tuple[int, int], long_side: int = SAM_IMAGE_SIZE) -> np.ndarray:
    """``xy`` [..., 2] pixel coordinates of the original image -> SAM's 1024-space (ResizeLongestSide.apply_coords)."""
    h, w = resized_shape(orig_hw[0], orig_hw[1], long_side)
    out = np.asarray(xy, dtype=np.float32).copy()
    out[..., 0] *= w / orig_hw[1]
    out[..., 1] *= h / orig_hw[0]
    return out


def box_prompts(boxes: np.ndarray, orig_hw: tuple[int, int], pad_point: bool,
                long_side: int = SAM_IMAGE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """``boxes`` [K, 4] x0, y0, x1, y1 (x1, y1 exclusive) -> ``point_coords`` [K, 2|3, 2], ``point_labels`` [K, 2|3].

    Corners are the first and last pixel inside the box (SAM's own boxes are inclusive). ``pad_point`` appends a
    (0, 0) point labelled -1: decoders exported with a single mask output then pick the single-mask token, as Meta's
    notebook does for box-only prompts.
    """
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    corners = np.stack([boxes[:, :2], np.maximum(boxes[:, 2:] - 1.0, boxes[:, :2])], axis=1)  # [K, 2, 2]
    coords = transform_coords(corners, orig_hw, long_side)
    labels = np.tile(np.array([[2.0, 3.0]], dtype=np.float32), (len(boxes), 1))
    if pad_point:
        coords = np.concatenate([coords, np.zeros((len(boxes), 1, 2), np.float32)], axis=1)
        labels = np.concatenate([labels, -np.ones((len(boxes), 1), np.float32)], axis=1)
    return coords, labels


def point_prompts(points: np.ndarray, orig_hw: tuple[int, int],
                  long_side: int = SAM_IMAGE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """``points`` [P, 2] foreground pixels -> one prompt each, with SAM's padding point (as its prompt encoder adds
    when no box is given): ``point_coords`` [P, 2, 2], ``point_labels`` [P, 2]."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 1, 2)
    coords = np.concatenate([transform_coords(points, orig_hw, long_side), np.zeros_like(points)], axis=1)
    labels = np.tile(np.array([[1.0, -1.0]], dtype=np.float32), (len(points), 1))
    return coords, labels


def bilinear_matrix(in_size: int, out_size: int) -> np.ndarray:
    """[out_size, in_size] float64 weights of torch's ``F.interpolate(mode="bilinear", align_corners=False)``
    along one axis (source index clamped at 0, upper neighbour clamped at the edge)."""
    src = (np.arange(out_size) + 0.5) * (in_size / out_size) - 0.5
    src = np.maximum(src, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
    i1 = np.minimum(i0 + 1, in_size - 1)
    frac = src - i0
    m = np.zeros((out_size, in_size))
    np.add.at(m, (np.arange(out_size), i0), 1.0 - frac)
    np.add.at(m, (np.arange(out_size), i1), frac)
    return m


def postprocess_matrices(orig_hw: tuple[int, int], long_side: int = SAM_IMAGE_SIZE,
                         low_res: int = SAM_LOW_RES) -> tuple[np.ndarray, np.ndarray]:
    """Row and column maps ``A_h`` [H, 256], ``A_w`` [W, 256] with ``A_h @ low @ A_w.T`` = SAM's postprocessing
    (upscale 256 -> 1024, crop to the resized image, resize to the original image): linear maps compose."""
    h, w = resized_shape(orig_hw[0], orig_hw[1], long_side)
    up = bilinear_matrix(low_res, long_side)
    a_h = bilinear_matrix(h, orig_hw[0]) @ up[:h]
    a_w = bilinear_matrix(w, orig_hw[1]) @ up[:w]
    return a_h.astype(np.float32), a_w.astype(np.float32)


def upscale_logits(low_res: np.ndarray, matrices: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``low_res`` [..., 256, 256] mask logits -> [..., H, W] logits (see :func:`postprocess_matrices`)."""
    a_h, a_w = matrices
    return np.matmul(np.matmul(a_h, low_res.astype(np.float32)), a_w.T)


@dataclass
class SamImageEmbedding:
    """One frame's encoder output and the sizes the prompts and masks are mapped with."""

    embedding: np.ndarray
    """[1, 256, 64, 64] float32 image embedding."""
    orig_hw: tuple[int, int]
    """Image height and width."""
    matrices: tuple[np.ndarray, np.ndarray] = field(repr=False, default=None)  # type: ignore[assignment]
    """Postprocessing maps for this image size (:func:`postprocess_matrices`)."""

    @property
    def valid_low_res_hw(self) -> tuple[int, int]:
        """Rows and columns of the 256x256 logits that cover the image (the rest is padding)."""
        h, w = resized_shape(*self.orig_hw)
        scale = SAM_LOW_RES / SAM_IMAGE_SIZE
        return int(np.ceil(h * scale)), int(np.ceil(w * scale))


@dataclass
class SamOnnxConfig:
    """Settings of :class:`SamMaskGenerator`."""

    encoder: str
    """Path of the encoder .onnx (``input_image`` -> ``image_embeddings``)."""
    decoder: str
    """Path of the decoder .onnx (prompt encoder + mask decoder, SamOnnxModel format)."""
    providers: tuple[str, ...] | None = None
    """onnxruntime execution providers; None picks CUDA when available, else CPU."""
    mask_threshold: float = 0.0
    """Logit above which a pixel is inside the mask (SAM's ``mask_threshold``)."""
    prompt_batch: int = 16
    """Prompts per decoder call (the full-size logits of a batch are held in memory at once)."""
    cache_frames: int = 2
    """Image embeddings kept, so the object and part levels of a frame reuse one encoder run."""

    def setup(self) -> SamMaskGenerator:
        return SamMaskGenerator(self)

    @classmethod
    def from_models_dir(cls, models_dir: str | Path, **options) -> SamOnnxConfig:
        """The ``sam_encoder`` / ``sam_decoder`` files of a models directory (``manifest.json``)."""
        manifest = load_manifest(models_dir)
        return cls(encoder=str(manifest.path(manifest.entry("sam_encoder").file)),
                   decoder=str(manifest.path(manifest.entry("sam_decoder").file)), **options)


class SamMaskGenerator(MaskGenerator):
    """Box-prompted SAM masks (``segment``), plus point prompts for the automatic point-grid proposer."""

    name = "sam_onnx"

    def __init__(self, config: SamOnnxConfig) -> None:
        self.config = config
        self._encoder = None
        self._decoder = None
        self._batched = False
        self._single_mask = False
        self._cache: OrderedDict[tuple, SamImageEmbedding] = OrderedDict()
        self.encoder_runs = 0
        """Number of encoder runs so far (the cache keeps it at one per frame)."""

    def load(self) -> None:
        """Open both sessions and check their signatures (done on first use otherwise); errors name the file and
        the expected inputs and outputs."""
        if self._encoder is not None:
            return
        providers = list(self.config.providers) if self.config.providers else None
        encoder = OnnxModel(self.config.encoder, *REQUIRED_SIGNATURES["sam_encoder"], providers=providers).load()
        decoder = OnnxModel(self.config.decoder, *REQUIRED_SIGNATURES["sam_decoder"], providers=providers).load()
        specs = {s.name: s.shape for s in decoder.inputs}
        # Meta's export fixes the prompt batch to 1; ours leaves it symbolic
        self._batched = not isinstance(specs["point_coords"][0], int)
        outputs = {s.name: s.shape for s in decoder.outputs}
        self._single_mask = outputs["iou_predictions"][1] == 1
        self._encoder, self._decoder = encoder, decoder

    # -------------------------------------------------------------------------------------------- encoder
    @staticmethod
    def _frame_key(frame: Frame) -> tuple:
        # index/stamp identify a frame; a strided pixel sample guards against reused index numbers
        return frame.index, frame.stamp_ns, frame.rgb.shape, hash(frame.rgb[::37, ::29].tobytes())

    def image_embedding(self, frame: Frame) -> SamImageEmbedding:
        """The frame's image embedding, computed once and cached for the next ``cache_frames`` frames."""
        key = self._frame_key(frame)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        self.load()
        embedding = self._encoder.run({"input_image": preprocess_image(frame.rgb)}, ["image_embeddings"])
        embedding = embedding["image_embeddings"]
        self.encoder_runs += 1
        orig_hw = (frame.height, frame.width)
        entry = SamImageEmbedding(embedding.astype(np.float32), orig_hw, postprocess_matrices(orig_hw))
        self._cache[key] = entry
        while len(self._cache) > max(1, self.config.cache_frames):
            self._cache.popitem(last=False)
        return entry

    # -------------------------------------------------------------------------------------------- decoder
    def decode(self, emb: SamImageEmbedding, coords: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prompts ``coords`` [B, N, 2] (1024-space), ``labels`` [B, N] -> ``low_res_masks`` [B, M, 256, 256] logits
        and ``iou_predictions`` [B, M] (M = 4 or 1, as exported)."""
        self.load()
        step = max(1, self.config.prompt_batch) if self._batched else 1
        lows, ious = [], []
        for start in range(0, len(coords), step):
            feeds = {
                "image_embeddings": emb.embedding,
                "point_coords": np.ascontiguousarray(coords[start:start + step], dtype=np.float32),
                "point_labels": np.ascontiguousarray(labels[start:start + step], dtype=np.float32),
                "mask_input": np.zeros((1, 1, SAM_LOW_RES, SAM_LOW_RES), np.float32),
                "has_mask_input": np.zeros(1, np.float32),
                "orig_im_size": np.array(emb.orig_hw, dtype=np.float32),
            }
            result = self._decoder.run(feeds, ["low_res_masks", "iou_predictions"])
            lows.append(result["low_res_masks"])
            ious.append(result["iou_predictions"])
        if not lows:
            return np.zeros((0, 1, SAM_LOW_RES, SAM_LOW_RES), np.float32), np.zeros((0, 1), np.float32)
        return np.concatenate(lows), np.concatenate(ious)

    def box_logits(self, frame: Frame, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``boxes`` [K, 4] -> single-mask low-res logits [K, 256, 256] and predicted IoU [K]
        (SAM's ``multimask_output=False`` for a box)."""
        self.load()
        emb = self.image_embedding(frame)
        coords, labels = box_prompts(boxes, emb.orig_hw, pad_point=self._single_mask)
        low, iou = self.decode(emb, coords, labels)
        return low[:, 0], iou[:, 0]

    def segment(self, frame: Frame, boxes: np.ndarray) -> np.ndarray:
        """``boxes`` [K, 4] -> ``[K, H, W] bool`` masks (one decoder batch per ``prompt_batch`` boxes)."""
        boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
        out = np.zeros((len(boxes), frame.height, frame.width), dtype=bool)
        if len(boxes) == 0:
            return out
        low, _ = self.box_logits(frame, boxes)
        emb = self.image_embedding(frame)
        step = max(1, self.config.prompt_batch)
        for start in range(0, len(boxes), step):
            out[start:start + step] = upscale_logits(low[start:start + step], emb.matrices) > self.config.mask_threshold
        return out
