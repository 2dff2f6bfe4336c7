"""The models directory: ONNX files plus ``manifest.json`` saying what each file is and how to feed it.

Layout (written by ``opennerf models export``, read by the onnx backends, validated by ``opennerf models check``
in :mod:`model_check`)::

    DIR/manifest.json
    DIR/clip_image.onnx  clip_text.onnx  clip_dense.onnx  clip_bpe_vocab.txt.gz
    DIR/sam_encoder.onnx sam_decoder.onnx  detector.onnx ...

``manifest.json``::

    {"format": "opennerf-models/1",
     "models": {"<key>": {"file": ..., "sha256": ..., "data_files": {<external data file>: <sha256>},
                          "inputs": [{"name", "shape", "dtype"}], "outputs": [...], "config": {...}}},
     "assets": {"<file>": "<sha256>"},       # files that are not models (the BPE vocabulary)
     "info": {...}}                          # provenance: exporter versions, source weights

A shape lists ints (fixed sizes) and strings (symbolic sizes, any value). ``config`` holds what a model needs besides
its tensors (input size, normalisation mean/std, embedding dimension, tokenizer settings). The keys the backends look
for are in :data:`REQUIRED_SIGNATURES`; a directory may hold any subset of them.

Only numpy and the standard library are needed here; ``onnx`` (if installed) or ``onnxruntime`` reads signatures.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MANIFEST_NAME = "manifest.json"
FORMAT = "opennerf-models/1"


class ModelDirError(ValueError):
    """A models directory, its manifest or one of its files is missing or wrong; the message names which."""


class ModelChecksumError(ModelDirError):
    """Files of a models directory differ from the manifest's sha256 (or are missing); the message lists each file
    with the expected and the actual checksum."""


@dataclass(frozen=True)
class TensorSpec:
    """Name, shape and element type of one model input or output."""

    name: str
    """Tensor name in the ONNX graph."""
    shape: tuple[int | str, ...]
    """Dimensions: an int is a fixed size, a string a symbolic one (any size)."""
    dtype: str = "float32"
    """numpy name of the element type."""

    def describe(self) -> str:
        return f"{self.name} {self.dtype}[{','.join(str(d) for d in self.shape)}]"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TensorSpec:
        return cls(str(data["name"]), tuple(d if isinstance(d, int) else str(d) for d in data["shape"]), data["dtype"])


def describe_specs(specs: list[TensorSpec] | tuple[TensorSpec, ...]) -> str:
    return ", ".join(s.describe() for s in specs) or "(none)"


@dataclass
class ModelEntry:
    """One ONNX model of the directory."""

    key: str
    """Role of the model (``clip_image``, ``clip_text``, ``clip_dense``, ``sam_encoder``, ...)."""
    file: str
    """ONNX file name, relative to the directory."""
    inputs: list[TensorSpec]
    """Graph inputs, in order."""
    outputs: list[TensorSpec]
    """Graph outputs, in order."""
    sha256: str = ""
    """Checksum of ``file`` (empty: not checked)."""
    data_files: dict[str, str] = field(default_factory=dict)
    """External-data files of the model (weights over 2 GB) -> sha256."""
    config: dict[str, Any] = field(default_factory=dict)
    """Role-specific settings: input size, mean/std, embedding_dim, tokenizer settings, ..."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "sha256": self.sha256,
            "data_files": dict(self.data_files),
            "inputs": [s.to_dict() for s in self.inputs],
            "outputs": [s.to_dict() for s in self.outputs],
            "config": self.config,
        }

    @classmethod
    def from_dict(cls, key: str, data: dict[str, Any]) -> ModelEntry:
        return cls(
            key=key,
            file=str(data["file"]),
            inputs=[TensorSpec.from_dict(s) for s in data.get("inputs", [])],
            outputs=[TensorSpec.from_dict(s) for s in data.get("outputs", [])],
            sha256=str(data.get("sha256", "")),
            data_files={str(k): str(v) for k, v in data.get("data_files", {}).items()},
            config=dict(data.get("config", {})),
        )


