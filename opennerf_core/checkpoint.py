"""Checkpoints that are data: one safetensors file, arrays as tensors and everything else as JSON in its header.

Format (``checkpoint.safetensors``, schema :data:`opennerf_core.engine.CHECKPOINT_VERSION`):

- every numpy array and torch tensor of the engine's state is a safetensors tensor named by its path in the nested
  state (``field/state_dict/density_grid.weight``, ``views/0/rgb``);
- the header's ``__metadata__`` holds ``format`` (:data:`CHECKPOINT_FORMAT`), ``version`` and ``state``: the nested
  state as JSON in which each array is replaced by ``{"$array": NAME, "kind": "numpy"|"torch"}`` (tuples are
  ``{"$tuple": [...]}``, a dict with a key starting with ``$`` is ``{"$dict": {...}}``).

Nothing is ever unpickled: safetensors reads a length, a JSON header and raw little-endian bytes, and refuses headers
whose offsets do not cover the file exactly. A PyTorch ``.pt`` (zip or pickle magic) is refused before anything is
parsed. :func:`validate_engine_state` then checks every key, type, shape and dtype against the config the checkpoint
carries: the field's tensors against a skeleton built on torch's ``meta`` device by
:func:`opennerf_core.field.field_skeleton` (so the check follows the field's own layout, whatever it is). Every
problem is a :class:`CheckpointError` (a ValueError) naming the file and the key.

Writes are atomic (:func:`opennerf_core.outputs.atomic_write_file`): a temporary file in a directory beside the target,
fsynced, renamed over it, and the directory fsynced; a writer killed at any moment leaves the old checkpoint intact.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from opennerf_core.outputs import atomic_write_file

CHECKPOINT_FORMAT = "ros2-opennerf-checkpoint"
"""The ``format`` entry of a checkpoint's safetensors metadata."""
CHECKPOINT_FILENAME = "checkpoint.safetensors"
"""The default file name (``opennerf replay`` writes ``OUT/checkpoint.safetensors``)."""
REGENERATE_HINT = (
    "regenerate it with this version: rerun `opennerf replay BAG --out DIR` (writes DIR/checkpoint.safetensors), "
    "or call ~/save_checkpoint on a running node"
)

_ARRAY, _TUPLE, _DICT = "$array", "$tuple", "$dict"
_DEFAULT_INDEX_CAP_MB = 3072.0
"""Bound on a loaded block map's index when its config sets no memory cap."""
_PICKLE_MAGIC = (b"PK\x03\x04", b"\x80\x02", b"\x80\x03", b"\x80\x04", b"\x80\x05")
"""Leading bytes of torch.save's zip format and of raw pickles (protocols 2-5)."""


class CheckpointError(ValueError):
    """A file that is not a valid checkpoint of this version; the message names the file and what is wrong."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint path does not exist (also a FileNotFoundError)."""


class LegacyCheckpointError(CheckpointError):
    """A PyTorch pickle checkpoint (``checkpoint.pt`` of earlier versions): refused, since unpickling runs code."""


