"""``opennerf models export|check`` on a small open_clip architecture (random weights, no download), and the onnx
backend factory on the exported directory (with MobileSAM, when segment-anything and mobile_sam are installed)."""

from __future__ import annotations

import importlib.util
import json
import shutil

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
if importlib.util.find_spec("open_clip") is None:  # importing it needs torchvision or the export shim: only look
    pytest.skip("open_clip_torch is not installed (requirements/models.txt)", allow_module_level=True)

from opennerf_core.backends.base import Backend2D, Tracker, make_backend  # noqa: E402
from opennerf_core.backends.manifest import sha256_file  # noqa: E402
from ros2_opennerf.cli import main  # noqa: E402

TINY_CONFIG = {
    "embed_dim": 32,
    "quick_gelu": True,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 32, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 1, "layers": 1},
}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("models_cli")
    config = root / "cli-clip-test.json"
    config.write_text(json.dumps(TINY_CONFIG))
    out = root / "models"
    rc = main(["models", "export", "--out", str(out), "--clip", f"{config}:random", "--dense-size", "32x48"])
    assert rc == 0
    return out


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_export_writes_the_manifest_and_check_passes(exported, capsys):
    assert {p.name for p in exported.iterdir()} == {
        "manifest.json", "clip_image.onnx", "clip_text.onnx", "clip_dense.onnx", "clip_bpe_vocab.txt.gz"}
    assert main(["models", "check", str(exported)]) == 0
    out = capsys.readouterr().out
    assert "=> OK" in out
    assert "clip_text.onnx: input_ids int64[batch,77] -> text_embeds float32[batch,32]" in out
    assert "random weights" in out  # a test export is flagged


def test_check_names_a_missing_file(exported, tmp_path, capsys):
    models = _copy(exported, tmp_path / "m")
    (models / "clip_dense.onnx").unlink()
    assert main(["models", "check", str(models)]) == 2
    err = capsys.readouterr().err
    assert f"{models / 'clip_dense.onnx'}: model 'clip_dense' file missing" in err


def test_check_names_a_wrong_signature_and_the_expected_one(exported, tmp_path, capsys):
    models = _copy(exported, tmp_path / "m")
    shutil.copy(models / "clip_image.onnx", models / "clip_text.onnx")
    manifest = json.loads((models / "manifest.json").read_text())
    manifest["models"]["clip_text"]["sha256"] = sha256_file(models / "clip_text.onnx")  # only the signature is wrong
    (models / "manifest.json").write_text(json.dumps(manifest))
    assert main(["models", "check", str(models)]) == 2
    out = capsys.readouterr().out
    path = models / "clip_text.onnx"
    assert f"{path}: missing input input_ids int64[N,L]" in out
    assert f"{path}: expected signature for 'clip_text': inputs input_ids int64[N,L]; outputs text_embeds " in out


