"""Export the video-segmentation tracker's memory readout (and, for tests and benchmarks, a key encoder) to ONNX.

``tracker_readout.onnx`` is the space-time memory readout of STM / STCN / XMem: every cell of the new frame attends
to its ``top_k`` most similar memory cells (affinity over a temperature), and reads the softmax-
weighted mean of their values (the fractions of each track id in those cells). The affinity is STCN's negative squared
L2 distance (the cosine, for L2-normalised keys such as CLIP's):

    query_keys [Q, C], memory_keys [M, C], memory_values [M, T] -> values [Q, T]

It has no weights; ``top_k`` and ``temperature`` are baked in and written to the manifest. The keys come from a dense
model of the models directory: ``tracker_keys`` when exported (any key encoder with the ``image -> keys [N, h, w, C]``
layout, e.g. an XMem/STCN key encoder or a DINO ViT), else the CLIP dense tower ``clip_dense`` (no extra weights).
See :mod:`opennerf_core.backends.propagation_tracker`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

READOUT_FILE = "tracker_readout.onnx"
KEYS_FILE = "tracker_keys.onnx"
VERIFY_TOLERANCE = 1e-4


class TrackerExportError(ValueError):
    """An export that cannot be done as asked (the message says why)."""


def memory_readout_module(top_k: int = 5, temperature: float = 0.05):
    """The readout as a torch module (the reference the ONNX file is checked against)."""
    import torch
    from torch import nn

    if top_k < 1:
        raise TrackerExportError(f"top_k={top_k}: expected at least 1")
    if not temperature > 0:
        raise TrackerExportError(f"temperature={temperature}: expected > 0")

    class MemoryReadout(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.top_k = int(top_k)
            self.temperature = float(temperature)

        def forward(self, query_keys, memory_keys, memory_values):
            # STCN's negative squared L2 distance; |q|^2 is the same for a whole row, so softmax drops it. For
            # L2-normalised keys this is the cosine with half the temperature.
            m2 = (memory_keys * memory_keys).sum(dim=1)  # [M]
            affinity = (2.0 * (query_keys @ memory_keys.transpose(0, 1)) - m2[None, :]) / self.temperature
            top, idx = affinity.topk(self.top_k, dim=1)  # [Q, k]
            weights = torch.softmax(top, dim=1)
            return (weights[..., None] * memory_values[idx]).sum(dim=1)  # [Q, T]

    return MemoryReadout()


def colour_keys_module(grid: tuple[int, int] = (24, 32), position_weight: float = 0.5):
    """A key encoder without weights: per cell, the mean colour (of the normalised image) and the cell's position.

    Not a learned model: it stands in for a real key encoder in tests and benchmarks on the generated scenes, where
    no trained weights are available offline (random weights give random keys).
    """
    import torch
    from torch import nn

    h, w = (int(v) for v in grid)

    class ColourKeys(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            ys = torch.linspace(-1.0, 1.0, h)[:, None].expand(h, w)
            xs = torch.linspace(-1.0, 1.0, w)[None, :].expand(h, w)
            self.register_buffer("position", torch.stack([xs, ys], dim=-1) * float(position_weight))  # [h, w, 2]

        def forward(self, image):
            pooled = nn.functional.adaptive_avg_pool2d(image, (h, w)).permute(0, 2, 3, 1)  # [N, h, w, 3]
            pos = self.position[None].expand(image.shape[0], h, w, 2)
            return torch.cat([pooled, pos], dim=-1)

    return ColourKeys()


def export_tracker(
    out_dir: str | Path,
    top_k: int = 5,
    temperature: float = 0.05,
    *,
    opset: int = 17,
    verify: bool = True,
) -> list[Any]:
    """Write ``tracker_readout.onnx`` into ``out_dir`` and merge its entry into the manifest.

    Returns the manifest entries written. With ``verify`` the ONNX output is compared with the torch module's
    (raises :class:`TrackerExportError` beyond 1e-4).
    """
    import torch

    from opennerf_core.backends.manifest import make_entry, update_manifest
    from opennerf_core.export.onnx_export import export_module

    out = Path(out_dir)
    module = memory_readout_module(top_k, temperature)
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(50, 16, generator=g), torch.randn(3 * top_k + 7, 16, generator=g),
            torch.rand(3 * top_k + 7, 5, generator=g))
    names = ["query_keys", "memory_keys", "memory_values"]
    path = export_module(module, args, out / READOUT_FILE, names, ["values"],
                         {"query_keys": {0: "Q", 1: "C"}, "memory_keys": {0: "M", 1: "C"},
                          "memory_values": {0: "M", 1: "T"}, "values": {0: "Q", 1: "T"}}, opset)
    diff = _verify(verify, path, module, args, names)
    entry = make_entry(out, "tracker_readout", path.name,
                       {"top_k": int(top_k), "temperature": float(temperature), "method": "space-time memory readout"})
    update_manifest(out, [entry], info={"tracker": {"readout": READOUT_FILE, "top_k": int(top_k),
                                                    "temperature": float(temperature), "opset": opset,
                                                    "max_abs_difference_vs_torch": diff}})
    return [entry]


def export_colour_keys(out_dir: str | Path, input_size: tuple[int, int] = (240, 320), grid: tuple[int, int] = (24, 32),
                       position_weight: float = 0.5, *, opset: int = 17, verify: bool = True) -> list[Any]:
    """Write :func:`colour_keys_module` as ``tracker_keys.onnx`` (``image [N, 3, H, W] -> keys [N, h, w, 5]``)."""
    import torch

    from opennerf_core.backends.manifest import make_entry, update_manifest
    from opennerf_core.export.onnx_export import export_module

    out = Path(out_dir)
    h, w = (int(v) for v in input_size)
    module = colour_keys_module(grid, position_weight)
    image = torch.randn(1, 3, h, w, generator=torch.Generator().manual_seed(0))
    path = export_module(module, (image,), out / KEYS_FILE, ["image"], ["keys"],
                         {"image": {0: "batch"}, "keys": {0: "batch"}}, opset)
    _verify(verify, path, module, (image,), ["image"])
    config = {"input_size": [h, w], "grid": [int(grid[0]), int(grid[1])], "patch_size": h // int(grid[0]),
              "mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25], "interpolation": "bilinear",
              "embedding_dim": 5, "method": "colour_position"}
    entry = make_entry(out, "tracker_keys", path.name, config)
    update_manifest(out, [entry])
    return [entry]


def _verify(verify: bool, path: Path, module, args: tuple, names: list[str]) -> float | None:
    if not verify:
        return None
    from opennerf_core.export.onnx_export import checked_difference

    return checked_difference(path, module, args, names, VERIFY_TOLERANCE, TrackerExportError)
