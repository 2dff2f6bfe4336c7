"""Checkpoints are data: a round trip answers identically; crafted pickles never run; every missing key, wrong type,
shape or dtype, truncation and garbage is a named CheckpointError (hypothesis mutates saved files by the thousand);
and a writer killed with SIGKILL at random moments always leaves the previous checkpoint loadable."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import HASH_DIM, REPO, make_fast_backend, tiny_field_config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from opennerf_core.checkpoint import (
    CHECKPOINT_FILENAME,
    CHECKPOINT_FORMAT,
    CheckpointError,
    CheckpointNotFoundError,
    LegacyCheckpointError,
    read_checkpoint,
    write_checkpoint,
)
from opennerf_core.engine import CHECKPOINT_VERSION, Engine, EngineConfig
from opennerf_core.evaluation import held_out_views
from opennerf_core.field import FieldConfig
from opennerf_core.outputs import atomic_write_bytes
from opennerf_core.scenes import SceneConfig, generate_frames
from opennerf_core.training import TrainerConfig

pytestmark = pytest.mark.usefixtures("torch_one_thread")

def fuzz(examples: int) -> settings:
    """``examples`` generated inputs (derandomized: the same on every run; OPENNERF_FUZZ_SCALE multiplies them)."""
    scale = float(os.environ.get("OPENNERF_FUZZ_SCALE", "1"))
    return settings(max_examples=max(1, int(examples * scale)), deadline=None, database=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])




# --- engines ---
@pytest.fixture(scope="module")
def engine(small_scene) -> Engine:
    """The engine of tests/test_engine.py: 5 keyframes of the 80x60 scene, 3 steps, and two stored views."""
    frames, labels = small_scene
    eng = Engine(EngineConfig(field=tiny_field_config(), trainer=TrainerConfig(rays_per_step=256), device="cpu"),
                 backend=make_fast_backend(labels))
    eng.set_labels(labels)
    for f in frames[1:6]:
        eng.add_keyframe(f)
    eng.train(3)
    eng.extra_views = held_out_views(eng, [frames[0], frames[8]])
    return eng


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A very small engine's checkpoint (~200 kB: 2 keyframes of 32x24, a field of 2-channel 4-voxel blocks) that the
    property tests mutate, with the backend that loads it and its reference answer."""
    frames, labels = generate_frames(SceneConfig(num_frames=3, width=32, height=24))
    frames = list(frames)
    field = FieldConfig(resolution=8, color_levels=(8,), embed_levels=(8,), block_voxels=4, color_channels_per_level=2,
                        embed_channels_per_level=2, env_resolution=(2, 4), color_hidden=8)
    # A small map memory cap: it bounds the block index a mutated file may ask for (see _validate_block_map).
    small_map = dataclasses.replace(EngineConfig().map, max_map_memory_mb=64.0)
    eng = Engine(EngineConfig(field=field, trainer=TrainerConfig(rays_per_step=64), device="cpu", cloud_stride=4,
                              map=small_map), backend=make_fast_backend(labels))
    eng.set_labels(labels)
    for f in frames[1:3]:
        eng.add_keyframe(f)
    eng.train(1)
    eng.extra_views = held_out_views(eng, [frames[0]])
    # A floor plane seen within a square, as a map without depth finds one (its features: none of its pixels took
    # its depth here, a zero row): the file then holds every optional part.
    eng.bounding_planes = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
    eng.plane_extents = torch.tensor([[[1.0, 0.0, 3.0], [-1.0, 0.0, 3.0], [0.0, 1.0, 3.0], [0.0, -1.0, 3.0]]])
    path = tmp_path_factory.mktemp("tiny") / CHECKPOINT_FILENAME
    eng.save_checkpoint(str(path))
    backend = make_fast_backend(labels)
    return {"path": path, "bytes": path.read_bytes(), "backend": backend, "state": read_checkpoint(path, 2),
            "answer": answer(Engine.load_checkpoint(str(path), backend=backend))}


def answer(engine: Engine) -> tuple:
    r = engine.query("mug", level="object", render_image=False)
    return r.level_used, r.threshold, r.points.tobytes(), r.relevancy.tobytes()


