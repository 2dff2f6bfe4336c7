"""onnxruntime behind a lazy import: sessions that pick CUDA when it is there, and checked model signatures.

Execution providers: ``CUDAExecutionProvider`` then ``CPUExecutionProvider`` when the installed onnxruntime has CUDA
(the ``onnxruntime-gpu`` wheel), else CPU only. Override per model with ``providers=[...]`` or for the whole process
with ``OPENNERF_ORT_PROVIDERS=CPUExecutionProvider`` (comma-separated, in priority order).
"""

from __future__ import annotations

import os
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from opennerf_core.backends.manifest import (
    ModelDirError,
    ModelEntry,
    TensorSpec,
    compare_specs,
    describe_specs,
    verify_model_file,
)

PROVIDERS_ENV = "OPENNERF_ORT_PROVIDERS"


class ModelSignatureError(ModelDirError):
    """A model file's inputs/outputs, or the arrays fed to it, do not match what was expected."""


def onnxruntime() -> ModuleType:
    """The onnxruntime module, imported on first use with an error that says how to install it."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ImportError(
            "the onnx backends need onnxruntime: pip install -r requirements/models.txt "
            "(or onnxruntime-gpu for CUDA)"
        ) from None
    return ort


def choose_providers(requested: list[str] | tuple[str, ...] | None = None) -> list[str]:
    """Execution providers in priority order: ``requested``, else $OPENNERF_ORT_PROVIDERS, else CUDA (if available)
    and CPU. Raises ValueError naming the available ones when a requested provider is missing."""
    available = onnxruntime().get_available_providers()
    if requested is None and os.environ.get(PROVIDERS_ENV):
        requested = [p.strip() for p in os.environ[PROVIDERS_ENV].split(",") if p.strip()]
    if requested:
        missing = [p for p in requested if p not in available]
        if missing:
            raise ValueError(
                f"onnxruntime execution provider(s) {', '.join(missing)} not available; "
                f"this onnxruntime has: {', '.join(available)}"
            )
        return list(requested)
    preferred = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
    return preferred or list(available)


def create_session(path: str | Path, providers: list[str] | None = None, intra_op_threads: int | None = None):
    """An ``onnxruntime.InferenceSession`` for ``path``; errors name the file."""
    ort = onnxruntime()
    path = Path(path)
    if not path.is_file():
        raise ModelDirError(f"{path}: model file not found (export it with `opennerf models export`)")
    verify_model_file(path)  # the manifest's sha256 first: a changed or truncated file never reaches onnxruntime
    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only: ORT warns about every unused initializer otherwise
    if intra_op_threads:
        options.intra_op_num_threads = int(intra_op_threads)
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=choose_providers(providers))
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph/... types
        raise ModelDirError(f"{path}: onnxruntime cannot load it ({type(exc).__name__}: {exc})") from None


_ORT_TYPES = {
    "tensor(float)": "float32",
    "tensor(float16)": "float16",
    "tensor(double)": "float64",
    "tensor(int64)": "int64",
    "tensor(int32)": "int32",
    "tensor(uint8)": "uint8",
    "tensor(bool)": "bool",
}


def session_signature(session) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """The inputs and outputs of a session as :class:`TensorSpec` lists."""

    def spec(node) -> TensorSpec:
        shape = tuple(d if isinstance(d, int) else str(d or f"d{i}") for i, d in enumerate(node.shape))
        return TensorSpec(node.name, shape, _ORT_TYPES.get(node.type, node.type))

    return [spec(i) for i in session.get_inputs()], [spec(o) for o in session.get_outputs()]


class OnnxModel:
    """One ONNX file behind a session created on first use, checked against the signature it must have.

    ``run`` validates the fed arrays (names, dtypes, ranks, fixed sizes) so that a wrong call fails with a message
    naming the file and the expected tensors instead of an onnxruntime traceback.
    """

    def __init__(
        self,
        path: str | Path,
        inputs: list[TensorSpec] | tuple[TensorSpec, ...] | None = None,
        outputs: list[TensorSpec] | tuple[TensorSpec, ...] | None = None,
        providers: list[str] | None = None,
        intra_op_threads: int | None = None,
    ):
        self.path = Path(path)
        self.expected_inputs = list(inputs) if inputs is not None else None
        self.expected_outputs = list(outputs) if outputs is not None else None
        self.providers = providers
        self.intra_op_threads = intra_op_threads
        self._session = None
        self.inputs: list[TensorSpec] = []
        self.outputs: list[TensorSpec] = []

    @classmethod
    def from_entry(cls, root: str | Path, entry: ModelEntry, required: tuple | None = None, **options: Any):
        """A model of a manifest entry; ``required`` ``(inputs, outputs)`` defaults to the entry's own."""
        inputs, outputs = required if required is not None else (entry.inputs, entry.outputs)
        return cls(Path(root) / entry.file, inputs, outputs, **options)

    def load(self) -> OnnxModel:
        if self._session is None:
            session = create_session(self.path, self.providers, self.intra_op_threads)
            self.inputs, self.outputs = session_signature(session)
            problems = []
            if self.expected_inputs is not None:
                problems += compare_specs(self.expected_inputs, self.inputs, str(self.path), "input")
            if self.expected_outputs is not None:
                problems += compare_specs(self.expected_outputs, self.outputs, str(self.path), "output")
            if problems:
                raise ModelSignatureError(
                    "; ".join(problems)
                    + f". Expected inputs {describe_specs(self.expected_inputs or [])}, outputs "
                    f"{describe_specs(self.expected_outputs or [])}; the file has inputs {describe_specs(self.inputs)}"
                    f", outputs {describe_specs(self.outputs)}"
                )
            self._session = session
        return self

    @property
    def session(self):
        return self.load()._session

    @property
    def active_providers(self) -> list[str]:
        return list(self.session.get_providers())

    def run(self, feeds: dict[str, np.ndarray], output_names: list[str] | None = None) -> dict[str, np.ndarray]:
        """Run the model; returns ``{output name: array}``."""
        session = self.session
        self._check_feeds(feeds)
        names = output_names or [o.name for o in self.outputs]
        values = session.run(names, feeds)
        return dict(zip(names, values))

    def _check_feeds(self, feeds: dict[str, np.ndarray]) -> None:
        given = [TensorSpec(k, tuple(int(d) for d in np.shape(v)), np.asarray(v).dtype.name) for k, v in feeds.items()]
        problems = compare_specs(self.inputs, given, str(self.path), "input")
        if problems:
            raise ModelSignatureError(
                "; ".join(problems) + f". The model takes {describe_specs(self.inputs)}; got {describe_specs(given)}"
            )
