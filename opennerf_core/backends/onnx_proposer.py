"""Region proposals at two granularities ("object", "part") through onnxruntime.

- :class:`OwlDetectorProposer`: the open-vocabulary detector of :mod:`opennerf_core.export.proposer` (OWLv2 or
  OWL-ViT). One image-graph run per frame; each level scores its own vocabulary against it (object level with no
  vocabulary = OWLv2's class-agnostic objectness). Score threshold in numpy, NMS through OpenCV.
- :class:`SamGridProposer`: SAM's automatic point-grid mode (as ``SamAutomaticMaskGenerator``, one crop): a grid of
  single-point prompts, filtered by predicted IoU and stability, boxes from the masks, OpenCV NMS. Per point, the
  largest of SAM's three multimask outputs is the object-level candidate and the two smaller ones part-level.
  It needs no model besides SAM, so it is the fallback when a models directory has no detector.

Both cache their per-frame work, so asking for the second level of a frame costs only the NMS.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opennerf_core.backends.base import RegionProposer
from opennerf_core.backends.manifest import TensorSpec, load_manifest, register_required_signature
from opennerf_core.backends.onnx_runtime import OnnxModel
from opennerf_core.imaging import box_area, nms
from opennerf_core.imaging import box_iou as box_iou  # re-exported: the proposer's tests and users import it here
from opennerf_core.types import LEVELS, Frame

register_required_signature(
    "detector_image",
    (TensorSpec("pixel_values", (1, 3, "S", "S")),),
    (TensorSpec("class_embeds", (1, "P", "D")), TensorSpec("logit_shift", (1, "P", 1)),
     TensorSpec("logit_scale", (1, "P", 1)), TensorSpec("pred_boxes", (1, "P", 4)),
     TensorSpec("objectness_logits", (1, "P"))),
)
register_required_signature(
    "detector_text",
    (TensorSpec("input_ids", ("N", "L"), "int64"), TensorSpec("attention_mask", ("N", "L"), "int64")),
    (TensorSpec("text_embeds", ("N", "D")),),
)


# ---------------------------------------------------------------------------------------------------- box helpers
def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """``masks`` [N, H, W] bool -> [N, 4] float32 x0, y0, x1, y1 with x1, y1 exclusive (zeros for empty masks)."""
    out = np.zeros((len(masks), 4), np.float32)
    rows, cols = masks.any(axis=2), masks.any(axis=1)  # [N, H], [N, W]
    for i in range(len(masks)):
        ys, xs = np.flatnonzero(rows[i]), np.flatnonzero(cols[i])
        if len(ys):
            out[i] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
    return out


def stability_score(logits: np.ndarray, threshold: float, offset: float) -> np.ndarray:
    """SAM's stability: IoU of the masks at ``threshold + offset`` and ``threshold - offset``; [..., H, W] -> [...]."""
    inter = (logits > threshold + offset).sum(axis=(-1, -2), dtype=np.int64)
    union = (logits > threshold - offset).sum(axis=(-1, -2), dtype=np.int64)
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def point_grid(points_per_side: int) -> np.ndarray:
    """[n*n, 2] points (x, y) in [0, 1], cell centres of an n x n grid (SAM's ``build_point_grid``)."""
    offset = 1.0 / (2 * points_per_side)
    side = np.linspace(offset, 1 - offset, points_per_side)
    xs, ys = np.meshgrid(side, side)
    return np.stack([xs.ravel(), ys.ravel()], axis=-1)


