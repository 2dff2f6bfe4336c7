"""Ray sampling and volume rendering of the embedding field (the paper's eq. 1 and 2)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from opennerf_core.field import EmbeddingField


@dataclass
class SamplingConfig:
    """Where samples go along each ray."""

    num_uniform: int = 8
    """Stratified samples between the ray's entry and exit of the scene box."""
    num_surface: int = 16
    """Samples around the known surface depth (sensor or rendered); rays without one get uniform samples instead."""
    surface_width_voxels: float = 3.0
    """Half-width of the surface band, in voxels."""
    near: float = 0.05
    """No sample closer than this to the camera (metres)."""
    min_weight: float = 1e-4
    """Colour and embedding are evaluated only at samples whose weight exceeds this."""
    max_range: float = 10.0
    """No sample farther than this from the camera (metres): the map may be far larger than what one ray sees."""


def ray_box_intersection(origins: Tensor, dirs: Tensor, aabb: Tensor, near: float,
                         max_range: float = float("inf")) -> tuple[Tensor, Tensor]:
    """Slab test: [N] entry and exit distances of rays in the box (exit <= entry where they miss), the exit at most
    ``max_range`` from the origin."""
    inv = 1.0 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t0 = (aabb[0] - origins) * inv
    t1 = (aabb[1] - origins) * inv
    t_near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(near)
    t_far = torch.maximum(t0, t1).amin(dim=-1).clamp_max(max_range)
    return t_near, t_far


def sample_ts(
    t_near: Tensor, t_far: Tensor, surface_t: Tensor | None, config: SamplingConfig, voxel: float,
    jitter: bool | torch.Generator,
) -> Tensor:
    """[N, S] sorted distances: stratified uniform samples plus a band around ``surface_t`` ([N], NaN = unknown).

    ``jitter``: False puts each sample at its stratum's middle; True draws its offset from torch's global generator;
    a (CPU) ``torch.Generator`` draws from that one, so a seeded trainer renders the same samples on every run.
    """
    n = t_near.shape[0]
    s_u, s_s = config.num_uniform, config.num_surface
    total = s_u + s_s
    far = torch.maximum(t_far, t_near + 1e-3)

    def stratified(lo: Tensor, hi: Tensor, k: int) -> Tensor:
        base = torch.arange(k, dtype=lo.dtype, device=lo.device)[None, :]
        if isinstance(jitter, torch.Generator):
            off = torch.rand(n, k, dtype=lo.dtype, generator=jitter).to(lo.device)
        elif jitter:
            off = torch.rand(n, k, dtype=lo.dtype, device=lo.device)
        else:
            off = torch.full((n, k), 0.5, dtype=lo.dtype, device=lo.device)
        return lo[:, None] + (hi - lo)[:, None] * (base + off) / k

    if surface_t is None or s_s == 0:
        return stratified(t_near, far, total)
    has = torch.isfinite(surface_t)
    ts_uniform_all = stratified(t_near, far, total)
    band = config.surface_width_voxels * voxel
    centre = torch.where(has, surface_t, t_near)
    ts_band = stratified((centre - band).clamp_min(config.near), centre + band, s_s)
    ts_mixed = torch.cat([stratified(t_near, far, s_u), ts_band], dim=1)
    ts = torch.where(has[:, None], ts_mixed, ts_uniform_all)
    return ts.sort(dim=1).values


def render_weights(sigma: Tensor, ts: Tensor) -> Tensor:
    """Density [N, S] at distances [N, S] -> weights T_n * alpha_n [N, S] (eq. 1)."""
    deltas = torch.cat([ts[:, 1:] - ts[:, :-1], torch.full_like(ts[:, :1], 1e-3)], dim=1).clamp_min(0.0)
    alpha = 1.0 - torch.exp(-sigma * deltas)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1] + 1e-10], dim=1), dim=1)
    return alpha * trans


@dataclass
class RenderOutputs:
    rgb: Tensor | None
    """[N, 3] composited over the learned background colour"""
    depth: Tensor
    """[N] expected distance along the ray (divide by nothing: callers convert to z with the ray's cos)"""
    opacity: Tensor
    """[N] accumulated weight"""
    features: Tensor | None
    """[N, C] integrated embedding features (weights detached: no gradient reaches density)"""
    embeddings: dict[str, Tensor] = field(default_factory=dict)
    """level -> [N, D] rendered embedding"""
    t_far: Tensor | None = None
    """[N] where each ray leaves the scene box"""