@dataclass
class Manifest:
    """The parsed ``manifest.json`` of one directory."""

    root: Path
    """The models directory."""
    models: dict[str, ModelEntry] = field(default_factory=dict)
    """key -> model."""
    assets: dict[str, str] = field(default_factory=dict)
    """Other files the models need (the tokenizer vocabulary) -> sha256."""
    info: dict[str, Any] = field(default_factory=dict)
    """Provenance per exported family (``info["clip"] = {"model": ..., "weights": ...}``)."""

    def has(self, key: str) -> bool:
        return key in self.models

    def entry(self, key: str) -> ModelEntry:
        if key not in self.models:
            have = ", ".join(sorted(self.models)) or "none"
            raise ModelDirError(
                f"{self.root / MANIFEST_NAME}: no model {key!r} (has: {have}); export it with `opennerf models export`"
            )
        return self.models[key]

    def path(self, name: str) -> Path:
        return self.root / name

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "models": {k: self.models[k].to_dict() for k in sorted(self.models)},
            "assets": dict(sorted(self.assets.items())),
            "info": self.info,
        }


# --- required signatures of the roles the backends use ---------------------------------------------------------------
# Symbolic dims ("N", "D", ...) accept any size; ints must match. The SAM rows follow the format that samexporter and
# Meta's SamOnnxModel write (issue 4).

REQUIRED_SIGNATURES: dict[str, tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]] = {
    "clip_image": (
        (TensorSpec("image", ("N", 3, "S", "S")),),
        (TensorSpec("image_embeds", ("N", "D")),),
    ),
    "clip_text": (
        (TensorSpec("input_ids", ("N", "L"), "int64"),),
        (TensorSpec("text_embeds", ("N", "D")),),
    ),
    "clip_dense": (
        (TensorSpec("image", ("N", 3, "H", "W")),),
        (TensorSpec("patch_embeds", ("N", "h", "w", "D")),),
    ),
    "sam_encoder": (
        (TensorSpec("input_image", (1, 3, 1024, 1024)),),
        (TensorSpec("image_embeddings", (1, 256, 64, 64)),),
    ),
    "sam_decoder": (
        (
            TensorSpec("image_embeddings", (1, 256, 64, 64)),
            TensorSpec("point_coords", ("B", "P", 2)),
            TensorSpec("point_labels", ("B", "P")),
            TensorSpec("mask_input", ("B", 1, 256, 256)),
            TensorSpec("has_mask_input", ("B",)),
            TensorSpec("orig_im_size", (2,)),
        ),
        (
            TensorSpec("masks", ("B", "M", "H", "W")),
            TensorSpec("iou_predictions", ("B", "M")),
            TensorSpec("low_res_masks", ("B", "M", 256, 256)),
        ),
    ),
    # The video-segmentation tracker (optional): its memory readout, and a key encoder (else clip_dense gives keys).
    "tracker_readout": (
        (
            TensorSpec("query_keys", ("Q", "C")),
            TensorSpec("memory_keys", ("M", "C")),
            TensorSpec("memory_values", ("M", "T")),
        ),
        (TensorSpec("values", ("Q", "T")),),
    ),
    "tracker_keys": (
        (TensorSpec("image", ("N", 3, "H", "W")),),
        (TensorSpec("keys", ("N", "h", "w", "C")),),
    ),
}
"""key -> (inputs, outputs) that a model of that role must have. Other helpers' roles may add theirs with
:func:`register_required_signature`."""


def register_required_signature(key: str, inputs: tuple[TensorSpec, ...], outputs: tuple[TensorSpec, ...]) -> None:
    REQUIRED_SIGNATURES[key] = (tuple(inputs), tuple(outputs))


def compare_specs(expected: list[TensorSpec] | tuple[TensorSpec, ...], actual: list[TensorSpec], where: str,
                  kind: str) -> list[str]:
    """Problems (empty: compatible) of ``actual`` tensors against ``expected``; names, dtypes, ranks, fixed dims.

    A symbolic expected dim accepts anything; a fixed expected dim accepts the same int or a symbolic actual dim
    (a dynamic axis takes that size too). Extra actual tensors are problems only for inputs (they must be fed).
    """
    problems = []
    by_name = {s.name: s for s in actual}
    for exp in expected:
        act = by_name.get(exp.name)
        if act is None:
            problems.append(f"{where}: missing {kind} {exp.describe()}")
            continue
        if act.dtype != exp.dtype:
            problems.append(f"{where}: {kind} {exp.name} is {act.dtype}, expected {exp.dtype}")
        if len(act.shape) != len(exp.shape):
            problems.append(f"{where}: {kind} {exp.name} has shape [{_dims(act.shape)}], expected [{_dims(exp.shape)}]")
            continue
        for i, (e, a) in enumerate(zip(exp.shape, act.shape)):
            if isinstance(e, int) and isinstance(a, int) and a != e:
                problems.append(
                    f"{where}: {kind} {exp.name} dim {i} is {a}, expected {e} (shape [{_dims(act.shape)}] vs "
                    f"[{_dims(exp.shape)}])"
                )
    if kind == "input":
        extra = [s.describe() for s in actual if s.name not in {e.name for e in expected}]
        if extra:
            problems.append(f"{where}: unexpected {kind}s {', '.join(extra)}")
    return problems


