"""SAM through onnxruntime against the torch model it was exported from (random weights, no download).

MobileSAM (the real TinyViT encoder and SAM's decoder) is exported once per session and serves most tests; vit_b is
exported and checked once (slow: tens of seconds on two cores).
"""

from __future__ import annotations

import hashlib
import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
if importlib.util.find_spec("segment_anything") is None:  # its package init wants torchvision: only look
    pytest.skip("segment-anything is not installed", allow_module_level=True)

from opennerf_core.backends.manifest import update_manifest  # noqa: E402
from opennerf_core.backends.model_check import check_model_dir  # noqa: E402
from opennerf_core.backends.onnx_sam import (  # noqa: E402
    SamOnnxConfig,
    box_prompts,
    postprocess_matrices,
    preprocess_image,
    resized_shape,
    upscale_logits,
)
from opennerf_core.export import sam as sam_export  # noqa: E402
from opennerf_core.types import Frame  # noqa: E402


def synthetic_frame(h: int = 480, w: int = 640, index: int = 0) -> Frame:
    """A 640x480 image with a few flat shapes on a gradient (deterministic)."""
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([xx * 255 // w, yy * 255 // h, np.full_like(xx, 90)], axis=-1).astype(np.uint8)
    rgb[100:260, 80:300] = (200, 40, 40)
    rgb[300:420, 380:600] = (30, 180, 60)
    rr = (yy - 150) ** 2 + (xx - 480) ** 2 < 70**2
    rgb[rr] = (40, 60, 210)
    K = np.array([[500.0, 0, w / 2], [0, 500.0, h / 2], [0, 0, 1]])
    return Frame(index=index, stamp_ns=index * 1000, rgb=rgb, K=K, pose_c2w=np.eye(4))


BOXES = np.array([[80, 100, 300, 260], [380, 300, 600, 420], [410, 80, 550, 220], [0, 0, 640, 480],
                  [200, 150, 420, 380]], dtype=np.float32)


@pytest.fixture(scope="session")
def mobile(tmp_path_factory):
    torch.manual_seed(0)
    sam = sam_export.build_sam_model("mobile")
    out = tmp_path_factory.mktemp("sam_mobile")
    entries = sam_export.export_sam_model(sam, out, "sam_mobile", config={"variant": "mobile", "weights": "random"})
    return sam, out, entries


@pytest.fixture(scope="session")
def generator(mobile):
    _, out, _ = mobile
    gen = SamOnnxConfig(encoder=str(out / "sam_mobile_encoder.onnx"), decoder=str(out / "sam_mobile_decoder.onnx"),
                        providers=("CPUExecutionProvider",)).setup()
    return gen


@pytest.fixture(scope="session")
def frame_and_embedding(generator):
    frame = synthetic_frame()
    return frame, generator.image_embedding(frame)


def torch_box_logits(sam, embedding: np.ndarray, boxes: np.ndarray, orig_hw) -> tuple[np.ndarray, np.ndarray]:
    """SamPredictor.predict_torch(boxes=..., multimask_output=False, return_logits=True) from a given embedding."""
    corners = box_prompts(boxes, orig_hw, pad_point=False)[0].reshape(-1, 4)
    with torch.no_grad():
        sparse, dense = sam.prompt_encoder(points=None, boxes=torch.from_numpy(corners), masks=None)
        low, iou = sam.mask_decoder(image_embeddings=torch.from_numpy(embedding),
                                    image_pe=sam.prompt_encoder.get_dense_pe(), sparse_prompt_embeddings=sparse,
                                    dense_prompt_embeddings=dense, multimask_output=False)
        full = sam.postprocess_masks(low, resized_shape(*orig_hw), orig_hw)
    return full[:, 0].numpy(), iou[:, 0].numpy()


def assert_close(actual, expected, tol=1e-4):
    scale = max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(actual, expected, rtol=tol, atol=tol * scale)


def test_manifest_entries_name_files_and_checksums(mobile):
    _, out, entries = mobile
    assert [e.key for e in entries] == ["sam_encoder", "sam_decoder"]
    for entry in entries:
        path = Path(out) / entry.file
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry.sha256
        assert entry.config["variant"] == "mobile" and entry.config["pixel_std"] == [58.395, 57.12, 57.375]
    assert [(s.name, s.shape) for s in entries[0].inputs] == [("input_image", (1, 3, 1024, 1024))]
    assert [s.name for s in entries[1].outputs] == ["masks", "iou_predictions", "low_res_masks"]
    update_manifest(out, entries)
    report = check_model_dir(out)
    assert report.ok, report.format()
    config = SamOnnxConfig.from_models_dir(out)
    assert config.encoder.endswith("sam_mobile_encoder.onnx") and config.decoder.endswith("sam_mobile_decoder.onnx")


def test_preprocessing_matches_sam_normalise_and_pad(mobile):
    sam, _, _ = mobile
    frame = synthetic_frame()
    ours = preprocess_image(frame.rgb)
    from PIL import Image

    h, w = resized_shape(480, 640)
    assert (h, w) == (768, 1024)
    resized = np.asarray(Image.fromarray(frame.rgb).resize((w, h), Image.Resampling.BILINEAR))
    with torch.no_grad():
        ref = sam.preprocess(torch.from_numpy(resized.copy()).permute(2, 0, 1)[None].float()).numpy()
    assert ours.shape == (1, 3, 1024, 1024) and ours.dtype == np.float32
    assert_close(ours, ref, 1e-5)


@pytest.mark.parametrize("orig_hw", [(480, 640), (640, 480), (97, 333)])
def test_numpy_mask_postprocessing_matches_torch(mobile, orig_hw):
    sam, _, _ = mobile
    low = np.random.default_rng(1).normal(0, 5, (3, 2, 256, 256)).astype(np.float32)
    ours = upscale_logits(low, postprocess_matrices(orig_hw))
    with torch.no_grad():
        ref = sam.postprocess_masks(torch.from_numpy(low), resized_shape(*orig_hw), orig_hw).numpy()
    assert ours.shape == (3, 2, *orig_hw)
    assert_close(ours, ref)


def test_encoder_matches_torch(mobile, generator, frame_and_embedding):
    sam, _, _ = mobile
    frame, emb = frame_and_embedding
    with torch.no_grad():
        ref = sam.image_encoder(torch.from_numpy(preprocess_image(frame.rgb))).numpy()
    assert emb.embedding.shape == (1, 256, 64, 64) and emb.embedding.dtype == np.float32
    assert_close(emb.embedding, ref)


def test_box_masks_match_torch_predictor(mobile, generator, frame_and_embedding):
    sam, _, _ = mobile
    frame, emb = frame_and_embedding
    low, iou = generator.box_logits(frame, BOXES)
    ours = upscale_logits(low, emb.matrices)
    ref, ref_iou = torch_box_logits(sam, emb.embedding, BOXES, (480, 640))
    assert ours.shape == (len(BOXES), 480, 640)
    assert_close(ours, ref)
    assert_close(iou, ref_iou)
    masks = generator.segment(frame, BOXES)
    assert masks.shape == (len(BOXES), 480, 640) and masks.dtype == bool
    decided = np.abs(ref) > 1e-3  # pixels whose sign the tolerance cannot flip
    assert np.array_equal(masks[decided], (ref > 0)[decided])


def test_batched_boxes_equal_one_by_one(mobile, generator, frame_and_embedding):
    _, out, _ = mobile
    frame, _ = frame_and_embedding
    batched = generator.segment(frame, BOXES)
    low_b, iou_b = generator.box_logits(frame, BOXES)
    single = SamOnnxConfig(encoder=generator.config.encoder, decoder=generator.config.decoder,
                           providers=("CPUExecutionProvider",), prompt_batch=1).setup()
    single._cache = generator._cache  # same embedding: this test is about the decoder batch
    low_1, iou_1 = single.box_logits(frame, BOXES)
    assert_close(low_b, low_1)
    assert_close(iou_b, iou_1)
    assert np.array_equal(batched, single.segment(frame, BOXES))
    assert single.encoder_runs == 0


def test_embedding_is_cached_per_frame(generator, frame_and_embedding):
    frame, _ = frame_and_embedding
    runs = generator.encoder_runs
    generator.segment(frame, BOXES[:2])
    generator.segment(frame, BOXES[2:])
    assert generator.encoder_runs == runs
    assert generator.segment(frame, np.zeros((0, 4))).shape == (0, 480, 640)


@pytest.mark.parametrize("orig_hw", [(480, 640), (640, 480)])
def test_graph_masks_output_is_right_for_any_aspect_ratio(generator, frame_and_embedding, orig_hw):
    _, emb = frame_and_embedding
    coords, labels = box_prompts(BOXES[:2], orig_hw, pad_point=False)
    feeds = {"image_embeddings": emb.embedding, "point_coords": coords, "point_labels": labels,
             "mask_input": np.zeros((1, 1, 256, 256), np.float32), "has_mask_input": np.zeros(1, np.float32),
             "orig_im_size": np.array(orig_hw, np.float32)}
    result = generator._decoder.run(feeds, ["masks", "low_res_masks"])
    masks, low = result["masks"], result["low_res_masks"]
    assert masks.shape == (2, 4, *orig_hw)
    assert_close(masks, upscale_logits(low, postprocess_matrices(orig_hw)))


def test_meta_style_decoder_single_mask_unbatched(mobile, generator, frame_and_embedding, tmp_path):
    """Meta's own export: return_single_mask=True and a prompt batch fixed to 1 still works (looped, padded)."""
    sam, out, _ = mobile
    _, onnx_utils = sam_export._segment_anything()
    model = onnx_utils.SamOnnxModel(sam, return_single_mask=True)
    dummy = sam_export.decoder_dummy_inputs()
    dummy["point_coords"], dummy["point_labels"] = dummy["point_coords"][:1], dummy["point_labels"][:1]
    path = tmp_path / "meta_decoder.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, tuple(dummy.values()), str(path), input_names=list(dummy),
                          output_names=["masks", "iou_predictions", "low_res_masks"], opset_version=17,
                          dynamic_axes={"point_coords": {1: "num_points"}, "point_labels": {1: "num_points"}},
                          dynamo=False)
    meta = SamOnnxConfig(encoder=generator.config.encoder, decoder=str(path),
                         providers=("CPUExecutionProvider",)).setup()
    meta._cache = generator._cache
    frame, emb = frame_and_embedding
    low, iou = meta.box_logits(frame, BOXES[:3])
    assert meta._batched is False and low.shape == (3, 256, 256)
    coords, labels = box_prompts(BOXES[:3], (480, 640), pad_point=True)
    with torch.no_grad():
        _, ref_iou, ref_low = model(torch.from_numpy(emb.embedding), torch.from_numpy(coords),
                                    torch.from_numpy(labels), torch.zeros(1, 1, 256, 256), torch.zeros(1),
                                    torch.tensor([480.0, 640.0]))
    assert_close(low, ref_low[:, 0].numpy())
    assert_close(iou, ref_iou[:, 0].numpy())


def test_errors_name_the_file_and_the_expected_signature(generator, tmp_path):
    wrong = SamOnnxConfig(encoder=generator.config.decoder, decoder=generator.config.decoder).setup()
    with pytest.raises(ValueError, match="input_image"):
        wrong.load()
    missing = SamOnnxConfig(encoder=str(tmp_path / "nope.onnx"), decoder=generator.config.decoder).setup()
    with pytest.raises(ValueError, match="nope.onnx"):
        missing.load()
    with pytest.raises(ValueError, match="vit_x"):
        sam_export.build_sam_model("vit_x")
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        sam_export.build_sam_model("vit_b", tmp_path / "missing.pth")


@pytest.mark.slow
def test_vit_b_export_matches_torch(tmp_path_factory):
    """The paper-class architecture (vit_b; vit_h differs only in width/depth) through the same exporter."""
    out = tmp_path_factory.mktemp("sam_vit_b")
    torch.manual_seed(0)
    entries = sam_export.export_sam(out, "vit_b")
    assert {e.config["variant"] for e in entries} == {"vit_b"}
    torch.manual_seed(0)
    sam = sam_export.build_sam_model("vit_b")  # same seed, same random weights
    assert check_model_dir(out).ok
    gen = SamOnnxConfig.from_models_dir(out, providers=("CPUExecutionProvider",)).setup()  # what users load
    frame = synthetic_frame()
    emb = gen.image_embedding(frame)
    with torch.no_grad():
        ref = sam.image_encoder(torch.from_numpy(preprocess_image(frame.rgb))).numpy()
    assert_close(emb.embedding, ref)
    low, _ = gen.box_logits(frame, BOXES[:2])
    ref_logits, _ = torch_box_logits(sam, emb.embedding, BOXES[:2], (480, 640))
    assert_close(upscale_logits(low, emb.matrices), ref_logits)
