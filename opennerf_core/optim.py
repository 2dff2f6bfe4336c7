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


class LazyGridAdam(torch.optim.Optimizer):
    """Momentum per value, second moment per grid, over parameters shaped [1, C, *spatial]; voxels whose gradient is
    zero in a step are left untouched (their momentum is not decayed)."""

    def __init__(self, params, lr: float = 1e-2, betas: tuple[float, float] = (0.9, 0.99), eps: float = 1e-30,
                 max_step: float = 5.0):
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps, "max_step": max_step})

    @torch.no_grad()
    def step(self, closure=None):  # noqa: ANN001 - torch's signature
        for group in self.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                channels = p.shape[1]
                grad = p.grad.view(channels, -1)  # [C, V]
                touched = torch.nonzero(grad.abs().amax(dim=0) > 0, as_tuple=True)[0]  # [T]
                if touched.numel() == 0:
                    continue
                state = self.state[p]
                if not state:
                    state["m"] = torch.zeros_like(grad)
                    state["v"] = 0.0
                    state["t"] = 0
                state["t"] += 1
                t = state["t"]
                g = grad[:, touched]
                state["v"] = b2 * state["v"] + (1 - b2) * float(g.pow(2).mean())
                rms = (state["v"] / (1 - b2**t)) ** 0.5 + group["eps"]
                m = state["m"]
                mt = m[:, touched].mul_(b1).add_(g, alpha=1 - b1)
                m[:, touched] = mt
                # The momentum of a voxel starts at zero: correct it by the global step, like Adam's bias term.
                update = (mt / (1 - b1**t) / rms).clamp_(-group["max_step"], group["max_step"])
                flat = p.data.view(channels, -1)
                flat[:, touched] = flat[:, touched] - group["lr"] * update
        return None
