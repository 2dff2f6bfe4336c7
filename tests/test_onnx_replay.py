"""A short replay end to end with the onnx backend: a small open_clip config and MobileSAM with random weights are
exported through ``opennerf models export``, a demo bag is written with ``opennerf make-scene``, and ``opennerf
replay --models DIR`` (and the same through the Python API) runs the whole pipeline - SAM point-grid proposals, SAM
box masks, CLIP crops, dense CLIP background, the geometric tracker, fusion, training, queries.

Random weights give meaningless relevancy: only completion, outputs and finiteness are checked. The SAM encoder
(1024x1024 input whatever the image size) dominates: about 2-3 s per frame on two cores, so the runs are few frames.
"""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
for _module in ("open_clip", "segment_anything", "mobile_sam"):  # their package inits want torchvision: only look
    if importlib.util.find_spec(_module) is None:
        pytest.skip(f"{_module} is not installed (requirements/models*.txt)", allow_module_level=True)

from ros2_opennerf.cli import main  # noqa: E402

TINY_CLIP = {
    "embed_dim": 32,
    "quick_gelu": True,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 32, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 1, "layers": 1},
}
# A 3x3 point grid with SAM's quality filters off: random weights predict low IoU, and a few masks per frame are
# what exercises the tracker and fusion (the default 16x16 grid costs ~30 s per CPU frame).
PROPOSER = {"points_per_side": 3, "pred_iou_thresh": 0.0, "stability_score_thresh": 0.0}


@pytest.fixture(scope="module")
def models_and_bag(tmp_path_factory):
    root = tmp_path_factory.mktemp("onnx_replay")
    config = root / "replay-clip-test.json"
    config.write_text(json.dumps(TINY_CLIP))
    models = root / "models"
    assert main(["models", "export", "--out", str(models), "--clip", f"{config}:random", "--dense-size", "32x48",
                 "--sam", "mobile", "--random-sam", "--tracker", "propagation"]) == 0
    bag = root / "scene.mcap"
    assert main(["make-scene", str(bag), "--frames", "10", "--size", "96x72"]) == 0
    return models, bag


def test_replay_command_with_onnx_models(models_and_bag, tmp_path, capsys):
    models, bag = models_and_bag
    out = tmp_path / "out"
    rc = main(["replay", str(bag), "--models", str(models), "--iters", "5", "--out", str(out), "--quiet",
               "--max-frames", "6", "--holdout-every", "5", "--query", "mug", "--query", "table",
               "--backend-option", f"proposer_options={json.dumps(PROPOSER)}",
               "--backend-option", 'providers=["CPUExecutionProvider"]'])
    assert rc == 0
    text = capsys.readouterr().out
    assert "onnx models 2D backend" in text and "trained 5 steps" in text
    summary = json.loads(text.strip().splitlines()[-1])["summary"]
    assert summary["steps"] == 5 and summary["train_frames"] == 4 and summary["held_out"] == 2
    assert summary["map_blocks"] > 0 and summary["map_mb"] > 0 and summary["evicted_blocks"] == 0
    assert (out / "checkpoint.safetensors").stat().st_size > 0
    clouds = sorted(p.name for p in (out / "clouds").iterdir())
    assert {"mug.ply", "table.ply"} <= set(clouds)
    assert any(n.endswith("_relevancy.png") for n in clouds)
    images = list((out / "images").glob("*.png"))
    assert images, "held-out relevancy images"


def test_replay_through_the_python_api(models_and_bag):
    from opennerf_core.backends.geometric_tracker import GeometricTracker
    from opennerf_core.engine import Engine, EngineConfig
    from ros2_opennerf.frames import BagFrameSource

    models, bag = models_and_bag
    options = {"models_dir": str(models), "proposer_options": PROPOSER, "providers": ["CPUExecutionProvider"]}
    engine = Engine(EngineConfig(backend="onnx", backend_options=options, device="cpu"))
    assert isinstance(engine.backend.tracker, GeometricTracker)
    source = BagFrameSource(bag)
    frames = []
    for frame in source:
        knowledge = engine.add_keyframe(frame)
        assert set(knowledge.rows) == {"object", "part"}
        assert np.isfinite(knowledge.background.astype(np.float32)).all()
        frames.append(frame)
        if len(frames) == 3:
            break
    # The geometric tracker got the masks (and their depth-warped bank) of the 2D stage.
    assert sum(engine.backend.tracker.num_tracks(lv) for lv in ("object", "part")) > 0
    losses = engine.train(3)
    assert engine.step_count == 3 and all(np.isfinite(v) for v in losses.values())
    result = engine.query("a mug", render_image=True)
    assert np.isfinite(result.relevancy).all() and np.isfinite(result.max_relevancy)
    assert result.image is not None and np.isfinite(result.image[~np.isnan(result.image)]).all()
    f = frames[-1]
    view = engine.render_view(f.K, f.pose_c2w, f.width, f.height)
    rel = engine.view_relevancy(view, "a mug", "object")
    assert rel.shape == (f.height, f.width) and np.isfinite(rel).all()
    assert np.isfinite(view["depth"]).all()


def test_replay_with_the_video_segmentation_tracker(models_and_bag, tmp_path, capsys):
    """The option next to the geometric tracker: memory readout over the CLIP dense keys (no extra weights)."""
    from opennerf_core.backends.base import make_backend
    from opennerf_core.backends.propagation_tracker import PropagationTracker

    models, bag = models_and_bag
    backend = make_backend("onnx", models_dir=str(models), tracker="propagation",
                           providers=["CPUExecutionProvider"])
    assert isinstance(backend.tracker, PropagationTracker) and backend.tracker.keys.key == "clip_dense"
    out = tmp_path / "out"
    rc = main(["replay", str(bag), "--models", str(models), "--iters", "3", "--out", str(out), "--quiet",
               "--max-frames", "4", "--query", "mug",
               "--backend-option", f"proposer_options={json.dumps(PROPOSER)}",
               "--backend-option", 'tracker="propagation"',
               "--backend-option", 'providers=["CPUExecutionProvider"]'])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["summary"]
    assert summary["steps"] == 3