def load(path, backend) -> Engine:
    return Engine.load_checkpoint(str(path), config_overrides={"device": "cpu"}, backend=backend)


def assert_same_result(a, b):
    assert a.text == b.text and a.level_used == b.level_used
    assert a.threshold == b.threshold and a.max_relevancy == b.max_relevancy
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.colors, b.colors)
    np.testing.assert_array_equal(a.relevancy, b.relevancy)
    assert a.found == b.found and a.score == b.score
    assert (a.box is None) == (b.box is None)  # no box when nothing was found
    if a.box is not None:
        np.testing.assert_array_equal(a.box.center, b.box.center)
    np.testing.assert_array_equal(a.image, b.image)


# --- the round trip ---
def test_round_trip_answers_identically_and_trains_on(engine, small_scene, tmp_path):
    path = tmp_path / "ckpt" / CHECKPOINT_FILENAME
    engine.save_checkpoint(str(path))
    assert [p.name for p in path.parent.iterdir()] == [CHECKPOINT_FILENAME]  # no temp file left
    frames, labels = small_scene
    loaded = load(path, make_fast_backend(labels))
    # The config, with the map's automatic depth limit and frustum range as the saved map resolved them.
    resolved = dataclasses.replace(engine.config.map, max_depth=engine.map.max_depth,
                                   frustum_range=engine.map.frustum_range)
    assert engine.map.max_depth > 0 and engine.config.map.max_depth == 0
    assert loaded.config == dataclasses.replace(engine.config, map=resolved)
    assert (loaded.map.max_depth, loaded.map.frustum_range) == (engine.map.max_depth, engine.map.frustum_range)
    assert loaded.step_count == engine.step_count
    assert loaded.labels.objects == engine.labels.objects and loaded.labels.parts == engine.labels.parts
    for text, level in (("mug", "auto"), ("toy car", "object"), ("wheel", "part"), ("table", "background")):
        assert_same_result(engine.query(text, level=level), loaded.query(text, level=level))
    for level in ("object", "part"):
        np.testing.assert_array_equal(loaded.kb.dense_table(level, HASH_DIM), engine.kb.dense_table(level, HASH_DIM))
    # the views replay stores, and the latest view, with their dtypes
    assert [v["index"] for v in loaded.extra_views] == [0, 8]
    for a, b in zip(loaded.extra_views, engine.extra_views):
        assert a.keys() == b.keys() and (a["width"], a["height"]) == (b["width"], b["height"])
        for key in ("K", "c2w", "rgb"):
            np.testing.assert_array_equal(a[key], b[key])
            assert a[key].dtype == b[key].dtype
    assert isinstance(loaded._latest_view, tuple) and loaded._latest_view[2:4] == engine._latest_view[2:4]
    np.testing.assert_array_equal(loaded._latest_view[4], engine._latest_view[4])
    # A loaded engine keeps training on new keyframes.
    loaded.add_keyframe(frames[10])
    loaded.train_step()
    assert loaded.step_count == engine.step_count + 1


def test_a_field_without_the_background_head_loads_and_chooses_among_its_own_levels(small_scene, tmp_path):
    """A checkpoint whose field has only the object and part heads (its stored config says so) loads: "auto" chooses
    between those two, and a request for the absent background level is refused naming the levels there are."""
    frames, labels = small_scene
    config = EngineConfig(field=tiny_field_config(levels=("object", "part")), trainer=TrainerConfig(rays_per_step=128),
                          device="cpu")
    eng = Engine(config, backend=make_fast_backend(labels))
    eng.set_labels(labels)
    for f in frames[1:3]:
        eng.add_keyframe(f)
    eng.train(2)
    path = tmp_path / CHECKPOINT_FILENAME
    eng.save_checkpoint(str(path))
    assert not any("background" in key for key in read_checkpoint(path, 2)["field"]["state_dict"])
    loaded = load(path, make_fast_backend(labels))
    assert tuple(loaded.config.field.levels) == ("object", "part") and set(loaded.heads()) == {"object", "part"}
    for text in ("mug", "wheel", "table"):
        assert_same_result(eng.query(text), loaded.query(text))
        assert loaded.query(text).level_used in ("object", "part")
    rendered = loaded.render_view(frames[0].K, frames[0].pose_c2w, 40, 30)
    assert loaded.view_relevancy_auto(rendered, "wheel")[1] in ("object", "part")
    with pytest.raises(ValueError, match="expected one of auto, object, part$"):
        loaded.query("table", level="background")


