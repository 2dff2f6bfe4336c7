"""Region proposers: the OWL detector exported with random weights against its torch model, numpy NMS and box
helpers against brute-force references, SAM's point-grid mode, and one 640x480 frame through proposer -> masks."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from opennerf_core.backends.onnx_proposer import (
    OwlDetectorProposer,
    OwlProposerConfig,
    SamGridConfig,
    SamGridProposer,
    box_iou,
    make_region_proposer,
    masks_to_boxes,
    nms,
    point_grid,
    stability_score,
)
from opennerf_core.types import Frame


def synthetic_frame(h: int = 480, w: int = 640, index: int = 0) -> Frame:
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([xx * 255 // w, yy * 255 // h, np.full_like(xx, 90)], axis=-1).astype(np.uint8)
    rgb[100:260, 80:300] = (200, 40, 40)
    rgb[300:420, 380:600] = (30, 180, 60)
    K = np.array([[500.0, 0, w / 2], [0, 500.0, h / 2], [0, 0, 1]])
    return Frame(index=index, stamp_ns=index, rgb=rgb, K=K, pose_c2w=np.eye(4))


def assert_close(actual, expected, tol=1e-4):
    scale = max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(actual, expected, rtol=tol, atol=tol * scale)


# ------------------------------------------------------------------------------------------------ pure helpers
def brute_nms(boxes, scores, thr):
    keep = []
    for i in np.argsort(-scores, kind="stable"):
        if all(box_iou(boxes[i:i + 1], boxes[j:j + 1])[0, 0] <= thr for j in keep):
            keep.append(i)
    return np.array(keep)


def test_box_iou_and_nms_match_brute_force():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (60, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(5, 40, (60, 2))], axis=1)
    scores = rng.uniform(0, 1, 60)
    assert box_iou(boxes[:1], boxes[:1])[0, 0] == pytest.approx(1.0)
    assert box_iou(np.array([[0, 0, 10, 10.0]]), np.array([[5, 0, 15, 10.0]]))[0, 0] == pytest.approx(1 / 3)
    for thr in (0.3, 0.5, 0.7):
        keep = nms(boxes, scores, thr)
        np.testing.assert_array_equal(keep, brute_nms(boxes, scores, thr))
        iou = box_iou(boxes[keep], boxes[keep])
        assert (iou[~np.eye(len(keep), dtype=bool)] <= thr).all()


def test_masks_to_boxes_and_stability_and_grid():
    masks = np.zeros((3, 20, 30), bool)
    masks[0, 2:5, 7:11] = True
    masks[1, 19, 29] = True
    np.testing.assert_array_equal(masks_to_boxes(masks), [[7, 2, 11, 5], [29, 19, 30, 20], [0, 0, 0, 0]])
    logits = np.full((1, 4, 4), -5.0)
    logits[0, :2] = 5.0  # 8 pixels far above 0
    logits[0, 2, :2] = 0.5  # 2 pixels inside only the loose mask
    assert stability_score(logits, 0.0, 1.0)[0] == pytest.approx(8 / 10)
    grid = point_grid(4)
    assert grid.shape == (16, 2) and grid.min() == pytest.approx(0.125) and grid.max() == pytest.approx(0.875)


# ------------------------------------------------------------------------------------------------ OWL detector
torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("transformers")
needs_vocab = pytest.mark.skipif(importlib.util.find_spec("open_clip") is None, reason="open_clip_torch not installed")

TINY_OWL = dict(
    text_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2),
    vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                       image_size=128, patch_size=16),
    projection_dim=32,
)


@pytest.fixture(scope="module", params=["owlv2", "owlvit"])
def owl_dir(request, tmp_path_factory):
    if importlib.util.find_spec("open_clip") is None:
        pytest.skip("open_clip_torch not installed (CLIP BPE vocabulary)")
    from opennerf_core.export.proposer import build_detector, export_detector

    out = tmp_path_factory.mktemp(request.param)
    torch.manual_seed(0)
    export_detector(out, request.param, **TINY_OWL)
    torch.manual_seed(0)
    model = build_detector(request.param, **TINY_OWL)  # same seed: the exported weights
    return request.param, out, model


@needs_vocab
def test_detector_onnx_matches_torch(owl_dir):
    variant, out, model = owl_dir
    prompts = ("a red box", "a green box", "a remote control")
    proposer = OwlDetectorProposer(out, OwlProposerConfig(object_prompts=prompts, providers=("CPUExecutionProvider",)))
    frame = synthetic_frame()
    from opennerf_core.backends.onnx_proposer import owl_preprocess, owl_scores

    cfg = proposer.image_config
    pixels, _ = owl_preprocess(frame.rgb, cfg["image_size"], cfg["mean"], cfg["std"], cfg["pad_square"])
    text = proposer.text_embeddings(prompts)
    ids = proposer._tokenizer(list(prompts))
    with torch.no_grad():
        ref = model(input_ids=torch.from_numpy(ids), pixel_values=torch.from_numpy(pixels),
                    attention_mask=torch.from_numpy((ids > 0).astype(np.int64)))
    out_img = proposer.image_outputs(frame)
    scores = owl_scores(out_img["class_embeds"], out_img["logit_shift"], out_img["logit_scale"], text)
    assert scores.shape == (64, 3) and scores.dtype == np.float32
    assert_close(scores, torch.sigmoid(ref.logits[0]).numpy())
    assert_close(out_img["pred_boxes"], ref.pred_boxes[0].numpy())
    if variant == "owlv2":
        assert_close(out_img["objectness_logits"], ref.objectness_logits[0].numpy())
    assert cfg["pad_square"] is (variant == "owlv2")


@needs_vocab
def test_detector_proposals_per_level(owl_dir):
    variant, out, _ = owl_dir
    config = OwlProposerConfig(score_threshold=0.0, nms_iou=0.5, max_proposals=20, min_box_area=0.0,
                               providers=("CPUExecutionProvider",))
    proposer = make_region_proposer(out, **config.__dict__)
    assert isinstance(proposer, OwlDetectorProposer)
    frame = synthetic_frame()
    objects = proposer.propose(frame, "object")
    parts = proposer.propose(frame, "part")
    assert proposer.image_runs == 1  # both levels share one image-graph run
    assert proposer.prompts_for("object") == (() if variant == "owlv2" else ("an object",))
    for boxes in (objects, parts):
        assert boxes.dtype == np.float32 and boxes.ndim == 2 and boxes.shape[1] == 4 and 0 < len(boxes) <= 20
        assert (boxes[:, :2] >= 0).all() and (boxes[:, 2] <= 640).all() and (boxes[:, 3] <= 480).all()
        iou = box_iou(boxes, boxes)
        assert (iou[~np.eye(len(boxes), dtype=bool)] <= 0.5 + 1e-6).all()
    with pytest.raises(ValueError, match="background"):
        proposer.propose(frame, "background")


# ------------------------------------------------------------------------------------------------ SAM point grid
@pytest.fixture(scope="module")
def tiny_sam(tmp_path_factory):
    if importlib.util.find_spec("segment_anything") is None:
        pytest.skip("segment-anything not installed")
    from opennerf_core.backends.manifest import update_manifest
    from opennerf_core.export import sam as sam_export

    build, _ = sam_export._segment_anything()
    torch.manual_seed(0)
    # a valid SAM with a narrow, shallow ViT: SAM's decoder and geometry, a fraction of the encoder cost
    sam = build._build_sam(encoder_embed_dim=32, encoder_depth=2, encoder_num_heads=2, encoder_global_attn_indexes=[1])
    out = tmp_path_factory.mktemp("tiny_sam")
    update_manifest(out, sam_export.export_sam_model(sam, out, "sam", config={"variant": "tiny", "weights": "random"}))
    return out


def test_sam_grid_proposals_then_masks(tiny_sam):
    from opennerf_core.backends.onnx_sam import SamOnnxConfig

    sam = SamOnnxConfig.from_models_dir(tiny_sam, providers=("CPUExecutionProvider",)).setup()
    grid = SamGridConfig(points_per_side=4, pred_iou_thresh=-np.inf, stability_score_thresh=0.0,
                         min_mask_area_frac=0.0, box_nms_thresh=0.7)
    proposer = make_region_proposer(tiny_sam, sam=sam, **grid.__dict__)
    assert isinstance(proposer, SamGridProposer)
    frame = synthetic_frame()
    cands = proposer.candidates(frame)
    n_obj, n_part = len(cands["object"][0]), len(cands["part"][0])
    assert n_obj <= 16 and n_part <= 32 and n_obj + n_part > 0
    objects, parts = proposer.propose(frame, "object"), proposer.propose(frame, "part")
    for boxes in (objects, parts):
        iou = box_iou(boxes, boxes)
        assert (iou[~np.eye(len(boxes), dtype=bool)] <= 0.7 + 1e-6).all()
    masks = sam.segment(frame, np.concatenate([objects, parts]))
    assert masks.shape == (len(objects) + len(parts), 480, 640) and masks.dtype == bool
    assert sam.encoder_runs == 1  # grid and box prompts reuse one image embedding


def test_sam_grid_filters_drop_everything_at_impossible_thresholds(tiny_sam):
    from opennerf_core.backends.onnx_sam import SamOnnxConfig

    sam = SamOnnxConfig.from_models_dir(tiny_sam, providers=("CPUExecutionProvider",)).setup()
    proposer = SamGridProposer(sam, SamGridConfig(points_per_side=2, pred_iou_thresh=np.inf))
    assert proposer.propose(synthetic_frame(), "object").shape == (0, 4)