def render_rays(
    model: EmbeddingField,
    origins: Tensor,
    dirs: Tensor,
    surface_t: Tensor | None,
    config: SamplingConfig,
    levels: tuple[str, ...] = (),
    with_color: bool = True,
    with_features: bool = True,
    jitter: bool | torch.Generator = False,
) -> RenderOutputs:
    """Render rays [N, 3]: colour, depth, opacity and the integrated embedding features/levels.

    Density is read at every sample; colour and embedding features only where the sample's weight exceeds
    ``config.min_weight`` (the rest contribute nothing visible), which on a CPU is most of the saving.
    """
    t_near, t_far = ray_box_intersection(origins, dirs, model.aabb, config.near, config.max_range)
    ts = sample_ts(t_near, t_far, surface_t, config, model.voxel_size, jitter)  # [N, S]
    hit = (t_far > t_near).to(ts.dtype)
    n, s = ts.shape
    points = (origins[:, None, :] + dirs[:, None, :] * ts[..., None]).reshape(-1, 3)
    sigma = model.density(points).view(n, s) * hit[:, None]
    weights = render_weights(sigma, ts)  # [N, S]
    opacity = weights.sum(dim=1)
    depth = (weights * ts).sum(dim=1) + (1.0 - opacity) * t_far.clamp_min(t_near)
    flat_w = weights.reshape(-1)
    live = torch.nonzero(flat_w.detach() > config.min_weight, as_tuple=True)[0]  # [L]
    ray_of = torch.div(live, s, rounding_mode="floor")
    rgb = None
    if with_color:
        colors = model.color(points[live], dirs[ray_of])  # [L, 3]
        rgb = torch.zeros(n, 3, dtype=ts.dtype, device=ts.device).index_add(0, ray_of, flat_w[live, None] * colors)
        rgb = rgb + (1.0 - opacity)[:, None] * model.env_color_at(dirs)
    features = None
    embeddings: dict[str, Tensor] = {}
    if with_features:
        # The paper keeps the embedding branch from disturbing the NeRF: its loss must not reach density.
        w = flat_w.detach()[live]
        feats = model.embedding_features(points[live])  # [L, C]
        features = torch.zeros(n, feats.shape[1], dtype=ts.dtype, device=ts.device).index_add(
            0, ray_of, w[:, None] * feats
        )
        op = opacity.detach()
        for level in levels:
            embeddings[level] = model.decode_embedding(features, level, op, dirs)
    return RenderOutputs(rgb=rgb, depth=depth, opacity=opacity, features=features, embeddings=embeddings, t_far=t_far)


@torch.no_grad()
def estimate_surface(model: EmbeddingField, origins: Tensor, dirs: Tensor, num_samples: int = 128,
                     near: float = 0.05, max_range: float = SamplingConfig.max_range) -> Tensor:
    """Distance [N] where each ray's transmittance falls below 0.5, from density alone (NaN: the ray stays
    transparent). Used as the surface for a second, band-limited pass when no sensor depth is given."""
    t_near, t_far = ray_box_intersection(origins, dirs, model.aabb, near, max_range)
    n = t_near.shape[0]
    base = (torch.arange(num_samples, dtype=origins.dtype, device=origins.device) + 0.5) / num_samples
    far = torch.maximum(t_far, t_near + 1e-3)
    ts = t_near[:, None] + (far - t_near)[:, None] * base[None, :]
    points = (origins[:, None, :] + dirs[:, None, :] * ts[..., None]).reshape(-1, 3)
    sigma = model.density(points).view(n, num_samples) * (t_far > t_near).to(ts.dtype)[:, None]
    weights = render_weights(sigma, ts)
    cum = weights.cumsum(dim=1)
    idx = (cum < 0.5).sum(dim=1).clamp_max(num_samples - 1)
    t = ts.gather(1, idx[:, None])[:, 0]
    return torch.where(cum[:, -1] >= 0.5, t, torch.full_like(t, float("nan")))