def _dims(shape: tuple[int | str, ...]) -> str:
    return ",".join(str(d) for d in shape)


# --- reading files ----------------------------------------------------------------------------------------------------

def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


_HASHED: dict[tuple[str, int, int, int], str] = {}
"""sha256 of files hashed in this process, by (path, inode, size, mtime): a backend built twice hashes once."""


def sha256_file_cached(path: Path) -> str:
    """:func:`sha256_file`, remembered while the file's inode, size and modification time stay the same."""
    st = Path(path).stat()
    key = (str(Path(path).resolve()), st.st_ino, st.st_size, st.st_mtime_ns)
    digest = _HASHED.get(key)
    if digest is None:
        digest = _HASHED[key] = sha256_file(Path(path))
    return digest


def checksum_problem(path: Path, expected: str, what: str) -> str | None:
    """None when ``path`` exists and hashes to ``expected`` (an empty ``expected``: no checksum recorded), else a
    line naming the file, the expected and the actual sha256."""
    if not path.is_file():
        return f"{path}: {what} file missing"
    if not expected:
        return None
    actual = sha256_file_cached(path)
    if actual != expected:
        return (f"{path}: sha256 differs from the manifest (expected {expected}, actual {actual}; the file changed "
                "or is truncated: export it again)")
    return None


def verify_model_file(path: str | Path) -> None:
    """Before a session is created for ``path``: when the ``manifest.json`` beside it lists the file (as a model or
    as a model's external data), check it and that model's other files against their sha256. Raises
    :class:`ModelChecksumError`; a file no manifest lists is not checked (an ONNX file used on its own)."""
    path = Path(path)
    if not (path.parent / MANIFEST_NAME).is_file():
        return
    manifest = load_manifest(path.parent)
    for key, entry in sorted(manifest.models.items()):
        if path.name == entry.file or path.name in entry.data_files:
            checks = [(manifest.path(entry.file), entry.sha256, f"model {key!r}")]
            checks += [(manifest.path(n), d, f"external data of {entry.file}") for n, d in entry.data_files.items()]
            problems = [p for p in (checksum_problem(f, digest, what) for f, digest, what in checks) if p]
            if problems:
                raise ModelChecksumError(f"{manifest.root}: not loading {path.name}: " + "; ".join(problems))


def verify_checksums(manifest: Manifest) -> None:
    """Check every model file, external data file and asset of ``manifest`` against its sha256 before anything is
    loaded from them (the onnx backend calls this before it creates a session). Raises
    :class:`ModelChecksumError` listing every mismatch."""
    checks = []
    for key, entry in sorted(manifest.models.items()):
        checks.append((manifest.path(entry.file), entry.sha256, f"model {key!r}"))
        checks += [(manifest.path(n), d, f"external data of {entry.file}") for n, d in sorted(entry.data_files.items())]
    checks += [(manifest.path(n), d, "asset") for n, d in sorted(manifest.assets.items())]
    problems = [p for p in (checksum_problem(path, digest, what) for path, digest, what in checks) if p]
    if problems:
        raise ModelChecksumError(f"{manifest.root}: {len(problems)} file(s) do not match {MANIFEST_NAME}: "
                                 + "; ".join(problems))


