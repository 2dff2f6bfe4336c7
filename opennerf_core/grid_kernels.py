"""The CPU kernels of the block-sparse grids, each one function of plain tensors: the index arithmetic of a grid read
(:meth:`SparseBlockGrid.corner_rows`: for every point the rows of its voxel's 8 corners and their trilinear
weights), the scatter of its backward pass (:func:`scatter_corner_gradients`) and the optimiser's step on the rows a
step touched (:func:`adam_rows`, for :class:`opennerf_core.optim.LazyGridAdam`).

On the CPU each runs compiled by ``torch.compile`` (:class:`CompiledKernel`). The grid read: inductor fuses its ~40
element-wise operations on [N, 8] tensors into one loop; measured on this 2-core CPU for 262,144 points (a training
step's density samples), 46-91 ms eager, 18 ms compiled, with identical rows and weights, when the density reads were
about a third of a training step without depth (since then halved again by arithmetic in float32 and int32, see the
function). The scatter and the optimiser's step: the products fused into the scatters (figures at each kernel). The
first calls compile (~30 s here; inductor's cache on disk makes later processes faster), so the node warms them up
at start (:func:`warm_up`). Where compiling fails (no C++ compiler, an unsupported platform) or
``OPENNERF_COMPILE=0`` is set, the eager functions run, with one log line each. On other devices they run eagerly.
"""

from __future__ import annotations

import logging
import os
import threading

import torch
from torch import Tensor

log = logging.getLogger("opennerf_core.grid_kernels")


def corner_rows_weights(points: Tensor, index: Tensor, lo: Tensor, dims: Tensor, voxel: Tensor, n: int,
                        null_row: int) -> tuple[Tensor, Tensor]:
    """[N, 3] world points -> (rows [N, 8] int64, trilinear weights [N, 8]; corner order x fastest). ``index`` is
    the block map's flat int32 index (slot per block, -1 where unallocated) over ``dims`` [3] blocks from block
    ``lo`` [3]; ``voxel`` (0-d) the layer's voxel edge and ``n`` its corners per block edge. A corner in an
    unallocated block, or outside the index, gets row ``null_row`` and weight 0."""
    # The voxel and block arithmetic is done in the points' float type (exact for cells within 2^24 voxels of the
    # origin, 167 km at 1 cm; farther ones fall outside the index anyway) and the flat offsets in int32: int64
    # division does not vectorise, and this form took half the time compiled (97,000 points: 5-7 ms against 11-12 ms
    # for the int64 form, a probe; bench/bench_grid_kernels.py times this form compiled against eager).
    p = points / voxel
    cell = torch.floor(p)
    frac = p - cell
    block = torch.floor(cell / n)  # [N, 3] block of the lower corner
    local_f = cell - block * n  # [N, 3] its place in the block
    edge = (local_f == n - 1).to(torch.int32)  # per axis: the upper corner lies in the next block
    rel_f = block - lo.to(p.dtype)
    inside = ((rel_f >= 0) & (rel_f < dims.to(p.dtype) - 1)).all(dim=-1)  # +1 stays inside the index
    rel = torch.where(inside[:, None], rel_f, torch.zeros_like(rel_f)).to(torch.int32)
    local = torch.where(inside[:, None], local_f, torch.zeros_like(local_f)).to(torch.int32)
    sy, sx = dims[2].to(torch.int32), (dims[1] * dims[2]).to(torch.int32)
    flat = rel[:, 0] * sx + rel[:, 1] * sy + rel[:, 2]
    lower = local[:, 0] + n * (local[:, 1] + n * local[:, 2])
    wx = (1.0 - frac[:, 0], frac[:, 0])
    wy = (1.0 - frac[:, 1], frac[:, 1])
    wz = (1.0 - frac[:, 2], frac[:, 2])
    rows, weights = [], []
    for corner in range(8):
        cx, cy, cz = corner & 1, (corner >> 1) & 1, (corner >> 2) & 1
        nx, ny, nz = edge[:, 0] * cx, edge[:, 1] * cy, edge[:, 2] * cz  # steps into the next block
        slot = index[flat + nx * sx + ny * sy + nz]
        valid = inside & (slot >= 0)
        # the corner's place in its block: one step on, or back to the block's start in the next block
        place = lower + (cx - n * nx) + n * (cy - n * ny) + n * n * (cz - n * nz)
        null = torch.full_like(slot, null_row, dtype=torch.int64)
        rows.append(torch.where(valid, slot.long() * (n**3) + place, null))
        weights.append(wz[cz] * wy[cy] * wx[cx] * valid.to(frac.dtype))
    return torch.stack(rows, dim=1), torch.stack(weights, dim=1)


def scatter_corner_gradients(total: Tensor, touched: Tensor, rows: Tensor, w: Tensor, grad_out: Tensor) -> None:
    """The backward pass of a grid read, in place: ``total[rows[i, k]] += w[i, k] * grad_out[i]`` for every point i
    and corner k, and ``touched[rows] = True``. ``total`` [V, C], ``touched`` [V] bool, ``rows`` [N, 8] int64, ``w``
    [N, 8], ``grad_out`` [N, C], all of one dtype and device. Compiled, the product is fused into the scatter (no
    [N, 8, C] temporary); eagerly it is made corner by corner above ``CORNER_VALUES_BYTES``."""
    flat = rows.reshape(-1)
    total.index_put_((flat,), (w[..., None] * grad_out[:, None, :]).reshape(flat.shape[0], -1), accumulate=True)
    touched.index_fill_(0, flat, True)