# --- a nested state <-> (a JSON skeleton, flat named arrays) ---
def flatten_state(state: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """Split a nested state into a JSON-able skeleton and ``{name: array}`` (names are the leaves' paths)."""
    arrays: dict[str, np.ndarray] = {}

    def encode(value: Any, path: tuple[str, ...]) -> Any:
        name = "/".join(path)
        if isinstance(value, torch.Tensor):
            arrays[_claim(arrays, name)] = _tensor_to_numpy(value, name)
            return {_ARRAY: name, "kind": "torch"}
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "biuf":
                raise TypeError(f"checkpoint state {name}: arrays of dtype {value.dtype} cannot be stored")
            arrays[_claim(arrays, name)] = np.ascontiguousarray(value)
            return {_ARRAY: name, "kind": "numpy"}
        if isinstance(value, Mapping):
            out = {}
            for key, item in value.items():
                if not isinstance(key, str):
                    raise TypeError(f"checkpoint state {name}: key {key!r} is not a string")
                out[key] = encode(item, (*path, key))
            return {_DICT: out} if any(k.startswith("$") for k in out) else out
        if isinstance(value, tuple):
            return {_TUPLE: [encode(v, (*path, str(i))) for i, v in enumerate(value)]}
        if isinstance(value, list):
            return [encode(v, (*path, str(i))) for i, v in enumerate(value)]
        if isinstance(value, np.generic):
            return value.item()
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
        raise TypeError(f"checkpoint state {name}: {type(value).__name__} is neither an array nor a JSON value")

    return encode(state, ()), arrays


def _claim(arrays: dict, name: str) -> str:
    if name in arrays:
        raise TypeError(f"checkpoint state: two arrays would be stored as {name!r}")
    return name


def _tensor_to_numpy(tensor: torch.Tensor, name: str) -> np.ndarray:
    t = tensor.detach().cpu()
    try:
        return np.ascontiguousarray(t.numpy())
    except TypeError as exc:  # e.g. bfloat16: no numpy dtype
        raise TypeError(f"checkpoint state {name}: tensors of dtype {t.dtype} cannot be stored ({exc})") from None


def unflatten_state(skeleton: Any, arrays: Mapping[str, np.ndarray], where: str) -> Any:
    """Inverse of :func:`flatten_state`; every array referenced exactly once, or a :class:`CheckpointError`."""
    used: set[str] = set()

    def decode(value: Any, path: str) -> Any:
        if isinstance(value, list):
            return [decode(v, f"{path}/{i}") for i, v in enumerate(value)]
        if not isinstance(value, dict):
            return value
        if _ARRAY in value:
            name, kind = value.get(_ARRAY), value.get("kind")
            if set(value) != {_ARRAY, "kind"} or not isinstance(name, str) or kind not in ("numpy", "torch"):
                raise CheckpointError(f"{where}: {path}: malformed array reference {value!r}")
            if name not in arrays:
                raise CheckpointError(f"{where}: {path}: tensor {name!r} is missing from the file")
            if name in used:
                raise CheckpointError(f"{where}: {path}: tensor {name!r} is referenced twice")
            used.add(name)
            arr = arrays[name]
            if kind == "numpy":
                return arr
            return torch.from_numpy(arr if arr.flags.writeable else arr.copy())  # safetensors hands out fresh arrays
        if _TUPLE in value:
            if set(value) != {_TUPLE} or not isinstance(value[_TUPLE], list):
                raise CheckpointError(f"{where}: {path}: malformed tuple {value!r}"[:300])
            return tuple(decode(v, f"{path}/{i}") for i, v in enumerate(value[_TUPLE]))
        if _DICT in value:
            if set(value) != {_DICT} or not isinstance(value[_DICT], dict):
                raise CheckpointError(f"{where}: {path}: malformed escaped dict"[:300])
            value = value[_DICT]
        return {k: decode(v, f"{path}/{k}" if path else k) for k, v in value.items()}

    state = decode(skeleton, "")
    extra = sorted(set(arrays) - used)
    if extra:
        raise CheckpointError(f"{where}: tensor(s) {', '.join(extra[:5])} are not part of the state")
    return state


# --- files ---
def write_checkpoint(path: str | os.PathLike, state: Mapping[str, Any], version: int) -> None:
    """Write ``state`` (nested dicts/lists/tuples of arrays, tensors and JSON values) atomically to ``path``."""
    from safetensors.numpy import save_file

    skeleton, arrays = flatten_state(state)
    metadata = {"format": CHECKPOINT_FORMAT, "version": str(int(version)),
                "state": json.dumps(skeleton, allow_nan=True, separators=(",", ":"))}
    atomic_write_file(path, lambda tmp: save_file(arrays, tmp, metadata=metadata))


def read_checkpoint(path: str | os.PathLike, version: int) -> dict[str, Any]:
    """The nested state of a checkpoint file (its structure checked; see :func:`validate_engine_state` for the
    schema). Never unpickles; every problem is a :class:`CheckpointError`."""
    from safetensors import safe_open

    where = f"checkpoint {path}"
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(9)
    except FileNotFoundError:
        raise CheckpointNotFoundError(f"{where}: no such file") from None
    except OSError as exc:
        raise CheckpointError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    if head.startswith(_PICKLE_MAGIC):
        raise LegacyCheckpointError(
            f"{where}: a PyTorch pickle checkpoint (.pt) of an earlier ros2-opennerf; it is not loaded because "
            f"unpickling a file can run code. This version stores checkpoints as safetensors: {REGENERATE_HINT}"
        )
    if len(head) < 9 or head[8:9] != b"{":
        raise CheckpointError(f"{where}: not a ros2-opennerf checkpoint (expected a safetensors file, "
                              f"it starts with {head[:9]!r})")
    try:
        with safe_open(str(p), framework="numpy") as f:
            metadata = f.metadata() or {}
            _check_metadata(metadata, where, version)
            names = list(f.keys())
            arrays = {name: f.get_tensor(name) for name in names}
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types for every kind of bad file
        raise CheckpointError(f"{where}: not a readable safetensors file ({type(exc).__name__}: {exc})") from None
    try:
        skeleton = json.loads(metadata["state"])
    except (json.JSONDecodeError, RecursionError) as exc:
        raise CheckpointError(f"{where}: the state in its header is not valid JSON ({exc})"[:400]) from None
    if not isinstance(skeleton, dict):
        raise CheckpointError(f"{where}: the state in its header is a {type(skeleton).__name__}, expected an object")
    try:
        return unflatten_state(skeleton, arrays, where)
    except RecursionError:
        raise CheckpointError(f"{where}: the state in its header is nested too deeply") from None


def _check_metadata(metadata: Mapping[str, str], where: str, version: int) -> None:
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{where}: not a ros2-opennerf checkpoint (a safetensors file whose metadata has "
                              f"format {metadata.get('format')!r}, expected {CHECKPOINT_FORMAT!r})")
    if metadata.get("version") != str(version):
        raise CheckpointError(f"{where}: checkpoint schema version {metadata.get('version')!r}, this ros2-opennerf "
                              f"reads version {version}; {REGENERATE_HINT}")
    if "state" not in metadata:
        raise CheckpointError(f"{where}: its metadata lacks the state")


# --- the engine's schema ---
def _show(value: Any) -> str:
    """A short text of a stored value for an error message (arrays by dtype and shape)."""
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return f"an array of {value.dtype} and shape {tuple(value.shape)}"
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _json_kind_matches(default: Any, value: Any) -> bool:
    """Whether a saved config value has the JSON type of the field's default (None: any)."""
    if default is None:
        return True
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return _is_int(value)
    if isinstance(default, float):
        return (_is_int(value) or isinstance(value, float))
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(default, (tuple, list)):
        if not isinstance(value, (tuple, list)):
            return False
        return not default or all(_json_kind_matches(default[0], v) for v in value)
    if isinstance(default, dict):
        return isinstance(value, dict)
    return True


def check_config(where: str, cls: type, data: Any, prefix: str) -> None:
    """Every key of a saved (nested) config dataclass has the type of its default. Missing keys take the default
    and unknown keys are ignored (as :func:`opennerf_core.engine.dataclass_from_dict` does)."""
    if not isinstance(data, dict):
        raise CheckpointError(f"{where}: {prefix} is a {type(data).__name__}, expected an object")
    defaults = cls()
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, default = data[f.name], getattr(defaults, f.name)
        if dataclasses.is_dataclass(default):
            check_config(where, type(default), value, f"{prefix}/{f.name}")
        elif not _json_kind_matches(default, value):
            raise CheckpointError(f"{where}: {prefix}/{f.name} is {_show(value)}, expected a value like "
                                  f"{_show(dataclasses.asdict(defaults)[f.name])}")


class _Schema:
    """Checks of one loaded state against the config it carries; each failure names the file and the key."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.sizes: dict[str, int] = {}

    def fail(self, key: str, what: str) -> CheckpointError:
        return CheckpointError(f"{self.where}: {key} {what}")

    def get(self, state: Any, key: str, path: str) -> Any:
        if not isinstance(state, dict):
            raise self.fail(path, f"is a {type(state).__name__}, expected an object")
        if key not in state:
            raise self.fail(f"{path}/{key}" if path else key, "is missing")
        return state[key]

    def integer(self, value: Any, key: str, minimum: int | None = None) -> int:
        if not _is_int(value) or (minimum is not None and value < minimum):
            bound = f" >= {minimum}" if minimum is not None else ""
            raise self.fail(key, f"is {_show(value)}, expected an integer{bound}")
        return value

    def array(self, value: Any, key: str, dtype: str | tuple[str, ...], shape: tuple, finite: bool = False):
        """``shape`` entries: an int, or a name that must be the same size wherever it appears (``"N"``)."""
        if not isinstance(value, np.ndarray):
            raise self.fail(key, f"is a {type(value).__name__}, expected an array")
        dtypes = (dtype,) if isinstance(dtype, str) else dtype
        if value.dtype.name not in dtypes:
            raise self.fail(key, f"has dtype {value.dtype.name}, expected {' or '.join(dtypes)}")
        expected = tuple(self.sizes.get(d, value.shape[i] if i < value.ndim else -1) if isinstance(d, str) else d
                         for i, d in enumerate(shape))
        if value.shape != expected:
            raise self.fail(key, f"has shape {tuple(value.shape)}, expected {_shape_text(shape, expected)}")
        for d, n in zip(shape, value.shape):
            if isinstance(d, str):
                self.sizes.setdefault(d, n)
        if finite and not np.isfinite(value).all():
            raise self.fail(key, "has non-finite values")
        return value


def _shape_text(symbolic: tuple, expected: tuple) -> str:
    return "(" + ", ".join(str(e) if isinstance(s, int) or e >= 0 else s for s, e in zip(symbolic, expected)) + (
        ",)" if len(expected) == 1 else ")")


def validate_engine_state(path: str | os.PathLike, state: dict[str, Any], version: int) -> None:
    """Check a state read by :func:`read_checkpoint` against the engine's schema: every key present, and every
    shape and dtype consistent with the config it carries. Raises :class:`CheckpointError`."""
    from opennerf_core.engine import EngineConfig

    s = _Schema(f"checkpoint {path}")
    saved_version = s.get(state, "version", "")
    if not _is_int(saved_version) or saved_version != version:
        raise s.fail("version", f"is {_show(saved_version)}, expected {version}")
    config = s.get(state, "engine_config", "")
    check_config(s.where, EngineConfig, config, "engine_config")
    s.integer(s.get(state, "step", ""), "step", minimum=0)
    labels = s.get(state, "labels", "")
    if not isinstance(labels, str):
        raise s.fail("labels", f"is a {type(labels).__name__}, expected the labels JSON text")

    embedding_dim, channels = _validate_field(s, s.get(state, "field", ""), config)
    _validate_knowledge(s, s.get(state, "knowledge", ""), config, embedding_dim)

    cloud = s.get(state, "cloud", "")
    s.array(s.get(cloud, "points", "cloud"), "cloud/points", "float32", ("P", 3), finite=True)
    s.array(s.get(cloud, "colors", "cloud"), "cloud/colors", "uint8", ("P", 3))

    latest = s.get(state, "latest_view", "")
    if latest is not None:
        if not isinstance(latest, tuple) or len(latest) != 5:
            raise s.fail("latest_view", "expected null or (K, c2w, width, height, rgb)")
        _validate_view(s, "latest_view", dict(zip(("K", "c2w", "width", "height", "rgb"), latest)))
    _validate_planes(s, state.get("planes"), channels)
    views = s.get(state, "views", "")
    if not isinstance(views, list):
        raise s.fail("views", f"is a {type(views).__name__}, expected a list")
    for i, view in enumerate(views):
        if not isinstance(view, dict):
            raise s.fail(f"views/{i}", f"is a {type(view).__name__}, expected an object")
        s.integer(s.get(view, "index", f"views/{i}"), f"views/{i}/index", minimum=0)
        _validate_view(s, f"views/{i}", view)


def _validate_planes(s: _Schema, planes: Any, channels: int) -> None:
    """The bounding planes (optional: null or absent when there are none), their extents and the field's features
    on each."""
    if planes is None:
        return
    if not isinstance(planes, dict):
        raise s.fail("planes", f"is a {type(planes).__name__}, expected null or an object")
    s.array(s.get(planes, "planes", "planes"), "planes/planes", "float32", ("planes", 4), finite=True)
    s.array(s.get(planes, "extents", "planes"), "planes/extents", "float32", ("planes", "edges", 3), finite=True)
    s.array(s.get(planes, "features", "planes"), "planes/features", "float32", ("planes", channels), finite=True)


def _validate_view(s: _Schema, key: str, view: dict) -> None:
    s.array(s.get(view, "K", key), f"{key}/K", ("float64", "float32"), (3, 3), finite=True)
    s.array(s.get(view, "c2w", key), f"{key}/c2w", ("float64", "float32"), (4, 4), finite=True)
    width = s.integer(s.get(view, "width", key), f"{key}/width", minimum=1)
    height = s.integer(s.get(view, "height", key), f"{key}/height", minimum=1)
    s.array(s.get(view, "rgb", key), f"{key}/rgb", "uint8", (height, width, 3))


def _validate_field(s: _Schema, field: Any, config: dict) -> tuple[int, int]:
    """The field's tensors against the skeleton its JSON part builds (on the meta device: no memory, no time)."""
    from opennerf_core.field import FieldConfig, field_skeleton

    check_config(s.where, FieldConfig, s.get(field, "config", "field"), "field/config")
    saved = s.get(field, "state_dict", "field")
    if not isinstance(saved, dict) or not all(isinstance(v, torch.Tensor) for v in saved.values()):
        raise s.fail("field/state_dict", "expected an object of tensors")
    _validate_block_map(s, field, config, saved)
    try:
        with torch.device("meta"):
            skeleton = field_skeleton(field)
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError, ArithmeticError, AttributeError, IndexError) as exc:
        detail = f"lacks {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"
        raise s.fail("field", f"does not describe a field ({detail})"[:400]) from None
    expected = skeleton.state_dict()
    for name in sorted(set(expected) | set(saved)):
        key = f"field/state_dict/{name}"
        if name not in saved:
            raise s.fail(key, f"is missing (expected shape {tuple(expected[name].shape)})")
        if name not in expected:
            raise s.fail(key, "is not a tensor of the field its config builds")
        got, want = saved[name], expected[name]
        if tuple(got.shape) != tuple(want.shape):
            raise s.fail(key, f"has shape {tuple(got.shape)}, expected {tuple(want.shape)}")
        if got.dtype != want.dtype:
            raise s.fail(key, f"has dtype {got.dtype}, expected {want.dtype}")
        if got.is_floating_point() and not bool(torch.isfinite(got).all()):
            raise s.fail(key, "has non-finite values")
    levels = tuple(getattr(skeleton.config, "levels", ()))
    saved_levels = tuple(config.get("field", {}).get("levels", levels))
    if levels != saved_levels:
        raise s.fail("field/config/levels", f"is {list(levels)}, but engine_config/field/levels is "
                                            f"{list(saved_levels)}")
    return int(skeleton.embedding_dim), int(skeleton.config.embed_channels)