def select_boxes(boxes: np.ndarray, scores: np.ndarray, image_hw: tuple[int, int], score_threshold: float,
                 nms_iou: float, max_boxes: int, min_area: float = 1.0) -> np.ndarray:
    """Clip to the image, drop low scores and tiny boxes, NMS, keep the best ``max_boxes``: [K, 4] float32."""
    h, w = image_hw
    boxes = np.clip(np.asarray(boxes, np.float32).reshape(-1, 4), 0, [w, h, w, h]).astype(np.float32)
    scores = np.asarray(scores, np.float32).reshape(-1)
    ok = (scores >= score_threshold) & (box_area(boxes) >= min_area)
    boxes, scores = boxes[ok], scores[ok]
    keep = nms(boxes, scores, nms_iou)[:max_boxes]
    return boxes[keep]


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function without overflow for large negative logits."""
    return (0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, np.float32)))).astype(np.float32)


def _check_level(level: str) -> None:
    if level not in LEVELS:
        raise ValueError(f"proposal level {level!r}: expected one of {', '.join(LEVELS)}")


# ---------------------------------------------------------------------------------------------------- OWL detector
DEFAULT_PART_PROMPTS = ("a part of an object", "a handle", "a lid", "a leg", "a button", "a knob", "a wheel",
                        "a door", "a drawer", "a screen", "a label", "a cap")
"""Generic part-level vocabulary (OWL has no class-agnostic notion of 'part')."""


@dataclass
class OwlProposerConfig:
    """Settings of :class:`OwlDetectorProposer`."""

    object_prompts: tuple[str, ...] = ()
    """Object-level vocabulary; empty = OWLv2's class-agnostic objectness (OWL-ViT v1 then uses 'an object')."""
    part_prompts: tuple[str, ...] = DEFAULT_PART_PROMPTS
    """Part-level vocabulary."""
    score_threshold: float = 0.1
    """Minimum sigmoid score (best prompt per box, or objectness) of a proposal."""
    nms_iou: float = 0.5
    """Boxes overlapping a better one by more than this IoU are dropped."""
    max_proposals: int = 50
    """Most proposals per frame and level."""
    min_box_area: float = 16.0
    """Smallest box kept, pixels^2."""
    providers: tuple[str, ...] | None = None
    """onnxruntime execution providers; None picks CUDA when available, else CPU."""