CORNER_VALUES_BYTES = 8 << 20
"""Up to this size the eager backward pass adds the [N, 8, C] corner gradients at once (faster for a few channels);
above it, corner by corner, so that a step's reads make no temporaries of ~100 MB."""


def _scatter_eager(total: Tensor, touched: Tensor, rows: Tensor, w: Tensor, grad_out: Tensor) -> None:
    if rows.numel() * total.shape[1] * total.element_size() <= CORNER_VALUES_BYTES:
        scatter_corner_gradients(total, touched, rows, w, grad_out)
        return
    for k in range(rows.shape[1]):  # [N, C] at a time
        total.index_add_(0, rows[:, k], grad_out * w[:, k : k + 1])
    touched.index_fill_(0, rows.reshape(-1), True)


class CompiledKernel:
    """``torch.compile(function, dynamic=True)`` for float32 CPU tensors that need no gradient, made on the first call;
    ``eager`` (the same arithmetic) otherwise, where ``OPENNERF_COMPILE=0`` is set, or once compiling failed (one log
    line). Calls are serialised: a compiled function's first call is not safe from two threads."""

    def __init__(self, function, eager, what: str) -> None:  # noqa: ANN001 - plain functions of tensors
        self.function, self.eager, self.what = function, eager, what
        self.compiled = None  # the compiled function once made; False when compiling failed or is switched off
        self._lock = threading.Lock()

    def _kernel(self):  # noqa: ANN202 - the compiled callable, or None for eager
        if self.compiled is None:
            if os.environ.get("OPENNERF_COMPILE", "1") == "0":
                self.compiled = False
            else:
                self.compiled = torch.compile(self.function, dynamic=True)
        return self.compiled or None

    def __call__(self, first: Tensor, *args):  # noqa: ANN002, ANN204 - the function's own arguments and result
        if first.device.type != "cpu" or first.dtype != torch.float32 or (first.requires_grad
                                                                            and torch.is_grad_enabled()):
            return self.eager(first, *args)
        with self._lock:
            kernel = self._kernel()
            if kernel is None:
                return self.eager(first, *args)
            try:
                with torch.no_grad():
                    return kernel(first, *args)
            except Exception as exc:  # noqa: BLE001 - any compiler failure falls back to the same arithmetic, eagerly
                self.compiled = False
                log.warning("torch.compile of the %s failed (%s: %s); they run eagerly (slower on the CPU)", self.what,
                            type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
                return self.eager(first, *args)


fast_corner_rows_weights = CompiledKernel(corner_rows_weights, corner_rows_weights, "grid reads")
""":func:`corner_rows_weights`, compiled on the CPU (see the module's docstring)."""
fast_scatter_corner_gradients = CompiledKernel(scatter_corner_gradients, _scatter_eager, "grid gradients")
""":func:`scatter_corner_gradients`, compiled on the CPU. ``bench/bench_grid_kernels.py`` (this 2-core CPU, one
thread, the touched flags included): 49,000 points of 8 and 16 channels 22.2 and 14.2 ms compiled against 52.5 and
31.9 ms eagerly; 97,000 of one channel 15.4 against 12.9 ms (slower: the density grids could stay eager). The
scatter was about a fifth of a training step without depth."""


def adam_rows(table: Tensor, m: Tensor, rows: Tensor, g: Tensor, b1: float, scale: Tensor, lr: Tensor,
              max_step: float) -> None:
    """One step on the distinct ``rows`` [T] of ``table`` [V, C] with gradients ``g`` [T, C], in place: the momentum
    ``m`` [V, C] of those rows becomes ``b1 m + (1 - b1) g``, and the rows move by ``-lr clamp(m scale, +-max_step)``
    (``scale``: Adam's bias correction over the grid's RMS; ``scale`` and ``lr`` are 0-d tensors, so that a compiled
    kernel is not made again when they change)."""
    mt = m[rows] * b1 + g * (1.0 - b1)
    m.index_put_((rows,), mt)
    table.index_put_((rows,), -(mt * scale).clamp(-max_step, max_step) * lr, accumulate=True)


fast_adam_rows = CompiledKernel(adam_rows, adam_rows, "grid optimiser steps")
""":func:`adam_rows`, compiled on the CPU: the gather, the update and both scatters in one loop.
``bench/bench_grid_kernels.py`` (one thread): 100,000 rows of 8 channels 13.5 ms against 30.9 ms eagerly, 60,000 of
16 5.8 against 15.5 ms; 200,000 of one channel 5.3 against 3.9 ms (slower)."""


def warm_up() -> bool:
    """Compile the CPU kernel now (a few points through it), so the first training step does not wait for it.
    Returns whether the compiled kernel is in use."""
    index = torch.full((27,), -1, dtype=torch.int32)
    index[13] = 0
    fast_corner_rows_weights(torch.full((8, 3), 0.15), index, torch.zeros(3, dtype=torch.int64),
                             torch.full((3,), 3, dtype=torch.int64), torch.tensor(0.1), 2, 8)
    rows = torch.zeros((4, 8), dtype=torch.int64)
    fast_scatter_corner_gradients(torch.zeros(2, 3), torch.zeros(2, dtype=torch.bool), rows, torch.ones(4, 8),
                                  torch.ones(4, 3))
    fast_adam_rows(torch.zeros(2, 3), torch.zeros(2, 3), torch.tensor([1]), torch.ones(1, 3), 0.9, torch.tensor(1.0),
                   torch.tensor(0.1), 5.0)
    return bool(fast_corner_rows_weights.compiled)


__all__ = ["CompiledKernel", "adam_rows", "corner_rows_weights", "fast_adam_rows", "fast_corner_rows_weights",
           "fast_scatter_corner_gradients", "scatter_corner_gradients", "warm_up"]
