"""CLIP through onnxruntime against the open_clip torch model it was exported from (random weights, no download).

A small open_clip config (same code paths as ViT-B-32-quickgelu, 2 layers of width 64) is exported once per session
and serves most tests; the real ViT-B-32-quickgelu architecture is exported once too (slow: ~20 s on two cores).
Everything at run time goes through the loader users use (the encoder classes on a models directory).
"""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
if importlib.util.find_spec("open_clip") is None:  # importing it needs torchvision or the export shim: only look
    pytest.skip("open_clip_torch is not installed (requirements/models.txt)", allow_module_level=True)

from opennerf_core.backends.manifest import load_manifest  # noqa: E402
from opennerf_core.backends.model_check import check_model_dir  # noqa: E402
from opennerf_core.backends.onnx_clip import (  # noqa: E402
    ClipDenseFeatures,
    ClipImageEncoder,
    ClipTextEncoder,
    ClipTokenizer,
    ImagePreprocess,
    masked_crop,
    square_box,
)
from opennerf_core.backends.onnx_runtime import ModelSignatureError  # noqa: E402
from opennerf_core.export.clip import (  # noqa: E402
    _towers,
    build_clip_model,
    export_clip,
    load_open_clip,
    resample_pos_embed,
)
from opennerf_core.types import Frame  # noqa: E402

TINY_CONFIG = {
    "embed_dim": 64,
    "quick_gelu": True,
    "vision_cfg": {"image_size": 64, "layers": 2, "width": 64, "head_width": 32, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
}
TINY_DENSE = (48, 64)
TEXTS = [
    "a photo of a cat",
    "Harry Potter",
    "lava monster!!",
    "café   au lait &amp; naïve",
    "Gucci bag, 3 yellow boxes.",
    "日本語のテキスト",
    "it's the robot's arm",
    "",
    "word " * 100,  # longer than the context: truncated, eot kept
]
ATOL = 1e-4


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """(models dir, torch model) of the small config, exported through the project's exporter."""
    root = tmp_path_factory.mktemp("clip_tiny")
    config = root / "tiny-clip-test.json"
    config.write_text(json.dumps(TINY_CONFIG))
    model = build_clip_model(str(config), None, seed=0)
    export_clip(root / "models", str(config), None, model=model, dense_size=TINY_DENSE)
    return root / "models", model


@pytest.fixture(scope="session")
def vitb32(tmp_path_factory):
    """(models dir, torch model) of the real ViT-B-32-quickgelu architecture with random weights."""
    root = tmp_path_factory.mktemp("clip_vitb32")
    model = build_clip_model("ViT-B-32-quickgelu", None, seed=1)
    export_clip(root, "ViT-B-32-quickgelu", None, model=model, dense_size=(224, 288), verify=False)  # the test compares
    return root, model


def _torch_dense(model, grid, x: np.ndarray) -> np.ndarray:
    _, _, dense_tower = _towers()
    with torch.no_grad():
        out = dense_tower(model.visual, grid).eval()(torch.from_numpy(x)).numpy()
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _frame(rgb: np.ndarray) -> Frame:
    return Frame(index=0, stamp_ns=0, rgb=rgb, K=np.eye(3), pose_c2w=np.eye(4))


# --- preprocessing ----------------------------------------------------------------------------------------------------

def test_square_box_is_centred_and_widened():
    mask = np.zeros((100, 200), bool)
    mask[20:40, 50:90] = True  # 20 x 40 box, centre (70, 30)
    x0, y0, side = square_box(mask, margin=0.25)
    assert side == 60  # 40 * (1 + 2 * 0.25)
    assert (x0 + side / 2, y0 + side / 2) == (70, 30)
    assert square_box(np.zeros((5, 5), bool), 0.1) is None


def test_masked_crop_blanks_outside_the_mask_and_the_image():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    mask = np.zeros((60, 80), bool)
    mask[0:10, 70:80] = True  # in the top-right corner: the square reaches past the image
    mask[5, 75] = False
    blank = np.array([1, 2, 3], np.uint8)
    crop = masked_crop(rgb, mask, margin=0.5, blank=blank)
    x0, y0, side = square_box(mask, 0.5)
    assert crop.shape == (side, side, 3) == (20, 20, 3)
    inside = np.zeros((side, side), bool)
    inside[0 - y0:10 - y0, 70 - x0:80 - x0] = mask[0:10, 70:80]
    np.testing.assert_array_equal(crop[inside], rgb[mask])
    assert (crop[~inside] == blank).all()


def test_preprocess_normalises_with_the_model_mean_and_std():
    pre = ImagePreprocess((8, 8), (0.5, 0.4, 0.3), (0.2, 0.25, 0.5))
    img = np.random.default_rng(1).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    x = pre([img])
    assert x.shape == (1, 3, 8, 8) and x.dtype == np.float32
    expected = (img.astype(np.float32) / 255 - np.array([0.5, 0.4, 0.3])) / np.array([0.2, 0.25, 0.5])
    np.testing.assert_allclose(x[0].transpose(1, 2, 0), expected, atol=1e-6)
    # the mean colour blank is (almost) zero for the model
    flat = np.full((8, 8, 3), pre.blank_colour("mean"), np.uint8)
    assert np.abs(pre([flat])).max() < 0.5 / 255 / 0.2 + 1e-6
    with pytest.raises(ValueError, match="blank='grey'"):
        pre.blank_colour("grey")


def test_preprocess_resizes_with_the_model_interpolation():
    from PIL import Image

    img = np.random.default_rng(2).integers(0, 256, (30, 30, 3), dtype=np.uint8)
    pre = ImagePreprocess((16, 16), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), "bicubic")
    ref = np.asarray(Image.fromarray(img).resize((16, 16), Image.BICUBIC)).astype(np.float32) / 255
    np.testing.assert_allclose(pre([img])[0].transpose(1, 2, 0), ref, atol=1e-6)