def test_the_file_is_safetensors_with_a_json_header(engine, tmp_path):
    from safetensors import safe_open

    path = tmp_path / CHECKPOINT_FILENAME
    engine.save_checkpoint(str(path))
    with safe_open(str(path), framework="numpy") as f:
        meta = f.metadata()
        names = set(f.keys())
    assert meta["format"] == CHECKPOINT_FORMAT and meta["version"] == str(CHECKPOINT_VERSION) == "2"
    state = json.loads(meta["state"])  # plain JSON: config, labels, counters
    assert state["engine_config"]["device"] == "cpu" and json.loads(state["labels"])["objects"]
    assert state["field"]["state_dict"]["density_grid.weight"] == {"$array": "field/state_dict/density_grid.weight",
                                                                  "kind": "torch"}
    assert {"cloud/points", "cloud/colors", "views/1/rgb", "knowledge/table/object/sums"} <= names
    assert all(n.startswith(("field/", "knowledge/", "cloud/", "views/", "latest_view/")) for n in names)


def test_write_is_atomic_and_durable(tmp_path, monkeypatch):
    """temp file fsynced, then renamed over the target, then the directory fsynced (in that order)."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", "dir" if os.path.isdir(f"/proc/self/fd/{fd}") else "file"))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", Path(dst).name))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    write_checkpoint(tmp_path / "c.safetensors", {"version": 2, "a": np.arange(3)}, 2)
    assert events == [("fsync", "file"), ("replace", "c.safetensors"), ("fsync", "dir")]
    events.clear()
    atomic_write_bytes(tmp_path / "x.bin", b"abc")
    assert events == [("fsync", "file"), ("replace", "x.bin"), ("fsync", "dir")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.safetensors", "x.bin"]
    umask = os.umask(0o022)
    os.umask(umask)
    assert (tmp_path / "c.safetensors").stat().st_mode & 0o777 == 0o666 & ~umask  # as open() creates, not 0600


def test_flatten_keeps_tuples_dollar_keys_and_dtypes(tmp_path):
    state = {"t": (1, np.zeros((2, 0), np.float32)), "$weird": {"$array": 3}, "l": [torch.arange(3), None, "s"],
             "b": np.array([True, False]), "n": np.int64(7)}
    write_checkpoint(tmp_path / "s.safetensors", state, 5)
    back = read_checkpoint(tmp_path / "s.safetensors", 5)
    assert isinstance(back["t"], tuple) and back["t"][1].shape == (2, 0) and back["t"][1].dtype == np.float32
    assert back["$weird"] == {"$array": 3} and back["n"] == 7 and back["b"].dtype == np.bool_
    assert torch.equal(back["l"][0], torch.arange(3)) and back["l"][1:] == [None, "s"]
    with pytest.raises(TypeError, match="x/obj"):
        write_checkpoint(tmp_path / "bad.safetensors", {"x": {"obj": object()}}, 5)
    assert not (tmp_path / "bad.safetensors").exists()


# --- nothing is unpickled ---
class _WritesAFile:
    """Unpickling this calls open(path, "w"): a file appears if a loader ever unpickles it."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("how", ["torch.save", "pickle-2", "pickle-4", "pickle-5", "pickle-0"])
def test_a_crafted_pickle_is_never_unpickled(tmp_path, how):
    marker = tmp_path / "pwned"
    payload = {"version": 2, "engine_config": _WritesAFile(marker)}
    path = tmp_path / CHECKPOINT_FILENAME  # the right name does not help it
    if how == "torch.save":
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload, protocol=int(how.split("-")[1])))
    # the payload is real: unpickling it in a scratch directory does create the file
    probe = tmp_path / "probe"
    pickle.loads(pickle.dumps({"x": _WritesAFile(probe)})).get("x").close()
    assert probe.exists()
    with pytest.raises(CheckpointError) as info:
        Engine.load_checkpoint(str(path))
    assert not marker.exists()
    assert str(path) in str(info.value)
    if how != "pickle-0":  # protocol 0 has no magic: refused as "not a ros2-opennerf checkpoint"
        assert isinstance(info.value, LegacyCheckpointError)
        assert "unpickling" in str(info.value) and "regenerate" in str(info.value)


