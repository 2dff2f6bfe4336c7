"""``opennerf models check``: a models directory validated against its manifest and the backends' required
signatures (files present, checksums, each ONNX file's inputs and outputs, the CLIP towers' sizes agreeing)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from opennerf_core.backends.manifest import (
    MANIFEST_NAME,
    REQUIRED_SIGNATURES,
    Manifest,
    ModelDirError,
    ModelEntry,
    checksum_problem,
    compare_specs,
    describe_specs,
    load_manifest,
    read_onnx_signature,
)


@dataclass
class CheckReport:
    """What ``opennerf models check`` found."""

    models_dir: Path
    lines: list[str] = field(default_factory=list)
    """One line per model or file that passed, for the user."""
    problems: list[str] = field(default_factory=list)
    """Each problem names the file and what was expected."""
    warnings: list[str] = field(default_factory=list)
    """Usable but suspicious (random weights of a test export)."""

    @property
    def ok(self) -> bool:
        return not self.problems

    def format(self) -> str:
        out = [f"models directory {self.models_dir}:"]
        out += [f"  ok       {line}" for line in self.lines]
        out += [f"  warning  {line}" for line in self.warnings]
        out += [f"  ERROR    {line}" for line in self.problems]
        out.append("  => OK" if self.ok else f"  => {len(self.problems)} problem(s)")
        return "\n".join(out)


def check_model_dir(models_dir: str | Path, verify_checksums: bool = True) -> CheckReport:
    """Validate a models directory: manifest, files present, checksums, each file's signature against the manifest
    and the manifest against the role's required signature (:data:`REQUIRED_SIGNATURES`), and config consistency."""
    report = CheckReport(Path(models_dir))
    _import_signature_modules()
    try:
        manifest = load_manifest(models_dir)
    except ModelDirError as exc:
        report.problems.append(str(exc))
        return report
    if not manifest.models:
        report.problems.append(f"{manifest.path(MANIFEST_NAME)}: lists no models")
    for _key, entry in sorted(manifest.models.items()):
        report.problems += _check_entry(manifest, entry, verify_checksums, report)
    for name, digest in sorted(manifest.assets.items()):
        report.problems += _check_file(manifest.path(name), digest, verify_checksums, "asset")
        if manifest.path(name).is_file():
            report.lines.append(f"asset {name}")
    report.problems += _check_clip_consistency(manifest)
    for family, info in sorted(manifest.info.items()):
        if isinstance(info, dict) and info.get("weights") == "random":
            report.warnings.append(f"{family}: exported with random weights (a test export; embeddings mean nothing)")
    return report


_SIGNATURE_MODULES = ("opennerf_core.backends.onnx_proposer",)
"""Backend modules that register the required signatures of their roles (numpy-only imports)."""


def _import_signature_modules() -> None:
    import importlib

    for name in _SIGNATURE_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:  # a backend that is not there has nothing to require
            pass


def _check_file(path: Path, digest: str, verify: bool, what: str) -> list[str]:
    problem = checksum_problem(path, digest if verify else "", what)
    return [problem] if problem else []


def _check_entry(manifest: Manifest, entry: ModelEntry, verify: bool, report: CheckReport) -> list[str]:
    path = manifest.path(entry.file)
    problems = _check_file(path, entry.sha256, verify, f"model {entry.key!r}")
    for name, digest in entry.data_files.items():
        problems += _check_file(manifest.path(name), digest, verify, f"external data of {entry.file}")
    if problems:
        return problems
    required = REQUIRED_SIGNATURES.get(entry.key)
    if required is not None:
        where = f"{manifest.path(MANIFEST_NAME)} [{entry.key}]"
        problems += compare_specs(required[0], entry.inputs, where, "input")
        problems += compare_specs(required[1], entry.outputs, where, "output")
    try:
        inputs, outputs, _ = read_onnx_signature(path)
    except ModelDirError as exc:
        return problems + [str(exc)]
    expect_in = required[0] if required is not None else entry.inputs
    expect_out = required[1] if required is not None else entry.outputs
    file_problems = compare_specs(expect_in, inputs, str(path), "input")
    file_problems += compare_specs(expect_out, outputs, str(path), "output")
    # the manifest must also describe this very file (fixed sizes the backends rely on)
    file_problems += compare_specs(entry.inputs, inputs, f"{path} vs manifest", "input")
    file_problems += compare_specs(entry.outputs, outputs, f"{path} vs manifest", "output")
    if file_problems:
        want = f"inputs {describe_specs(expect_in)}; outputs {describe_specs(expect_out)}"
        file_problems.append(f"{path}: expected signature for {entry.key!r}: {want}")
        return problems + file_problems
    if not problems:
        report.lines.append(f"{entry.key:12s} {entry.file}: {describe_specs(inputs)} -> {describe_specs(outputs)}")
    return problems


def _check_clip_consistency(manifest: Manifest) -> list[str]:
    """Sizes the CLIP encoders rely on: image input size, one embedding dimension, the tokenizer vocabulary."""
    problems = []
    where = manifest.path(MANIFEST_NAME)
    dims = {}
    for key in ("clip_image", "clip_text", "clip_dense"):
        if key not in manifest.models:
            continue
        entry = manifest.models[key]
        dim = entry.config.get("embedding_dim")
        if not isinstance(dim, int):
            problems.append(f"{where} [{key}]: config.embedding_dim missing (expected an int)")
            continue
        dims[key] = dim
        out_dim = entry.outputs[0].shape[-1] if entry.outputs and entry.outputs[0].shape else None
        if isinstance(out_dim, int) and out_dim != dim:
            problems.append(f"{where} [{key}]: output dim {out_dim} != config.embedding_dim {dim}")
    if len(set(dims.values())) > 1:
        problems.append(f"{where}: CLIP towers disagree on the embedding dimension: {dims}")
    for key, fields in (("clip_image", ("image_size", "mean", "std")), ("clip_dense", ("input_size", "mean", "std")),
                        ("clip_text", ("context_length", "vocab_file"))):
        if key in manifest.models:
            missing = [f for f in fields if f not in manifest.models[key].config]
            if missing:
                problems.append(f"{where} [{key}]: config lacks {', '.join(missing)}")
    if "clip_text" in manifest.models:
        vocab = manifest.models["clip_text"].config.get("vocab_file")
        if vocab and vocab not in manifest.assets:
            problems.append(f"{where} [clip_text]: vocab_file {vocab!r} is not listed in assets")
    return problems
