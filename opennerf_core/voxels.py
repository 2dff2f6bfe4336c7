"""A dense voxel grid read trilinearly by gathering its 8 corners, with a sparse gradient.

Why not ``F.grid_sample``: its backward writes a dense gradient the size of the grid (tens of millions of values)
at every step, and the optimiser must then scan it; a training step touches a few hundred thousand voxels. Gathering
rows with ``F.embedding(sparse=True)`` gives a gradient that holds only the touched rows, which
:class:`opennerf_core.optim.LazyGridAdam` updates directly. Reading matches ``grid_sample(..., align_corners=True)``
inside the grid (tested); outside it returns zeros.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_CORNERS = torch.tensor([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])  # [8, 3]


class VoxelGrid(nn.Module):
    """``channels`` values at each of ``nx * ny * nz`` voxel corners, stored as rows [V, C] (x fastest)."""

    def __init__(self, shape: tuple[int, int, int], channels: int, init: float = 0.0, noise: float = 0.0) -> None:
        super().__init__()
        nx, ny, nz = (int(s) for s in shape)
        if min(nx, ny, nz) < 2:
            raise ValueError(f"VoxelGrid: every axis needs at least 2 voxels, got {shape}")
        self.shape = (nx, ny, nz)
        weight = torch.full((nx * ny * nz, channels), float(init))
        if noise > 0:
            weight += torch.randn_like(weight) * noise
        self.weight = nn.Parameter(weight)

    @property
    def channels(self) -> int:
        return int(self.weight.shape[1])

    def corner_indices(self, coords: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """coords [N, 3] in [-1, 1] -> (rows [N, 8], trilinear weights [N, 8], inside [N])."""
        dims = torch.tensor(self.shape, device=coords.device, dtype=coords.dtype)
        p = (coords + 1.0) * 0.5 * (dims - 1)  # [N, 3]
        inside = ((coords >= -1.0) & (coords <= 1.0)).all(dim=-1)
        base = torch.minimum(p.floor().clamp_min(0), dims - 2)
        frac = (p - base).clamp(0.0, 1.0)
        base = base.long()
        corners = _CORNERS.to(coords.device)
        idx3 = base[:, None, :] + corners[None, :, :]  # [N, 8, 3]
        nx, ny, _ = self.shape
        rows = idx3[..., 0] + nx * (idx3[..., 1] + ny * idx3[..., 2])
        w = torch.where(corners[None].bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(dim=-1)  # [N, 8]
        return rows, w * inside[:, None].to(w.dtype), inside

    def forward(self, coords: Tensor) -> Tensor:
        """[N, 3] coordinates in [-1, 1] -> [N, C] trilinear values (zeros outside)."""
        rows, w, _ = self.corner_indices(coords)
        values = F.embedding(rows, self.weight, sparse=True)  # [N, 8, C]
        return (values * w[..., None]).sum(dim=1)

    def as_volume(self) -> Tensor:
        """[1, C, nz, ny, nx] view for ``grid_sample`` (reference and tests)."""
        nx, ny, nz = self.shape
        return self.weight.t().reshape(1, self.channels, nz, ny, nx)

    def voxel_rows(self, ix: Tensor, iy: Tensor, iz: Tensor) -> Tensor:
        nx, ny, _ = self.shape
        return ix + nx * (iy + ny * iz)