def test_an_old_pt_checkpoint_is_refused_with_how_to_regenerate_it(tmp_path, capsys):
    old = tmp_path / "checkpoint.pt"
    torch.save({"version": 1, "field": {"state_dict": {"w": torch.zeros(2)}}, "step": 3}, old)
    with pytest.raises(LegacyCheckpointError, match=r"rerun `opennerf replay.*~/save_checkpoint"):
        Engine.load_checkpoint(str(old))
    from ros2_opennerf import cli

    assert cli.main(["query", str(old), "--query", "mug", "--out", str(tmp_path / "q")]) == 2
    err = capsys.readouterr().err
    assert "opennerf query: error:" in err and "regenerate" in err and "Traceback" not in err


def test_missing_file_and_other_versions(tiny, tmp_path):
    with pytest.raises(CheckpointNotFoundError, match="no such file") as info:
        Engine.load_checkpoint(str(tmp_path / "missing.safetensors"))
    assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, ValueError)
    with pytest.raises(CheckpointError, match="cannot be read"):
        Engine.load_checkpoint(str(tmp_path))
    write_checkpoint(tmp_path / "v1.safetensors", {**tiny["state"], "version": 1}, 1)
    with pytest.raises(CheckpointError, match=r"schema version '1', this ros2-opennerf reads version 2; regenerate"):
        Engine.load_checkpoint(str(tmp_path / "v1.safetensors"))
    from safetensors.numpy import save_file

    save_file({"a": np.zeros(2)}, str(tmp_path / "other.safetensors"), metadata={"format": "someone-else"})
    with pytest.raises(CheckpointError, match="not a ros2-opennerf checkpoint"):
        Engine.load_checkpoint(str(tmp_path / "other.safetensors"))


# --- every key, type, shape and dtype ---
def _paths(value, prefix=()):
    """Every (path, value) in a nested state (dict keys and list/tuple positions)."""
    yield prefix, value
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _paths(v, (*prefix, i))


def _replaced(state, path, new=None, delete=False):
    """A copy of ``state`` with the value at ``path`` replaced (or its key deleted)."""
    if not path:
        return new
    head, rest = path[0], path[1:]
    if isinstance(state, dict):
        out = dict(state)
        if delete and not rest:
            del out[head]
        else:
            out[head] = _replaced(state[head], rest, new, delete)
        return out
    if not isinstance(state, (list, tuple)):
        raise TypeError(f"no element {head!r} in a {type(state).__name__}")
    items = list(state)
    items[head] = _replaced(state[head], rest, new, delete)
    return tuple(items) if isinstance(state, tuple) else items


def _is_config(path) -> bool:
    # Config keys may be missing (defaults) or unknown (ignored): a newer config field must not orphan checkpoints.
    return (path[:1] == ("engine_config",) and len(path) > 1) or (path[:2] == ("field", "config") and len(path) > 2)


def _expect_named_error(tmp_path, state, backend, fragment: str) -> str:
    path = tmp_path / "mutated.safetensors"
    write_checkpoint(path, state, CHECKPOINT_VERSION)
    with pytest.raises(CheckpointError) as info:
        load(path, backend)
    message = str(info.value)
    assert message.startswith(f"checkpoint {path}: ") and fragment in message, message
    return message


def test_every_missing_key_is_a_named_error(tiny, tmp_path):
    # ("knowledge", "background") as a whole may be missing: checkpoints written before embedding centring lack it;
    # ("planes",) too: a map without bounding planes has none, and checkpoints before them lack the key.
    assert tiny["state"]["planes"] is not None
    keys = [p for p, _ in _paths(tiny["state"]) if p and isinstance(p[-1], str) and not _is_config(p)
            and p not in (("knowledge", "background"), ("planes",))]
    assert len(keys) > 50
    for p in keys:
        _expect_named_error(tmp_path, _replaced(tiny["state"], p, delete=True), tiny["backend"], str(p[-1]))