def test_resample_pos_embed_is_identity_at_the_native_grid():
    pos = torch.randn(1 + 7 * 7, 16)
    torch.testing.assert_close(resample_pos_embed(pos, (7, 7)), pos)
    assert resample_pos_embed(pos, (5, 9)).shape == (1 + 45, 16)


# --- tokenizer -------------------------------------------------------------------------------------------------------

def test_tokenizer_matches_open_clip(tiny):
    models_dir, _ = tiny
    open_clip = load_open_clip()
    tokenizer = ClipTextEncoder(models_dir).tokenizer
    ids = tokenizer(TEXTS)
    assert ids.dtype == np.int64 and ids.shape == (len(TEXTS), 77)
    np.testing.assert_array_equal(ids, open_clip.tokenize(TEXTS).numpy())
    assert ids[-1, -1] == tokenizer.eot  # truncated, still ends with eot


def test_tokenizer_reports_a_missing_vocabulary(tmp_path):
    with pytest.raises(ValueError, match="vocab.txt.gz: CLIP BPE vocabulary missing"):
        ClipTokenizer(tmp_path / "vocab.txt.gz")


# --- the small config: every path against torch ----------------------------------------------------------------------

def test_image_encoder_matches_torch(tiny):
    models_dir, model = tiny
    encoder = ClipImageEncoder(models_dir, batch_size=8)
    x = np.random.default_rng(3).normal(size=(19, 3, 64, 64)).astype(np.float32)  # 3 onnxruntime batches
    got = encoder.encode_images(x)
    with torch.no_grad():
        ref = model.encode_image(torch.from_numpy(x), normalize=True).numpy()
    assert got.shape == (19, 64) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=ATOL)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)


def test_encode_masks_embeds_blanked_crops(tiny):
    models_dir, model = tiny
    encoder = ClipImageEncoder(models_dir, margin=0.1, blank="mean")
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    masks = np.zeros((3, 120, 160), bool)
    masks[0, 10:50, 20:100] = True
    masks[1, 60:118, 100:158] = rng.random((58, 58)) > 0.3  # ragged mask near the corner
    # masks[2] stays empty
    got = encoder.encode_masks(_frame(rgb), masks)
    assert got.shape == (3, 64) and got.dtype == np.float32
    crops = [masked_crop(rgb, m, 0.1, encoder.blank) for m in masks[:2]]
    x = encoder.preprocess(crops)
    with torch.no_grad():
        ref = model.encode_image(torch.from_numpy(x), normalize=True).numpy()
    np.testing.assert_allclose(got[:2], ref, atol=ATOL)
    np.testing.assert_array_equal(got[2], 0.0)
    # only the pixels inside the mask matter
    other = rgb.copy()
    other[~masks[0]] = 0
    np.testing.assert_allclose(encoder.encode_masks(_frame(other), masks[:1]), got[:1], atol=1e-6)
    with pytest.raises(ValueError, match=r"masks: expected \[K, 120, 160\] bool, got shape \(3, 60, 80\)"):
        encoder.encode_masks(_frame(rgb), masks[:, :60, :80])


def test_text_encoder_matches_torch(tiny):
    models_dir, model = tiny
    open_clip = load_open_clip()
    encoder = ClipTextEncoder(models_dir)
    got = encoder.encode_text(TEXTS)
    with torch.no_grad():
        ref = model.encode_text(open_clip.tokenize(TEXTS), normalize=True).numpy()
    assert got.shape == (len(TEXTS), 64) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=ATOL)
    assert encoder.embedding_dim == ClipImageEncoder(models_dir).embedding_dim == 64
    assert encoder.encode_text([]).shape == (0, 64)


def test_dense_features_match_torch(tiny):
    models_dir, model = tiny
    dense = ClipDenseFeatures(models_dir)
    rgb = np.random.default_rng(5).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    got = dense.extract(_frame(rgb))
    assert got.shape == (3, 4, 64) and got.dtype == np.float32 and dense.grid == (3, 4)
    ref = _torch_dense(model, (3, 4), dense.preprocess([rgb]))[0]
    np.testing.assert_allclose(got, ref, atol=ATOL)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=1e-5)