def read_onnx_signature(path: Path) -> tuple[list[TensorSpec], list[TensorSpec], list[str]]:
    """``(inputs, outputs, external data files)`` of an ONNX file, without loading its weights.

    Uses ``onnx`` when installed (fast, reads only the graph), else builds an onnxruntime session.
    Raises :class:`ModelDirError` naming the file when it cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelDirError(f"{path}: file not found")
    try:
        import onnx
    except ImportError:
        onnx = None
    if onnx is not None:
        try:
            proto = onnx.load(str(path), load_external_data=False)
        except Exception as exc:  # protobuf raises DecodeError and others
            raise ModelDirError(f"{path}: not a readable ONNX model ({type(exc).__name__}: {exc})") from None
        init_names = {t.name for t in proto.graph.initializer}
        inputs = [_spec_from_value_info(v, onnx) for v in proto.graph.input if v.name not in init_names]
        outputs = [_spec_from_value_info(v, onnx) for v in proto.graph.output]
        data = sorted({e.value for t in proto.graph.initializer for e in t.external_data if e.key == "location"})
        return inputs, outputs, data
    from opennerf_core.backends.onnx_runtime import create_session, session_signature  # lazy: needs onnxruntime

    inputs, outputs = session_signature(create_session(path, providers=["CPUExecutionProvider"]))
    return inputs, outputs, []


def _spec_from_value_info(value, onnx) -> TensorSpec:
    ttype = value.type.tensor_type
    dims: list[int | str] = []
    for i, d in enumerate(ttype.shape.dim):
        if d.HasField("dim_value"):
            dims.append(int(d.dim_value))
        else:
            dims.append(d.dim_param or f"d{i}")
    dtype = onnx.helper.tensor_dtype_to_np_dtype(ttype.elem_type).name
    return TensorSpec(value.name, tuple(dims), dtype)


def make_entry(models_dir: Path, key: str, file: str, config: dict[str, Any] | None = None,
               sha256: str | None = None) -> ModelEntry:
    """Describe an exported file: its signature (read back from the file), checksums and ``config``.

    ``sha256``: the file's checksum when the exporter already has it (saves reading gigabytes twice).
    """
    root = Path(models_dir)
    inputs, outputs, data = read_onnx_signature(root / file)
    data_files = {name: sha256_file(root / name) for name in data}
    digest = sha256 or sha256_file(root / file)
    return ModelEntry(key, file, inputs, outputs, digest, data_files, dict(config or {}))


_EXPORT_DICT_FIELDS = ("role", "file", "inputs", "outputs", "sha256")


def entry_from_export(models_dir: Path, item: ModelEntry | dict[str, Any]) -> ModelEntry:
    """A :class:`ModelEntry` from an exporter's result: an entry as is, or a dict with ``role`` (the key),
    ``file``, optionally ``sha256``, and any other fields, which become the entry's ``config``. The signature is
    always read back from the file, so the manifest describes what is on disk."""
    if isinstance(item, ModelEntry):
        return item
    if "role" not in item or "file" not in item:
        raise ModelDirError(f"exported model description {item!r}: needs 'role' and 'file'")
    config = {k: v for k, v in item.items() if k not in _EXPORT_DICT_FIELDS}
    return make_entry(Path(models_dir), str(item["role"]), str(item["file"]), config, item.get("sha256"))


# --- reading and writing the manifest ---------------------------------------------------------------------------------

def load_manifest(models_dir: str | Path) -> Manifest:
    """Parse ``DIR/manifest.json``; raises :class:`ModelDirError` naming the directory or the bad field."""
    root = Path(models_dir)
    path = root / MANIFEST_NAME
    if not root.is_dir():
        raise ModelDirError(f"{root}: models directory not found (create one with `opennerf models export --out DIR`)")
    if not path.is_file():
        raise ModelDirError(f"{path}: no manifest; is {root} a models directory written by `opennerf models export`?")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelDirError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ModelDirError(f"{path}: format {got!r}, expected {FORMAT!r}")
    manifest = Manifest(root=root, assets=dict(data.get("assets", {})), info=dict(data.get("info", {})))
    for key, raw in dict(data.get("models", {})).items():
        try:
            manifest.models[key] = ModelEntry.from_dict(key, raw)
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelDirError(f"{path}: model {key!r} is malformed ({type(exc).__name__}: {exc})") from None
    return manifest


def save_manifest(manifest: Manifest) -> Path:
    path = manifest.root / MANIFEST_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest.to_dict(), indent=2) + "\n")
    tmp.replace(path)  # atomic: a reader never sees half a manifest
    return path


def update_manifest(
    models_dir: str | Path,
    entries: list[ModelEntry | dict[str, Any]] = (),
    assets: dict[str, str] | None = None,
    info: dict[str, Any] | None = None,
) -> Manifest:
    """Merge entries (or exporter dicts, see :func:`entry_from_export`), assets and info into ``DIR/manifest.json``
    (created if missing), so that exporting CLIP and SAM in separate runs builds one directory."""
    root = Path(models_dir)
    root.mkdir(parents=True, exist_ok=True)
    manifest = load_manifest(root) if (root / MANIFEST_NAME).is_file() else Manifest(root=root)
    for item in entries:
        entry = entry_from_export(root, item)
        manifest.models[entry.key] = entry
    manifest.assets.update(assets or {})
    manifest.info.update(info or {})
    save_manifest(manifest)
    return manifest