def _wrong_dtype(a):
    if a.dtype.kind == "f":
        return a.astype(np.int32)
    if a.dtype.kind == "b":
        return a.astype(np.uint8)
    return a.astype(np.float32)


def test_every_wrong_shape_and_dtype_is_a_named_error(tiny, tmp_path):
    arrays = [(p, v) for p, v in _paths(tiny["state"]) if isinstance(v, (np.ndarray, torch.Tensor))]
    assert len(arrays) > 30
    for p, value in arrays:
        a = value.numpy() if isinstance(value, torch.Tensor) else value
        wrap = torch.from_numpy if isinstance(value, torch.Tensor) else np.asarray
        grown = np.concatenate([a, a[:1]]) if a.ndim and len(a) else np.zeros((1, *a.shape), a.dtype)
        parent = "/".join(str(x) for x in p[:-1])
        for changed, what in ((grown, "shape"), (a[None], "shape"), (_wrong_dtype(a), "dtype")):
            message = _expect_named_error(tmp_path, _replaced(tiny["state"], p, wrap(np.ascontiguousarray(changed))),
                                          tiny["backend"], "")
            assert parent.split("/")[0] in message and (what in message or "shape" in message), (p, message)


@pytest.mark.parametrize(("path", "value", "fragment"), [
    (("step",), "many", "step is \"many\", expected an integer >= 0"),
    (("step",), -1, "step is -1"),
    (("labels",), 5, "labels is a int, expected the labels JSON text"),
    (("labels",), "{not json", "labels: "),
    (("labels",), '{"objects": []}', "labels: "),
    (("engine_config", "field", "resolution"), "big", "engine_config/field/resolution is \"big\""),
    (("engine_config", "knowledge", "levels"), [1, 2], "engine_config/knowledge/levels is [1, 2]"),
    (("engine_config", "device"), "quantum", "engine_config: "),
    (("engine_config",), [], "engine_config is a list, expected an object"),
    (("field", "embedding_dim"), "many", "field does not describe a field"),
    (("field", "config", "embed_channels_per_level"), 3, "field/state_dict/embed_grids.0.weight has shape"),
    (("knowledge", "table", "dim"), 7, "knowledge/table/dim is 7, expected the field's embedding size"),
    (("latest_view",), (1, 2), "latest_view expected null or (K, c2w, width, height, rgb)"),
    (("latest_view", 2), 31, "latest_view/rgb has shape (24, 32, 3), expected (24, 31, 3)"),
    (("views",), {}, "views is a dict, expected a list"),
    (("views", 0, "height"), 0, "views/0/height is 0, expected an integer >= 1"),
    (("version",), 3, "version is 3, expected 2"),
])
def test_wrong_values_are_named_errors(tiny, tmp_path, path, value, fragment):
    state = _replaced(tiny["state"], path, value)
    if path == ("engine_config", "device"):
        # the caller's override would replace the device: load without one
        write_checkpoint(tmp_path / "m.safetensors", state, CHECKPOINT_VERSION)
        with pytest.raises(CheckpointError, match="engine_config: "):
            Engine.load_checkpoint(str(tmp_path / "m.safetensors"), backend=tiny["backend"])
        return
    _expect_named_error(tmp_path, state, tiny["backend"], fragment)


def test_non_finite_and_crafted_block_maps_are_refused_before_anything_is_built(tiny, tmp_path):
    state = tiny["state"]
    cloud = state["cloud"]["points"].copy()
    cloud[0, 0] = np.nan
    _expect_named_error(tmp_path, _replaced(state, ("cloud", "points"), cloud), tiny["backend"],
                        "cloud/points has non-finite values")
    # a capacity the grids cannot hold, and block coordinates whose index would take terabytes
    _expect_named_error(tmp_path, _replaced(state, ("field", "blocks", "capacity"), 10**12), tiny["backend"],
                        "field/blocks/capacity is 1000000000000, more than")
    coords = state["field"]["blocks"]["coords"].copy()
    coords[0] = (2**40, -(2**40), 0)
    _expect_named_error(tmp_path, _replaced(state, ("field", "blocks", "coords"), coords), tiny["backend"],
                        "MB index, over the map's")
    slots = state["field"]["blocks"]["slots"].copy()
    slots[-1] = slots[0]
    _expect_named_error(tmp_path, _replaced(state, ("field", "blocks", "slots"), slots), tiny["backend"],
                        "field/blocks/slots must be distinct")


