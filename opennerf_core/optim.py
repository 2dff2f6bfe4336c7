"""An Adam variant for dense voxel grids: it updates only the voxels a step touched, and it normalises each grid's
gradient by one running RMS for the whole grid instead of one per value.

Why not plain Adam: a step reads a few hundred thousand voxels of grids with tens of millions of values, so dense
Adam would read and write every value and both moments each step, which dominates a step on a CPU. And Adam's
per-value normalisation turns the first, tiny gradient of a voxel that a ray barely touched (a sample of weight 1e-4
in front of a surface) into a full-size step of +-lr: on grids that are visited sparsely this paints noise into the
field. One RMS per grid keeps the relative size of the gradients (voxels that matter move more), stays free of the
loss's scale, and costs nothing.
"""

from __future__ import annotations

import torch

from opennerf_core.grid_kernels import fast_adam_rows


class LazyGridAdam(torch.optim.Optimizer):
    """Momentum per value, second moment per grid, over parameters shaped [1, C, *spatial]; voxels whose gradient is
    zero in a step are left untouched (their momentum is not decayed)."""

    def __init__(self, params, lr: float = 1e-2, betas: tuple[float, float] = (0.9, 0.99), eps: float = 1e-30,
                 max_step: float = 5.0):
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps, "max_step": max_step})

    @torch.no_grad()
    def step(self, closure=None):  # noqa: ANN001 - torch's signature
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if p.grad.is_sparse and p.grad.is_coalesced():
                    # Rows [V, C] read through SparseBlockGrid: each touched row once, already summed.
                    rows, g = p.grad._indices()[0], p.grad._values()
                    self._update(p, p.data, rows, g, group, rows_first=True)
                elif p.grad.is_sparse:
                    # An embedding lookup's gradient lists (row, value) pairs with repeats.
                    # Summing them in a persistent buffer and flagging rows avoids coalesce()'s sort.
                    rows, g = self._sum_sparse(p)
                    self._update(p, p.data, rows, g, group, rows_first=True)
                else:
                    # [1, C, *spatial] (or any layout whose dim 1 is the channel): find the touched voxels.
                    channels = p.shape[1]
                    dense = p.grad.view(channels, -1)
                    rows = torch.nonzero(dense.abs().amax(dim=0) > 0, as_tuple=True)[0]
                    self._update(p, p.data.view(channels, -1), rows, dense[:, rows].t(), group, rows_first=False)
        return None

    @torch.no_grad()
    def reset_rows(self, p: torch.Tensor, rows: torch.Tensor) -> None:
        """Forget the momentum of ``rows`` of a [V, C] parameter (a block-sparse grid freed them for reuse)."""
        m = self.state.get(p, {}).get("m")
        if m is not None:
            rows = rows[rows < m.shape[0]].to(m.device)
            m[rows] = 0.0

    def _sum_sparse(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Uncoalesced sparse gradient of p [V, C] -> (touched rows [T], summed gradient [T, C])."""
        grad = p.grad
        idx, vals = grad._indices()[0], grad._values()
        state = self.state[p]
        if "buffer" not in state or state["buffer"].shape != p.data.shape:  # new, or the grid grew
            state["buffer"] = torch.zeros_like(p.data)
            state["flag"] = torch.zeros(p.shape[0], dtype=torch.bool, device=p.device)
        buf, flag = state["buffer"], state["flag"]
        buf.index_add_(0, idx, vals)
        flag[idx] = True
        rows = torch.nonzero(flag, as_tuple=True)[0]
        flag[rows] = False
        g = buf[rows]
        buf[rows] = 0.0
        return rows, g

    def _update(self, p, table, rows, g, group, rows_first: bool) -> None:  # noqa: ANN001
        """Adam-like step on ``rows`` of ``table`` ([V, C] when rows_first, else [C, V]) with gradients g [T, C]."""
        if rows.numel() == 0:
            return
        b1, b2 = group["betas"]
        state = self.state[p]
        if "m" not in state:
            state["m"] = torch.zeros_like(table)
            state["v"] = 0.0
            state["t"] = 0
        elif state["m"].shape != table.shape:  # a block-sparse grid grew: new rows start without momentum
            m = torch.zeros_like(table)
            old = state["m"]
            if rows_first:
                m[: old.shape[0]] = old
            else:
                m[:, : old.shape[1]] = old
            state["m"] = m
        state["t"] += 1
        t = state["t"]
        state["v"] = b2 * state["v"] + (1 - b2) * float(g.pow(2).mean())
        rms = (state["v"] / (1 - b2**t)) ** 0.5 + group["eps"]
        m = state["m"]
        # The momentum of a voxel starts at zero: correct it by the global step, like Adam's bias term.
        scale = 1.0 / ((1 - b1**t) * rms)
        if rows_first:
            fast_adam_rows(table, m, rows, g.to(table.dtype), float(b1),
                           torch.tensor(scale, dtype=table.dtype, device=table.device),
                           torch.tensor(group["lr"], dtype=table.dtype, device=table.device), float(group["max_step"]))
            return
        mt = m[:, rows].t().mul_(b1).add_(g, alpha=1 - b1)
        m[:, rows] = mt.t()
        update = (mt * scale).clamp_(-group["max_step"], group["max_step"]) * group["lr"]
        table[:, rows] -= update.t()
