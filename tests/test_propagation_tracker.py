"""The video-segmentation tracker: its ONNX memory readout against torch and a numpy reference, ids propagated
through the memory, the appearance veto, errors, and association on the generated scene with a stand-in key encoder.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from opennerf_core.types import Frame

pytest.importorskip("onnxruntime")
torch = pytest.importorskip("torch")

H, W = 48, 64


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A models directory with the readout (top_k 5) and the colour+position stand-in keys on a 12x16 grid."""
    from opennerf_core.export.tracker import export_colour_keys, export_tracker

    root = tmp_path_factory.mktemp("tracker_models")
    export_tracker(root, top_k=5, temperature=0.05)
    export_colour_keys(root, input_size=(48, 64), grid=(12, 16))
    return root


def readout_reference(q, m, v, top_k, temperature):
    """Brute force: for each query row, the top_k memory rows by -|q - m|^2, softmax over -|q - m|^2 / T."""
    out = np.zeros((len(q), v.shape[1]))
    for i, row in enumerate(q.astype(np.float64)):
        d = -((m.astype(np.float64) - row) ** 2).sum(axis=1)
        top = np.argsort(-d, kind="stable")[:top_k]
        w = np.exp((d[top] - d[top].max()) / temperature)
        out[i] = (w / w.sum()) @ v[top]
    return out