def test_every_truncation_is_a_named_error(tiny, tmp_path):
    data = tiny["bytes"]
    header_end = 8 + int.from_bytes(data[:8], "little")
    cuts = sorted({*range(0, 64), *range(header_end - 32, header_end + 32), *range(0, len(data), len(data) // 97)})
    path = tmp_path / "cut.safetensors"
    for n in cuts:
        if n >= len(data):
            continue
        path.write_bytes(data[:n])
        with pytest.raises(CheckpointError, match=f"checkpoint {path}: "):
            load(path, tiny["backend"])


# --- property tests: mutated files by the thousand ---
def _check_mutant(tiny, tmp_path, data: bytes) -> None:
    """A mutated file either loads (data bytes changed: still a checkpoint) and answers, or is a CheckpointError."""
    path = tmp_path / "mutant.safetensors"
    path.write_bytes(data)
    try:
        engine = load(path, tiny["backend"])
    except CheckpointError as exc:
        assert str(exc).startswith(f"checkpoint {path}: ")
        return
    engine.query("mug", level="object")


@st.composite
def _mutations(draw, data: bytes):
    header_end = 8 + int.from_bytes(data[:8], "little")
    kind = draw(st.sampled_from(["flip", "flip", "flip", "truncate", "splice", "garbage", "json"]))
    buf = bytearray(data)
    if kind == "flip":  # header bytes mostly: most data bytes are floats, any value of which is a checkpoint
        for _ in range(draw(st.integers(1, 6))):
            end = header_end if draw(st.booleans()) or draw(st.booleans()) else len(buf)
            buf[draw(st.integers(0, end - 1))] = draw(st.integers(0, 255))
    elif kind == "truncate":
        buf = buf[: draw(st.integers(0, len(buf) - 1))]
    elif kind == "splice":  # delete or insert a run of bytes
        at = draw(st.integers(0, len(buf)))
        if draw(st.booleans()):
            del buf[at : at + draw(st.integers(1, 64))]
        else:
            buf[at:at] = draw(st.binary(min_size=1, max_size=64))
    elif kind == "garbage":
        buf = bytearray(draw(st.binary(max_size=256)))
        if draw(st.booleans()):  # a plausible safetensors length prefix in front of it
            buf[:0] = len(buf).to_bytes(8, "little")
    else:  # edit the header JSON text itself: a character of the state replaced, so it often still parses
        text = data[8:header_end].decode("utf-8")
        at = draw(st.integers(0, len(text) - 1))
        text = text[:at] + draw(st.sampled_from(list('0123456789-.eE"{}[],:nultrfa$ '))) + text[at + 1:]
        header = text.encode("utf-8")
        buf = bytearray(len(header).to_bytes(8, "little") + header + data[header_end:])
    return bytes(buf)


def test_mutated_files_give_only_named_errors(tiny, tmp_path):
    @fuzz(1500)
    @given(st.data())
    def prop(d):
        _check_mutant(tiny, tmp_path, d.draw(_mutations(tiny["bytes"])))

    prop()


def _json_containers(inner):
    return st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)


_JSON = st.recursive(st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8),
                     _json_containers, max_leaves=6)


def test_mutated_states_give_only_named_errors(tiny, tmp_path):
    """The state itself edited (keys deleted, values replaced by any JSON, arrays by arrays of other shapes and
    dtypes), then written as a well-formed file: loads and answers, or a CheckpointError."""
    paths = [p for p, _ in _paths(tiny["state"]) if p]
    arrays = st.builds(lambda shape, dtype: np.zeros(shape, dtype),
                       st.lists(st.integers(0, 3), max_size=3).map(tuple),
                       st.sampled_from([np.float32, np.float64, np.int64, np.int32, np.uint8, np.bool_]))

    @fuzz(300)
    @given(st.lists(st.tuples(st.sampled_from(paths), st.sampled_from(["delete", "json", "array", "tensor"]),
                              _JSON, arrays), min_size=1, max_size=3))
    def prop(edits):
        state = tiny["state"]
        for path, how, value, array in edits:
            try:
                if how == "delete" and isinstance(path[-1], str):
                    state = _replaced(state, path, delete=True)
                else:
                    new = {"json": value, "array": array, "tensor": torch.from_numpy(array)}.get(how, value)
                    state = _replaced(state, path, new)
            except (KeyError, IndexError, TypeError):  # an earlier edit removed or replaced the path's parent
                continue
        path = tmp_path / "edited.safetensors"
        write_checkpoint(path, state, CHECKPOINT_VERSION)
        _check_mutant(tiny, tmp_path, path.read_bytes())

    prop()


# --- SIGKILL during save ---
SAVER = textwrap.dedent("""
    import os, sys, torch
    torch.set_num_threads(1)
    sys.path.insert(0, {tests!r})
    from conftest import make_fast_backend
    from opennerf_core.engine import Engine
    engine = Engine.load_checkpoint({source!r}, backend=make_fast_backend())
    for _ in range({kills}):
        sys.stdin.readline()  # the test's go-ahead: it has looked at what the previous kill left
        pid = os.fork()
        if pid == 0:  # the writer: saves over the target until it is killed
            print("saving", os.getpid(), flush=True)
            while True:
                engine.save_checkpoint({target!r})
        os.waitpid(pid, 0)
""")


def test_sigkill_during_save_always_leaves_the_previous_checkpoint(tiny, tmp_path):
    """A process that has loaded a checkpoint forks writers that call Engine.save_checkpoint (the path behind the
    node's ~/save_checkpoint) over the same file in a loop; each is killed with SIGKILL at a random moment. After
    every kill the file loads and answers exactly as before, and killed writers' temp files do not pile up."""
    kills = 20
    target = tmp_path / "out" / CHECKPOINT_FILENAME
    target.parent.mkdir()
    target.write_bytes(tiny["bytes"])
    backend, reference = tiny["backend"], tiny["answer"]
    source = load(target, backend)
    save_seconds = min(_time(lambda: source.save_checkpoint(str(tmp_path / "timing.safetensors"))) for _ in range(3))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    script = SAVER.format(tests=str(REPO / "tests"), source=str(target), target=str(target), kills=kills)
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=env)
    rng = random.Random(0)
    kill_log = []  # per kill: the temp files it left (a kill mid-write leaves one; the next writer removes it)
    t0 = time.perf_counter()
    try:
        for _ in range(kills):
            proc.stdin.write("go\n")
            proc.stdin.flush()
            word, pid = proc.stdout.readline().split()
            assert word == "saving"
            pid = int(pid)
            time.sleep(rng.uniform(0.0, 3 * save_seconds))
            os.kill(pid, signal.SIGKILL)
            while _alive(pid):  # until the saver has reaped it
                time.sleep(0.005)
            kill_log.append([p.name for p in target.parent.iterdir() if p.name != CHECKPOINT_FILENAME])
            assert len(kill_log[-1]) <= 1, kill_log[-1]
            assert answer(load(target, backend)) == reference
    finally:
        proc.kill()
        proc.wait(30)
    left = [p.name for p in target.parent.iterdir() if p.name != CHECKPOINT_FILENAME]
    # each writer removed the temp files of the writers killed before it: at most the last one's is left
    assert len(left) <= 1 and all(n.startswith(f".{CHECKPOINT_FILENAME}.") and n.endswith(".tmp") for n in left), left
    mid_write = sum(1 for line in kill_log if line)
    print(f"[{time.perf_counter() - t0:.1f} s] {kills} kills at random moments (a save takes {save_seconds:.2f} s); "
          f"{mid_write} killed mid-write (a temp file left, removed by the next writer); the checkpoint loaded and "
          "answered alike each time")


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True