def _validate_block_map(s: _Schema, field: dict, config: dict, saved: dict[str, torch.Tensor]) -> None:
    """The block map (:meth:`opennerf_core.blocks.BlockMap.state`) before anything is built from it: its arrays, its
    slots within its capacity, a capacity the grids' rows can hold, and a dense index (int32 per block over the
    blocks' bounding box) within the map's memory cap, so that a crafted file cannot make the loader allocate
    without bound."""
    blocks = field.get("blocks")
    if blocks is None:
        return
    key = "field/blocks"
    capacity = s.integer(s.get(blocks, "capacity", key), f"{key}/capacity", minimum=0)
    s.integer(s.get(blocks, "clock", key), f"{key}/clock", minimum=0)
    slots = s.array(s.get(blocks, "slots", key), f"{key}/slots", "int64", ("B",))
    coords = s.array(s.get(blocks, "coords", key), f"{key}/coords", "int64", ("B", 3))
    s.array(s.get(blocks, "last_seen", key), f"{key}/last_seen", "int64", ("B",))
    if slots.size and (int(slots.min()) < 0 or int(slots.max()) >= capacity or np.unique(slots).size != slots.size):
        raise s.fail(f"{key}/slots", f"must be distinct slots in [0, capacity {capacity})")
    if coords.size and np.unique(coords, axis=0).shape[0] != coords.shape[0]:
        raise s.fail(f"{key}/coords", "has repeated block coordinates")
    rows = max((int(t.shape[0]) for t in saved.values() if t.ndim), default=0)
    if capacity > rows:
        raise s.fail(f"{key}/capacity", f"is {capacity}, more than the {rows} rows of the field's largest tensor")
    if coords.size:
        extent = [int(h) - int(lo) + 1 for lo, h in zip(coords.min(axis=0).tolist(), coords.max(axis=0).tolist())]
        cap_mb = config.get("map", {}).get("max_map_memory_mb") or _DEFAULT_INDEX_CAP_MB
        index_mb = math.prod(extent) * 4 / 2**20
        if index_mb > cap_mb:
            raise s.fail(f"{key}/coords", f"span {extent} blocks: a {index_mb:.0f} MB index, over the map's "
                                          f"{cap_mb:g} MB cap")