def test_readout_onnx_matches_torch_and_the_reference(models):
    from opennerf_core.backends.manifest import load_manifest
    from opennerf_core.backends.onnx_runtime import create_session
    from opennerf_core.export.tracker import memory_readout_module

    entry = load_manifest(models).entry("tracker_readout")
    assert entry.config["top_k"] == 5 and entry.config["temperature"] == 0.05
    session = create_session(models / entry.file, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(3)
    for q_n, m_n, t_n, c in ((7, 40, 3, 8), (120, 300, 12, 5)):  # sizes unlike the export's example
        q = rng.normal(size=(q_n, c)).astype(np.float32)
        m = rng.normal(size=(m_n, c)).astype(np.float32)
        v = rng.random((m_n, t_n)).astype(np.float32)
        got = session.run(None, {"query_keys": q, "memory_keys": m, "memory_values": v})[0]
        with torch.no_grad():
            ref = memory_readout_module(5, 0.05)(torch.from_numpy(q), torch.from_numpy(m), torch.from_numpy(v))
        assert got.shape == (q_n, t_n)
        np.testing.assert_allclose(got, ref.numpy(), atol=1e-4)
        np.testing.assert_allclose(got, readout_reference(q, m, v, 5, 0.05), atol=1e-4)


def _scene(offset: int, colours=((220, 30, 30), (30, 200, 40))) -> tuple[Frame, np.ndarray]:
    """Two coloured rectangles on grey, shifted right by ``offset`` pixels; returns the frame and their masks."""
    rgb = np.full((H, W, 3), 110, np.uint8)
    masks = np.zeros((2, H, W), bool)
    for k, (y0, y1, x0, x1) in enumerate(((8, 24, 6, 22), (26, 44, 30, 54))):
        masks[k, y0:y1, x0 + offset: x1 + offset] = True
        rgb[masks[k]] = colours[k]
    return Frame(offset, offset, rgb, np.eye(3), np.eye(4)), masks


def _emb(*vs):
    e = np.asarray(vs, np.float32)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def test_ids_follow_the_objects_and_appearance_vetoes(models):
    from opennerf_core.backends.propagation_tracker import PropagationTracker

    tracker = PropagationTracker(models)
    emb = _emb([1, 0, 0], [0, 1, 0])
    seen = []
    for offset in (0, 2, 4, 6):
        frame, masks = _scene(offset)
        img = tracker.track(frame, "object", masks, emb)
        assert img.shape == (H, W) and img.dtype == np.int32 and (img[~masks.any(0)] == 0).all()
        seen.append((int(img[masks[0]].max()), int(img[masks[1]].max())))
    assert len(set(seen)) == 1 and seen[0][0] != seen[0][1]
    # A third object appears: a new id; the two known ones keep theirs.
    frame, masks = _scene(8)
    third = np.zeros((1, H, W), bool)
    third[0, 30:44, 2:14] = True
    frame.rgb[third[0]] = (40, 40, 230)
    img = tracker.track(frame, "object", np.concatenate([masks, third]), _emb([1, 0, 0], [0, 1, 0], [0, 0, 1]))
    assert (int(img[masks[0]].max()), int(img[masks[1]].max())) == seen[0]
    assert int(img[third[0]].max()) not in seen[0]
    # Same place and colour, clearly different embedding: the appearance check starts a new track.
    frame, masks = _scene(8)
    img = tracker.track(frame, "object", masks, _emb([-1, 0.1, 0], [0, 1, 0]))
    assert int(img[masks[0]].max()) not in seen[0] and int(img[masks[1]].max()) == seen[0][1]
    # Levels have their own memories; reset forgets everything.
    img = tracker.track(frame, "part", masks, emb)
    assert not set(np.unique(img[img > 0]).tolist()) & set(seen[0])
    tracker.reset()
    assert tracker.num_tracks("object") == 0 and tracker.num_tracks("part") == 0


def test_memory_is_bounded(models):
    from opennerf_core.backends.propagation_tracker import PropagationTracker

    tracker = PropagationTracker(models, memory_frames=2)
    for offset in range(5):
        frame, masks = _scene(offset)
        tracker.track(frame, "object", masks, _emb([1, 0], [0, 1]))
    assert len(tracker._levels["object"].memory) == 2


def test_errors_name_the_input(models, tmp_path):
    from opennerf_core.backends.manifest import ModelDirError, load_manifest, save_manifest
    from opennerf_core.backends.propagation_tracker import PropagationTracker

    tracker = PropagationTracker(models)
    frame, masks = _scene(0)
    with pytest.raises(ValueError, match="level must be one of"):
        tracker.track(frame, "scene", masks, _emb([1, 0], [0, 1]))
    with pytest.raises(ValueError, match=r"masks must be \[K, H, W\]"):
        tracker.track(frame, "object", masks[:, :10], _emb([1, 0], [0, 1]))
    with pytest.raises(ValueError, match="embeddings must be"):
        tracker.track(frame, "object", masks, _emb([1, 0]))
    with pytest.raises(ValueError, match="unknown option"):
        PropagationTracker(models, bank=3)
    # A directory without the readout names the export command.
    manifest = load_manifest(models)
    del manifest.models["tracker_readout"]
    manifest.root = tmp_path
    save_manifest(manifest)
    with pytest.raises(ModelDirError, match="--tracker propagation"):
        PropagationTracker(tmp_path)
    # top_k larger than one key grid cannot be read.
    data = json.loads((models / "manifest.json").read_text())
    data["models"]["tracker_readout"]["config"]["top_k"] = 500
    (tmp_path / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(ModelDirError, match="top_k 500 exceeds the 192 cells"):
        PropagationTracker(tmp_path)


def test_association_on_the_generated_scene(tmp_path):
    """Colour+position keys are a stand-in (no trained key encoder offline): they track most objects of the generated
    scene, with more fragmentation than the geometric tracker (bench/bench_tracker.py prints both)."""
    from opennerf_core.backends.propagation_tracker import PropagationTracker
    from opennerf_core.backends.simulated import make_simulated_backend
    from opennerf_core.export.tracker import export_colour_keys, export_tracker
    from opennerf_core.scenes import SceneConfig, generate_frames
    from opennerf_core.tracking_eval import association_scores, frame_masks

    frames, labels = generate_frames(SceneConfig(num_frames=24, width=160, height=120))
    from test_geometric_tracker import UNJUDGED_MASK_FAILURES

    items = frame_masks(list(frames), make_simulated_backend(labels=labels, **UNJUDGED_MASK_FAILURES))
    export_tracker(tmp_path)
    export_colour_keys(tmp_path)
    scores = association_scores(items, PropagationTracker(tmp_path), levels=("object",))
    s = scores["object"]
    print("propagation tracker, object level:", s)
    assert s.gt_pairs > 100
    assert s.precision >= 0.8 and s.recall >= 0.5, s
