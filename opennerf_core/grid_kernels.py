"""The index arithmetic of a block-sparse grid read (:meth:`SparseBlockGrid.corner_rows`): for every point the rows
of its voxel's 8 corners and their trilinear weights, as one function of plain tensors.

On the CPU it runs compiled by ``torch.compile`` (inductor fuses its ~40 element-wise operations on [N, 8] tensors
into one loop). Measured on this 2-core CPU for 262,144 points (a training step's density samples): 46-91 ms eager,
18 ms compiled, with identical rows and weights; the density reads were about a third of a training step without
depth. The first call compiles (~30 s here; inductor's cache on disk makes later processes faster), so the node warms
it up at start (:func:`warm_up`). Where compiling fails (no C++ compiler, an unsupported platform) or
``OPENNERF_COMPILE=0`` is set, the eager function runs, with one log line. On other devices it runs eagerly.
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
    p = points / voxel
    base = torch.floor(p)
    frac = p - base
    cell = base.long()
    block = torch.div(cell, n, rounding_mode="floor")  # [N, 3] block of the lower corner
    local = cell - block * n  # [N, 3] its place in the block
    edge = (local == n - 1).long()  # per axis: the upper corner lies in the next block
    rel = block - lo
    inside = ((rel >= 0) & (rel < dims - 1)).all(dim=-1)  # +1 stays inside the index
    rel = torch.where(inside[:, None], rel, torch.zeros_like(rel))
    sy, sx = dims[2], dims[1] * dims[2]
    flat = rel[:, 0] * sx + rel[:, 1] * sy + rel[:, 2]
    lower = local[:, 0] + n * (local[:, 1] + n * local[:, 2])
    wx = (1.0 - frac[:, 0], frac[:, 0])
    wy = (1.0 - frac[:, 1], frac[:, 1])
    wz = (1.0 - frac[:, 2], frac[:, 2])
    rows, weights = [], []
    for corner in range(8):
        cx, cy, cz = corner & 1, (corner >> 1) & 1, (corner >> 2) & 1
        nx, ny, nz = edge[:, 0] * cx, edge[:, 1] * cy, edge[:, 2] * cz  # steps into the next block
        slot = index[flat + nx * sx + ny * sy + nz].long()
        valid = inside & (slot >= 0)
        # the corner's place in its block: one step on, or back to the block's start in the next block
        place = lower + (cx - n * nx) + n * (cy - n * ny) + n * n * (cz - n * nz)
        rows.append(torch.where(valid, slot * (n**3) + place, torch.full_like(slot, null_row)))
        weights.append(wz[cz] * wy[cy] * wx[cx] * valid.to(frac.dtype))
    return torch.stack(rows, dim=1), torch.stack(weights, dim=1)


_lock = threading.Lock()
_compiled = None  # the compiled function once made; False when compiling failed or is switched off


def _kernel():  # noqa: ANN202 - the compiled callable, or None for eager
    global _compiled
    if _compiled is None:
        if os.environ.get("OPENNERF_COMPILE", "1") == "0":
            _compiled = False
        else:
            _compiled = torch.compile(corner_rows_weights, dynamic=True)
    return _compiled or None


def fast_corner_rows_weights(points: Tensor, index: Tensor, lo: Tensor, dims: Tensor, voxel: Tensor, n: int,
                             null_row: int) -> tuple[Tensor, Tensor]:
    """:func:`corner_rows_weights`, compiled for float32 points on the CPU that need no gradient; eager otherwise or
    where compiling failed. Calls are serialised (a compiled function's first call is not safe from two threads)."""
    args = (points, index, lo, dims, voxel, n, null_row)
    if points.device.type != "cpu" or points.dtype != torch.float32 or (points.requires_grad
                                                                         and torch.is_grad_enabled()):
        return corner_rows_weights(*args)
    global _compiled
    with _lock:
        kernel = _kernel()
        if kernel is None:
            return corner_rows_weights(*args)
        try:
            with torch.no_grad():
                return kernel(*args)
        except Exception as exc:  # noqa: BLE001 - any compiler failure falls back to the same function, eagerly
            _compiled = False
            log.warning("torch.compile of the grid reads failed (%s: %s); they run eagerly (slower on the CPU)",
                        type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
            return corner_rows_weights(*args)


def warm_up() -> bool:
    """Compile the CPU kernel now (a few points through it), so the first training step does not wait for it.
    Returns whether the compiled kernel is in use."""
    index = torch.full((27,), -1, dtype=torch.int32)
    index[13] = 0
    fast_corner_rows_weights(torch.full((8, 3), 0.15), index, torch.zeros(3, dtype=torch.int64),
                             torch.full((3,), 3, dtype=torch.int64), torch.tensor(0.1), 2, 8)
    return bool(_compiled)


__all__ = ["corner_rows_weights", "fast_corner_rows_weights", "warm_up"]
