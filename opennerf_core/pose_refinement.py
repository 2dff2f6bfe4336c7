"""Camera poses refined against the field: poses from structure from motion are right to about a per cent of the
trajectory (a few pixels at 200x150), which blurs the field and misplaces every held-out view's answer.

Two uses of one parametrisation (nerfstudio's ``SO3xR3`` camera optimiser): a pose correction ``delta`` = (omega,
tau), a rotation vector and a translation in the camera's own frame, applied on the right, ``c2w' = c2w @ [exp(omega)
| tau]``.

- **During training** (``TrainerConfig.refine_poses``) each keyframe's correction is optimised jointly with the field
  from the same loss (:class:`PoseAdam` keeps its Adam state in the keyframe store, so it follows the keyframes when
  they are added or removed); :func:`bake` folds the corrections into the keyframes' poses.
- **For a held-out view** :func:`align_view` optimises one correction with the field frozen, photometrically (and on
  sensor depth where the view has it), as BARF and NeRF-- evaluate views whose poses are estimated: the held-out
  image's colour is an input, its masks are not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from opennerf_core.geometry import pixel_rays


def correction_matrix(delta: Tensor) -> Tensor:
    """[N, 6] (rotation vector, translation) -> [N, 4, 4] rigid transforms (differentiable; exp of the skew
    matrix by ``torch.linalg.matrix_exp``, exact at zero)."""
    w = delta[:, :3]
    zero = torch.zeros_like(w[:, 0])
    skew = torch.stack([torch.stack([zero, -w[:, 2], w[:, 1]], -1),
                        torch.stack([w[:, 2], zero, -w[:, 0]], -1),
                        torch.stack([-w[:, 1], w[:, 0], zero], -1)], dim=1)
    rot = torch.linalg.matrix_exp(skew)
    top = torch.cat([rot, delta[:, 3:, None]], dim=2)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=delta.dtype, device=delta.device).expand(len(delta), 1, 4)
    return torch.cat([top, bottom], dim=1)


def corrected(c2w: Tensor, delta: Tensor) -> Tensor:
    """c2w [N, 4, 4] with the corrections delta [N, 6] applied on the right (in the camera's frame)."""
    return c2w @ correction_matrix(delta.to(c2w.dtype))


@dataclass
class PoseRefinementConfig:
    """Pose corrections learnt with the field (training) and for held-out views (evaluation)."""

    start_step: int = 50
    """Training steps before the keyframes' corrections start to move: a field of a few steps explains nothing yet,
    and a pose fitted to it would only follow its noise."""
    every: int = 4
    """Keyframe corrections take a step every this many training steps: a step whose rays carry a pose gradient
    reads the grids with gradients (eager, not the compiled kernel) and back-propagates into every sample's
    position: 70 % more time per step in one measurement on this CPU (80x60 test scene, 300 steps, 54 s against
    32 s), so every 4th step should cost about a quarter of that (not measured on its own)."""
    lr_rotation: float = 5e-4
    """Adam learning rate of the rotation vectors (radians per step)."""
    lr_translation: float = 1e-3
    """Adam learning rate of the translations (metres, or SfM units, per step)."""
    align_iters: int = 60
    """Steps of a held-out view's alignment."""
    align_rays: int = 1024
    """Pixels of the view per alignment step."""
    align_lr_scale: float = 4.0
    """A held-out view's alignment uses the training learning rates times this (few steps, a frozen field)."""


class PoseAdam:
    """Adam on the keyframes' pose corrections, its state in the store's ``pose`` slot: [N, 4, 6] rows (delta, first
    moment, second moment, step count in element 0)."""

    BETAS = (0.9, 0.999)
    EPS = 1e-12

    def __init__(self, config: PoseRefinementConfig) -> None:
        self.config = config

    def lr(self, device: torch.device) -> Tensor:
        c = self.config
        return torch.tensor([c.lr_rotation] * 3 + [c.lr_translation] * 3, dtype=torch.float32, device=device)

    @torch.no_grad()
    def step(self, state: Tensor, grad: Tensor) -> None:
        """One Adam step of every keyframe's correction (``state`` [N, 4, 6], updated in place; ``grad`` [N, 6]).
        A keyframe without rays in this step keeps its correction and moments."""
        b1, b2 = self.BETAS
        touched = grad.abs().sum(dim=1) > 0
        if not bool(touched.any()):
            return
        s = state[touched]
        g = grad[touched].to(s.dtype)
        count = s[:, 3, 0] + 1.0
        s[:, 1] = b1 * s[:, 1] + (1 - b1) * g
        s[:, 2] = b2 * s[:, 2] + (1 - b2) * g * g
        m_hat = s[:, 1] / (1 - b1 ** count)[:, None]
        v_hat = s[:, 2] / (1 - b2 ** count)[:, None]
        s[:, 0] -= self.lr(s.device) * m_hat / (v_hat.sqrt() + self.EPS)
        s[:, 3, 0] = count
        state[touched] = s


def align_view(model, sampling, K: np.ndarray, c2w: np.ndarray, rgb: np.ndarray, depth: np.ndarray | None,
               config: PoseRefinementConfig, device: torch.device, seed: int = 0,
               coarse_samples: int = 64) -> tuple[np.ndarray, dict[str, float]]:
    """The pose of a view (``K``, ``c2w``, its recorded ``rgb`` [H, W, 3] uint8 and optional z-``depth``) that best
    explains its colour (and depth) in the frozen field: ``config.align_iters`` Adam steps of one correction on a
    fixed random set of ``config.align_rays`` pixels (one objective throughout), the learning rates decaying to 0 on
    a cosine. A correction that does not lower the loss on those pixels is not applied. Returns the corrected c2w
    and ``{"rotation_deg", "translation", "loss_before", "loss_after"}``."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    H, W = rgb.shape[:2]
    pick = torch.randperm(H * W, generator=gen)[: config.align_rays]
    v, u = (pick // W).to(device), (pick % W).to(device)
    Kt = torch.as_tensor(np.asarray(K, np.float32), device=device)
    base = torch.as_tensor(np.asarray(c2w, np.float32), device=device)[None]
    target = torch.as_tensor(np.ascontiguousarray(rgb), device=device)[v, u].float() / 255.0
    z = torch.as_tensor(np.asarray(depth, np.float32), device=device)[v, u] if depth is not None else None
    rot = torch.zeros(1, 3, device=device, requires_grad=True)
    trans = torch.zeros(1, 3, device=device, requires_grad=True)
    scale = config.align_lr_scale
    lrs = (config.lr_rotation * scale, config.lr_translation * scale)
    opt = torch.optim.Adam([{"params": [rot], "lr": lrs[0]}, {"params": [trans], "lr": lrs[1]}], eps=1e-12)
    iters = max(0, config.align_iters)
    history: list[float] = []
    for it in range(iters + 1):
        loss = _view_loss(model, sampling, Kt, corrected(base, torch.cat([rot, trans], dim=1)), u, v, target, z,
                          coarse_samples)
        history.append(float(loss.detach()))
        if it == iters:
            break  # the last pass only measures
        for group, lr in zip(opt.param_groups, lrs):
            group["lr"] = lr * 0.5 * (1.0 + math.cos(math.pi * it / iters))
        rot.grad, trans.grad = torch.autograd.grad(loss, [rot, trans])
        opt.step()
    delta = torch.cat([rot, trans], dim=1).detach()
    if history[-1] >= history[0]:
        delta = torch.zeros_like(delta)
    final = corrected(base, delta)[0].cpu().numpy().astype(np.float64)
    return final, {"rotation_deg": float(np.degrees(np.linalg.norm(delta[0, :3].cpu().numpy()))),
                   "translation": float(np.linalg.norm(delta[0, 3:].cpu().numpy())),
                   "loss_before": history[0], "loss_after": min(history[0], history[-1])}


def _view_loss(model, sampling, K: Tensor, c2w: Tensor, u: Tensor, v: Tensor, rgb: Tensor, z: Tensor | None,
               coarse_samples: int) -> Tensor:
    """RGB MSE (+ 0.05 x L1 of the depth where ``z`` is known) of the pixels (u, v) seen from c2w [1, 4, 4]."""
    from opennerf_core.rendering import estimate_surface, render_rays
    from opennerf_core.training import surface_distance

    o, d, cos = pixel_rays(K, c2w.expand(len(u), 4, 4), u, v)
    with torch.no_grad():
        surface = estimate_surface(model, o.detach(), d.detach(), coarse_samples,
                                   occupancy_bins=sampling.occupancy_bins)
    out = render_rays(model, o, d, surface, sampling, with_features=False, jitter=False)
    loss = F.mse_loss(out.rgb, rgb)
    if z is not None:
        t = surface_distance(z, cos)
        ok = torch.isfinite(t) & torch.isfinite(out.depth)
        if bool(ok.any()):
            loss = loss + DEPTH_WEIGHT * (out.depth[ok] - t[ok]).abs().mean()
    return loss


DEPTH_WEIGHT = 0.05
"""Weight of the depth L1 (metres) against the colour MSE in a view's alignment (the training's depth weight)."""


__all__ = ["PoseAdam", "PoseRefinementConfig", "align_view", "correction_matrix", "corrected"]