def _validate_knowledge(s: _Schema, knowledge: Any, config: dict, embedding_dim: int) -> None:
    table = s.get(knowledge, "table", "knowledge")
    dim = s.integer(s.get(table, "dim", "knowledge/table"), "knowledge/table/dim", minimum=-1)
    if dim not in (-1, embedding_dim):
        raise s.fail("knowledge/table/dim", f"is {dim}, expected the field's embedding size {embedding_dim}")
    s.integer(s.get(table, "version", "knowledge/table"), "knowledge/table/version", minimum=0)
    levels = s.get(table, "levels", "knowledge/table")
    if not isinstance(levels, list) or not all(isinstance(lv, str) for lv in levels):
        raise s.fail("knowledge/table/levels", "expected a list of level names")
    if levels and dim < 0:
        raise s.fail("knowledge/table/dim", "is -1 (empty table) but the table has levels")
    for level in levels:
        key = f"knowledge/table/{level}"
        sizes = f"M:{level}"  # each level has its own number of rows
        s.array(s.get(table, f"{level}/ids", "knowledge/table"), f"{key}/ids", "int64", (sizes,))
        s.array(s.get(table, f"{level}/sums", "knowledge/table"), f"{key}/sums", "float64", (sizes, dim), finite=True)
        s.array(s.get(table, f"{level}/counts", "knowledge/table"), f"{key}/counts", "int64", (sizes,))
        s.array(s.get(table, f"{level}/weights", "knowledge/table"), f"{key}/weights", "float64", (sizes,),
                finite=True)
        if len(np.unique(table[f"{level}/ids"])) != len(table[f"{level}/ids"]):
            raise s.fail(f"{key}/ids", "has repeated track ids")
    keys = s.get(knowledge, "keys", "knowledge")
    if not isinstance(keys, dict):
        raise s.fail("knowledge/keys", "expected an object of level -> row keys")
    for level in config.get("knowledge", {}).get("levels", ()):
        row_keys = s.get(keys, level, "knowledge/keys")
        if not isinstance(row_keys, list) or not row_keys or not all(_is_int(k) for k in row_keys):
            raise s.fail(f"knowledge/keys/{level}", "expected a non-empty list of integer keys (row 0 first)")
    s.integer(s.get(knowledge, "next_untracked", "knowledge"), "knowledge/next_untracked", minimum=0)
    if "background" in knowledge:  # the per-pixel features' running mean (absent before centring: no centre yet)
        background = s.get(knowledge, "background", "knowledge")
        count = s.integer(s.get(background, "count", "knowledge/background"), "knowledge/background/count",
                          minimum=0)
        if count:
            s.array(s.get(background, "sum", "knowledge/background"), "knowledge/background/sum", "float64",
                    (embedding_dim,), finite=True)


def read_engine_checkpoint(path: str | os.PathLike, version: int) -> dict[str, Any]:
    """:func:`read_checkpoint` then :func:`validate_engine_state`."""
    state = read_checkpoint(path, version)
    validate_engine_state(path, state, version)
    return state


__all__ = [
    "CHECKPOINT_FILENAME",
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "CheckpointNotFoundError",
    "LegacyCheckpointError",
    "check_config",
    "flatten_state",
    "read_checkpoint",
    "read_engine_checkpoint",
    "unflatten_state",
    "validate_engine_state",
    "write_checkpoint",
]
