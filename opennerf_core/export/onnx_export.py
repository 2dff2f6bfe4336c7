"""One call to ``torch.onnx.export`` for every exporter of the project, plus a check of the result against torch."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_OPSET = 17
"""ONNX opset of the exported files (onnxruntime >= 1.14 runs it; 17 has LayerNormalization)."""


def export_module(
    module,
    args: tuple,
    path: str | Path,
    input_names: list[str],
    output_names: list[str],
    dynamic_axes: dict[str, dict[int, str]] | None = None,
    opset: int = DEFAULT_OPSET,
) -> Path:
    """Export ``module(*args)`` to ``path`` with the TorchScript-based exporter (``dynamo=False``).

    Why not the dynamo exporter: it is twice as slow on ViT-B-32 here, writes weights to a separate ``.data`` file
    even for small models, and needs onnxscript; the TorchScript exporter traces these towers exactly. It falls back
    to dynamo only where a future torch has dropped the old one.
    """
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = module.eval()
    fastpath = torch.backends.mha.get_fastpath_enabled()
    # nn.MultiheadAttention's fused inference kernel has no ONNX symbolic: trace the plain ops instead
    torch.backends.mha.set_fastpath_enabled(False)
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer warns about each Python int it freezes and torch warns that dynamo=False is deprecated
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(
                module, args, str(path), input_names=input_names, output_names=output_names,
                dynamic_axes=dynamic_axes, opset_version=opset, do_constant_folding=True, dynamo=False,
            )
        except (TypeError, NotImplementedError, RuntimeError) as exc:
            if "dynamo" not in str(exc).lower() and "torchscript" not in str(exc).lower():
                raise
            shapes = _dynamic_shapes(module, args, input_names, dynamic_axes)
            torch.onnx.export(module, args, str(path), input_names=input_names, output_names=output_names,
                              dynamic_shapes=shapes, opset_version=opset, dynamo=True, external_data=False)
        finally:
            torch.backends.mha.set_fastpath_enabled(fastpath)
    return path


def _dynamic_shapes(module, args, input_names, dynamic_axes):
    import torch

    if not dynamic_axes:
        return None
    dims: dict[str, Any] = {}
    return tuple(
        {axis: dims.setdefault(label, torch.export.Dim(label)) for axis, label in dynamic_axes.get(name, {}).items()}
        or None
        for name in input_names[: len(args)]
    )


def max_abs_difference(path: str | Path, module, args: tuple, input_names: list[str]) -> float:
    """Largest absolute difference between the ONNX file (onnxruntime, CPU) and ``module`` on ``args``."""
    import torch

    from opennerf_core.backends.onnx_runtime import create_session

    session = create_session(path, providers=["CPUExecutionProvider"])
    feeds = {name: a.detach().cpu().numpy() for name, a in zip(input_names, args)}
    got = session.run(None, feeds)
    with torch.no_grad():
        ref = module(*args)
    refs = ref if isinstance(ref, (tuple, list)) else (ref,)
    return float(max(np.abs(g - r.detach().cpu().numpy()).max() for g, r in zip(got, refs)))


def checked_difference(path: str | Path, module, args: tuple, input_names: list[str], tolerance: float,
                       error: type[Exception] = ValueError) -> float:
    """:func:`max_abs_difference`, raising ``error`` (naming the file) above ``tolerance``."""
    diff = max_abs_difference(path, module, args, input_names)
    if diff > tolerance:
        raise error(f"{path}: onnxruntime differs from torch by {diff:.2e} (> {tolerance:g})")
    return diff