def test_check_names_a_changed_file_and_a_missing_manifest(exported, tmp_path, capsys):
    models = _copy(exported, tmp_path / "m")
    with open(models / "clip_bpe_vocab.txt.gz", "ab") as fh:
        fh.write(b"x")
    assert main(["models", "check", str(models)]) == 2
    assert "clip_bpe_vocab.txt.gz: sha256 differs from the manifest" in capsys.readouterr().out
    assert main(["models", "check", str(models), "--no-checksums"]) == 0
    capsys.readouterr()
    assert main(["models", "check", str(tmp_path)]) == 2
    assert f"{tmp_path / 'manifest.json'}: no manifest" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--clip", "ViT-B-32"], "give NAME:PRETRAINED"),
        ([], "nothing to export"),
        (["--sam", "vit_b"], "--sam vit_b: give --checkpoint FILE"),
        (["--clip", "no-such-model:random"], "unknown open_clip model 'no-such-model'"),
        (["--clip", "ViT-B-32:random", "--dense-size", "big"], "--dense-size 'big': expected HxW"),
    ],
)
def test_export_usage_errors_are_one_line(tmp_path, capsys, argv, message):
    assert main(["models", "export", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


class _NoTracker(Tracker):
    def track(self, frame, level, masks, embeddings):
        return np.zeros(frame.rgb.shape[:2], np.int32)


def test_onnx_backend_needs_sam_and_names_what_is_missing(exported):
    with pytest.raises(ValueError, match="the onnx backend needs sam_encoder, sam_decoder; export them with"):
        make_backend("onnx", models_dir=str(exported), tracker=_NoTracker())


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mobile_sam") is None or importlib.util.find_spec("segment_anything")
                    is None, reason="MobileSAM export needs segment-anything and mobile_sam")
def test_onnx_backend_on_exported_clip_and_mobile_sam(exported, tmp_path, capsys):
    from opennerf_core.types import Frame

    models = _copy(exported, tmp_path / "m")
    assert main(["models", "export", "--out", str(models), "--sam", "mobile", "--random-sam"]) == 0
    assert main(["models", "check", str(models), "--no-checksums"]) == 0
    backend = make_backend("onnx", models_dir=str(models), tracker=_NoTracker(), proposer="sam_grid",
                           proposer_options={"points_per_side": 4}, providers=["CPUExecutionProvider"])
    assert isinstance(backend, Backend2D) and backend.embedding_dim == 32
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    frame = Frame(index=0, stamp_ns=0, rgb=rgb, K=np.eye(3), pose_c2w=np.eye(4))
    boxes = np.array([[4, 4, 40, 30], [20, 10, 60, 44]], np.float32)
    masks = backend.masks.segment(frame, boxes)
    assert masks.shape == (2, 48, 64) and masks.dtype == bool
    emb = backend.image_encoder.encode_masks(frame, masks)
    assert emb.shape == (2, 32) and emb.dtype == np.float32
    assert backend.pixel_features.extract(frame).shape == (2, 3, 32)
    assert backend.text_encoder.encode_text(["a mug"]).shape == (1, 32)
    assert backend.proposer.propose(frame, "object").shape[1] == 4


def test_check_lists_the_file_and_the_expected_and_actual_sha256(exported, tmp_path, capsys):
    from opennerf_core.backends.manifest import sha256_file

    models = _copy(exported, tmp_path / "m")
    expected = json.loads((models / "manifest.json").read_text())["models"]["clip_text"]["sha256"]
    data = bytearray((models / "clip_text.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte inside the weights
    (models / "clip_text.onnx").write_bytes(bytes(data))
    actual = sha256_file(models / "clip_text.onnx")
    assert main(["models", "check", str(models)]) == 2
    out = capsys.readouterr().out
    assert f"{models / 'clip_text.onnx'}: sha256 differs from the manifest (expected {expected}, actual {actual}" in out


def test_sessions_are_created_only_after_the_checksum_matches(exported, tmp_path, monkeypatch):
    """Every onnxruntime session of a models directory goes through create_session, which checks the manifest's
    sha256 first: a changed file is refused by name and onnxruntime never sees it."""
    import onnxruntime

    from opennerf_core.backends.manifest import ModelChecksumError, verify_checksums
    from opennerf_core.backends.manifest import load_manifest as load
    from opennerf_core.backends.onnx_clip import ClipTextEncoder

    models = _copy(exported, tmp_path / "m")
    sessions = []
    real = onnxruntime.InferenceSession
    monkeypatch.setattr(onnxruntime, "InferenceSession", lambda *a, **k: sessions.append(a[0]) or real(*a, **k))
    assert ClipTextEncoder(load(models)).encode_text(["a mug"]).shape == (1, 32)  # intact: loads
    assert sessions == [str(models / "clip_text.onnx")]
    with open(models / "clip_text.onnx", "ab") as fh:
        fh.write(b"\0")
    sessions.clear()
    with pytest.raises(ModelChecksumError, match=r"not loading clip_text.onnx: .*clip_text.onnx: sha256 differs "
                                                 r"from the manifest \(expected [0-9a-f]{64}, actual [0-9a-f]{64}"):
        ClipTextEncoder(load(models)).encode_text(["a mug"])
    assert sessions == []
    with pytest.raises(ModelChecksumError, match="1 file"):
        verify_checksums(load(models))  # what make_backend("onnx") checks before it builds anything