def owl_preprocess(rgb: np.ndarray, size: int, mean, std, pad_square: bool) -> tuple[np.ndarray, tuple[float, float]]:
    """``rgb`` [H, W, 3] uint8 -> ``pixel_values`` [1, 3, S, S] and the (x, y) pixel scale of the boxes' unit square.

    OWLv2 pads the image to a square (bottom/right, grey 0.5) before resizing; OWL-ViT v1 resizes directly.
    Resizing is PIL bilinear (OWLv2's processor smooths before its resize: scores differ slightly, not boxes).
    """
    from PIL import Image

    h, w = rgb.shape[:2]
    image = rgb
    if pad_square:
        side = max(h, w)
        image = np.full((side, side, 3), 127, np.uint8)  # 0.5 grey in [0, 1] units, as the processor pads
        image[:h, :w] = rgb
        scale = (float(side), float(side))
    else:
        scale = (float(w), float(h))
    resized = np.asarray(Image.fromarray(image).resize((size, size), Image.Resampling.BILINEAR), np.float32) / 255.0
    pixels = (resized - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return pixels.transpose(2, 0, 1)[None].astype(np.float32), scale


def cxcywh_to_xyxy(boxes: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """[N, 4] cx, cy, w, h in [0, 1] -> [N, 4] pixels x0, y0, x1, y1 (``scale`` = x, y pixels per unit)."""
    cx, cy, bw, bh = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]
    sx, sy = scale
    return np.stack([(cx - bw / 2) * sx, (cy - bh / 2) * sy, (cx + bw / 2) * sx, (cy + bh / 2) * sy], axis=-1)


def owl_scores(class_embeds: np.ndarray, shift: np.ndarray, scale: np.ndarray, text_embeds: np.ndarray) -> np.ndarray:
    """Sigmoid scores [P, Q] of patches against queries, as OWL's class head (text normalised with its +1e-6)."""
    q = text_embeds / (np.linalg.norm(text_embeds, axis=-1, keepdims=True) + 1e-6)
    return sigmoid((class_embeds @ q.T + shift) * scale)


class OwlDetectorProposer(RegionProposer):
    """Open-vocabulary detector boxes; one image-graph run per frame serves both levels."""

    name = "owl_onnx"

    def __init__(self, models_dir: str | Path, config: OwlProposerConfig | None = None) -> None:
        self.manifest = load_manifest(models_dir)
        self.config = config or OwlProposerConfig()
        providers = list(self.config.providers) if self.config.providers else None
        image_entry = self.manifest.entry("detector_image")
        text_entry = self.manifest.entry("detector_text")
        self.image_config = image_entry.config
        self.text_config = text_entry.config
        self.image_model = OnnxModel.from_entry(self.manifest.root, image_entry, providers=providers)
        self.text_model = OnnxModel.from_entry(self.manifest.root, text_entry, providers=providers)
        self._tokenizer = None
        self._text_cache: dict[tuple[str, ...], np.ndarray] = {}
        self._frame_key = None
        self._frame_out = None
        self.image_runs = 0
        """Image-graph runs so far (one per frame)."""

    def text_embeddings(self, prompts: tuple[str, ...]) -> np.ndarray:
        """[Q, D] projected text embeddings of ``prompts`` (cached per vocabulary)."""
        prompts = tuple(prompts)
        if prompts not in self._text_cache:
            if self._tokenizer is None:
                from opennerf_core.backends.onnx_clip import ClipTokenizer

                self._tokenizer = ClipTokenizer(self.manifest.path(self.text_config["vocab_file"]),
                                                int(self.text_config["context_length"]))
            ids = self._tokenizer(list(prompts))
            mask = (ids > 0).astype(np.int64)
            mask[:, 0] = 1
            out = self.text_model.run({"input_ids": ids, "attention_mask": mask}, ["text_embeds"])["text_embeds"]
            self._text_cache[prompts] = out.astype(np.float32)
        return self._text_cache[prompts]

    def image_outputs(self, frame: Frame) -> dict[str, np.ndarray]:
        """The image graph's outputs for ``frame`` (batch axis dropped) plus ``boxes_xyxy`` [P, 4] pixels."""
        key = (frame.index, frame.stamp_ns, frame.rgb.shape, hash(frame.rgb[::37, ::29].tobytes()))
        if key != self._frame_key:
            cfg = self.image_config
            pixels, scale = owl_preprocess(frame.rgb, int(cfg["image_size"]), cfg["mean"], cfg["std"],
                                           bool(cfg["pad_square"]))
            out = {k: v[0] for k, v in self.image_model.run({"pixel_values": pixels}).items()}
            out["boxes_xyxy"] = cxcywh_to_xyxy(out["pred_boxes"], scale)
            self.image_runs += 1
            self._frame_key, self._frame_out = key, out
        return self._frame_out

    def detect(self, frame: Frame, prompts: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every patch's box [P, 4] (pixels), best score [P] and best prompt index [P] (-1: objectness)."""
        out = self.image_outputs(frame)
        if not prompts:
            objectness = sigmoid(out["objectness_logits"])
            return out["boxes_xyxy"], objectness, -np.ones(len(objectness), np.int64)
        scores = owl_scores(out["class_embeds"], out["logit_shift"], out["logit_scale"], self.text_embeddings(prompts))
        return out["boxes_xyxy"], scores.max(axis=1), scores.argmax(axis=1)

    def prompts_for(self, level: str) -> tuple[str, ...]:
        _check_level(level)
        if level == "part":
            return tuple(self.config.part_prompts)
        if self.config.object_prompts:
            return tuple(self.config.object_prompts)
        return () if self.image_config.get("has_objectness", False) else ("an object",)

    def propose(self, frame: Frame, level: str) -> np.ndarray:
        boxes, scores, _ = self.detect(frame, self.prompts_for(level))
        c = self.config
        return select_boxes(boxes, scores, (frame.height, frame.width), c.score_threshold, c.nms_iou,
                            c.max_proposals, c.min_box_area)


# ---------------------------------------------------------------------------------------------------- SAM point grid
@dataclass
class SamGridConfig:
    """Settings of :class:`SamGridProposer` (defaults follow ``SamAutomaticMaskGenerator`` except the grid)."""

    points_per_side: int = 16
    """Grid of n x n point prompts (SAM uses 32: four times the decoder work; 16 keeps a CPU frame at seconds)."""
    pred_iou_thresh: float = 0.88
    """Minimum predicted mask IoU."""
    stability_score_thresh: float = 0.95
    """Minimum stability (computed on the 256x256 logits, where SAM uses the upscaled ones: same threshold)."""
    stability_score_offset: float = 1.0
    """Logit offset of the stability score."""
    box_nms_thresh: float = 0.7
    """NMS IoU between proposals of one level."""
    min_mask_area_frac: float = 0.0005
    """Masks smaller than this fraction of the image are dropped."""
    max_proposals: int = 100
    """Most proposals per frame and level."""


class SamGridProposer(RegionProposer):
    """SAM's automatic point-grid mode on the image embedding that :class:`SamMaskGenerator` caches."""

    name = "sam_grid"

    def __init__(self, sam, config: SamGridConfig | None = None) -> None:
        self.sam = sam
        """The :class:`opennerf_core.backends.onnx_sam.SamMaskGenerator` whose models and cache are used."""
        self.config = config or SamGridConfig()
        self._frame_key = None
        self._levels: dict[str, np.ndarray] = {}

    def candidates(self, frame: Frame) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per level, boxes [N, 4] (pixels, exclusive) and scores [N] of the masks that pass the filters."""
        from opennerf_core.backends.onnx_sam import point_prompts, upscale_logits

        c = self.config
        emb = self.sam.image_embedding(frame)
        h, w = emb.orig_hw
        points = point_grid(c.points_per_side) * np.array([w, h], np.float32)
        coords, labels = point_prompts(points, emb.orig_hw)
        low, iou = self.sam.decode(emb, coords, labels)  # [P, M, 256, 256], [P, M]
        if low.shape[1] == 4:
            low, iou = low[:, 1:], iou[:, 1:]  # SAM's multimask outputs are tokens 1..3
        vh, vw = emb.valid_low_res_hw
        stab = stability_score(low[..., :vh, :vw], self.sam.config.mask_threshold, c.stability_score_offset)
        keep = (iou >= c.pred_iou_thresh) & (stab >= c.stability_score_thresh)  # [P, M]
        boxes = np.zeros((*iou.shape, 4), np.float32)
        areas = np.zeros(iou.shape, np.int64)
        survivors = np.argwhere(keep)  # [S, 2] (point, mask): only these are upscaled to the image
        for start in range(0, len(survivors), 16):
            p, m = survivors[start:start + 16].T
            masks = upscale_logits(low[p, m], emb.matrices) > self.sam.config.mask_threshold  # [s, H, W]
            areas[p, m] = masks.sum(axis=(1, 2))
            boxes[p, m] = masks_to_boxes(masks)
        keep &= areas >= max(1, c.min_mask_area_frac * h * w)
        # per point, the largest surviving mask is the whole object, the smaller ones its parts
        largest = np.where(keep, areas, -1).argmax(axis=1)
        is_object = np.zeros_like(keep)
        is_object[np.arange(len(keep)), largest] = True
        is_object &= keep
        is_part = keep & ~is_object
        score = iou * stab
        return {"object": (boxes[is_object], score[is_object]), "part": (boxes[is_part], score[is_part])}

    def propose(self, frame: Frame, level: str) -> np.ndarray:
        _check_level(level)
        key = (frame.index, frame.stamp_ns, frame.rgb.shape, hash(frame.rgb[::37, ::29].tobytes()))
        if key != self._frame_key:
            c = self.config
            self._levels = {lvl: select_boxes(b, s, (frame.height, frame.width), -np.inf, c.box_nms_thresh,
                                              c.max_proposals) for lvl, (b, s) in self.candidates(frame).items()}
            self._frame_key = key
        return self._levels[level]


def make_region_proposer(models_dir: str | Path, sam=None, kind: str = "auto", **options) -> RegionProposer:
    """The detector when the directory has one (``kind="auto"`` or ``"owl"``), else SAM's point grid on ``sam``
    (a :class:`SamMaskGenerator`; built from the directory when None). ``options`` go to the chosen config."""
    manifest = load_manifest(models_dir)
    if kind not in ("auto", "owl", "sam_grid"):
        raise ValueError(f"proposer kind {kind!r}: expected auto, owl or sam_grid")
    if kind == "owl" or (kind == "auto" and manifest.has("detector_image")):
        return OwlDetectorProposer(models_dir, OwlProposerConfig(**options))
    if sam is None:
        from opennerf_core.backends.onnx_sam import SamOnnxConfig

        sam = SamOnnxConfig.from_models_dir(models_dir).setup()
    return SamGridProposer(sam, SamGridConfig(**options))