def test_dense_tower_is_the_value_path_of_open_clips_own_forward(tiny):
    """At the native grid, the dense tower equals: open_clip's forward up to the last block, then that block's
    value projection and output projection only, ln_post and proj (MaskCLIP)."""
    _, model = tiny
    visual = model.visual
    x = torch.randn(2, 3, 64, 64)
    captured = {}
    last = visual.transformer.resblocks[-1]
    handle = last.register_forward_pre_hook(lambda mod, args: captured.setdefault("x", args[0]))
    with torch.no_grad():
        visual(x)
        handle.remove()
        d = last.attn.embed_dim
        w_v, b_v = last.attn.in_proj_weight[2 * d:], last.attn.in_proj_bias[2 * d:]
        value = last.attn.out_proj(last.ln_1(captured["x"]) @ w_v.T + b_v)
        ref = visual.ln_post(value[:, 1:]) @ visual.proj
        _, _, dense_tower = _towers()
        got = dense_tower(visual, (4, 4)).eval()(x)
    torch.testing.assert_close(got, ref.reshape(2, 4, 4, -1), atol=1e-5, rtol=1e-5)


def test_manifest_records_sizes_normalisation_and_checksums(tiny):
    models_dir, _ = tiny
    manifest = load_manifest(models_dir)
    assert set(manifest.models) == {"clip_image", "clip_text", "clip_dense"}
    image = manifest.entry("clip_image")
    assert image.config["image_size"] == 64 and image.config["embedding_dim"] == 64
    assert image.config["mean"] == pytest.approx([0.48145466, 0.4578275, 0.40821073])
    assert [s.describe() for s in image.inputs] == ["image float32[batch,3,64,64]"]
    assert manifest.entry("clip_text").config["context_length"] == 77
    assert manifest.entry("clip_dense").config["input_size"] == list(TINY_DENSE)
    assert len(image.sha256) == 64
    assert manifest.info["clip"]["weights"] == "random"
    report = check_model_dir(models_dir)
    assert report.ok, report.format()
    assert any("random weights" in w for w in report.warnings)


def test_a_wrong_file_is_refused_naming_it_and_the_expected_signature(tiny, tmp_path):
    import shutil

    models_dir, _ = tiny
    for name in ("manifest.json", "clip_bpe_vocab.txt.gz", "clip_image.onnx"):
        shutil.copy(models_dir / name, tmp_path / name)
    shutil.copy(models_dir / "clip_image.onnx", tmp_path / "clip_text.onnx")  # an image tower posing as text
    # Its manifest entry is made to match, so the checksum check (tested in test_models_cli) lets it through to the
    # signature check: a wrong model with a right checksum is still refused by its signature.
    import json

    from opennerf_core.backends.manifest import sha256_file

    manifest = json.loads((tmp_path / "manifest.json").read_text())
    for entry in manifest["models"].values():
        if entry.get("file") == "clip_text.onnx":
            entry["sha256"] = sha256_file(tmp_path / "clip_text.onnx")
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    encoder = ClipTextEncoder(tmp_path)
    with pytest.raises(ModelSignatureError, match=r"clip_text\.onnx: missing input input_ids int64\[N,L\]") as err:
        encoder.encode_text(["a cat"])
    assert "Expected inputs input_ids int64[N,L], outputs text_embeds float32[N,D]" in str(err.value)
    image = ClipImageEncoder(tmp_path)
    with pytest.raises(ModelSignatureError, match=r"clip_image\.onnx: input image dim 2 is 32, expected 64"):
        image.encode_images(np.zeros((1, 3, 32, 64), np.float32))


# --- the real architecture -------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_vit_b32_quickgelu_matches_torch(vitb32):
    models_dir, model = vitb32
    open_clip = load_open_clip()
    rng = np.random.default_rng(6)
    image = ClipImageEncoder(models_dir)
    x = rng.normal(size=(3, 3, 224, 224)).astype(np.float32)
    with torch.no_grad():
        ref_img = model.encode_image(torch.from_numpy(x), normalize=True).numpy()
        ref_txt = model.encode_text(open_clip.tokenize(TEXTS[:4]), normalize=True).numpy()
    got_img = image.encode_images(x)
    assert got_img.shape == (3, 512)
    np.testing.assert_allclose(got_img, ref_img, atol=ATOL)
    np.testing.assert_allclose(ClipTextEncoder(models_dir).encode_text(TEXTS[:4]), ref_txt, atol=ATOL)
    dense = ClipDenseFeatures(models_dir)
    rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    got = dense.extract(_frame(rgb))
    assert got.shape == (7, 9, 512)
    np.testing.assert_allclose(got, _torch_dense(model, (7, 9), dense.preprocess([rgb]))[0], atol=ATOL)
    report = check_model_dir(models_dir)
    assert report.ok, report.format()
