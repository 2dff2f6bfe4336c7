"""Ray sampling and volume rendering of the embedding field (the paper's eq. 1 and 2)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from opennerf_core.blocks import PointCorners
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
    occupancy_bins: int = 128
    """Each ray is cut into this many bins between its entry and exit of the map's bound and tested against the
    allocated blocks (a bin next to an allocated one counts too): samples go only where the map has blocks, since
    density is zero elsewhere. A map that grows from room to room, or around far triangulated points, would otherwise
    spread a ray's few samples over metres of empty space (0: the whole bound)."""
    num_proposal: int = 32
    """Rays without a known surface (no sensor or triangulated depth): this many density-only samples without
    gradient place the ``num_surface`` samples where the current density puts the ray's weight (hierarchical
    sampling, NeRF's coarse-to-fine; inverse transform of the weights, dilated by one sample and mixed with
    ``proposal_floor`` of the occupied space); 0: those rays get occupancy-stratified samples only."""
    proposal_floor: float = 0.1
    """Share of the proposal distribution kept uniform over the occupied space (where density has not formed yet,
    samples must still find it)."""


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


def _stratified(n: int, k: int, like: Tensor, jitter: bool | torch.Generator) -> Tensor:
    """[n, k] stratified fractions in [0, 1): each stratum's middle (``jitter`` False) or a random offset in it."""
    base = torch.arange(k, dtype=like.dtype, device=like.device)[None, :]
    if isinstance(jitter, torch.Generator):
        off = torch.rand(n, k, dtype=like.dtype, generator=jitter).to(like.device)
    elif jitter:
        off = torch.rand(n, k, dtype=like.dtype, device=like.device)
    else:
        off = torch.full((n, k), 0.5, dtype=like.dtype, device=like.device)
    return (base + off) / k


def sample_pdf(edges: Tensor, weights: Tensor, fractions: Tensor) -> Tensor:
    """Inverse transform sampling of a piecewise-constant density: bin ``edges`` [N, B + 1] (increasing), bin
    ``weights`` [N, B] (>= 0; a ray whose weights sum to 0 is sampled uniformly over its edges' span),
    ``fractions`` [N, K] in [0, 1) -> [N, K] distances (as NeRF's hierarchical sampling)."""
    w = weights.clamp_min(0.0)
    total = w.sum(dim=1, keepdim=True)
    w = torch.where(total > 0, w, (edges[:, 1:] - edges[:, :-1]).clamp_min(0.0) + 1e-12)
    cdf = torch.cumsum(w, dim=1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf / cdf[:, -1:]], dim=1)  # [N, B + 1]
    idx = torch.searchsorted(cdf.contiguous(), fractions.contiguous(), right=True).clamp(1, w.shape[1])
    lo, hi = cdf.gather(1, idx - 1), cdf.gather(1, idx)
    e_lo, e_hi = edges.gather(1, idx - 1), edges.gather(1, idx)
    share = torch.where(hi > lo, (fractions - lo) / (hi - lo).clamp_min(1e-12), torch.zeros_like(lo))
    return e_lo + share.clamp(0.0, 1.0) * (e_hi - e_lo)


def occupied_bins(model: EmbeddingField, origins: Tensor, dirs: Tensor, t_near: Tensor, t_far: Tensor,
                  bins: int) -> tuple[Tensor, Tensor]:
    """Cut each ray [N] between ``t_near`` and ``t_far`` into ``bins`` equal bins and test each bin's centre against
    the map's allocated blocks: ([N, bins + 1] edges, [N, bins] 1.0 where the bin or a neighbour is allocated).
    A ray with no allocated bin gets all ones (its samples read zero density anyway)."""
    edges, _ = _whole(t_near, t_far, bins)
    centres = 0.5 * (edges[:, 1:] + edges[:, :-1])
    points = origins[:, None, :] + dirs[:, None, :] * centres[..., None]  # [N, bins, 3]
    blocks = model.blocks
    keys = torch.floor(points / blocks.block_size).long()
    occ = (blocks.lookup(keys) >= 0).to(t_near.dtype)  # [N, bins]
    # A bin whose centre misses a block may still overlap one: count the neighbours of occupied bins too.
    occ = torch.maximum(occ, F.max_pool1d(occ[:, None], 3, stride=1, padding=1)[:, 0])
    none = occ.sum(dim=1, keepdim=True) == 0
    return edges, torch.where(none, torch.ones_like(occ), occ)


def sample_ts(
    t_near: Tensor, t_far: Tensor, surface_t: Tensor | None, config: SamplingConfig, voxel: float,
    jitter: bool | torch.Generator, occupancy: tuple[Tensor, Tensor] | None = None,
    proposal: Tensor | None = None,
) -> Tensor:
    """[N, S] sorted distances: stratified samples over the ray plus a band around ``surface_t`` ([N], NaN =
    unknown) or, on rays without a surface, the ``proposal`` [N, num_surface] distances (:func:`proposal_samples`;
    without them those rays get stratified samples only).

    ``occupancy``: (edges [N, B + 1], occupied [N, B]) from :func:`occupied_bins`; the stratified samples of rays
    without a surface then cover only the occupied bins (inverse transform of the occupancy), else, as on rays with
    a surface, the whole [t_near, t_far].
    ``jitter``: False puts each sample at its stratum's middle; True draws its offset from torch's global generator;
    a (CPU) ``torch.Generator`` draws from that one, so a seeded trainer renders the same samples on every run.
    """
    n = t_near.shape[0]
    s_u, s_s = config.num_uniform, config.num_surface
    total = s_u + s_s
    far = torch.maximum(t_far, t_near + 1e-3)

    def whole(k: int) -> Tensor:
        return t_near[:, None] + (far - t_near)[:, None] * _stratified(n, k, t_near, jitter)

    def stratified(k: int) -> Tensor:
        return whole(k) if occupancy is None else sample_pdf(occupancy[0], occupancy[1],
                                                             _stratified(n, k, t_near, jitter))

    if s_s == 0 or (surface_t is None and proposal is None):
        return stratified(total)
    has = torch.isfinite(surface_t) if surface_t is not None else torch.zeros(n, dtype=torch.bool,
                                                                            device=t_near.device)
    ts_uniform_all = stratified(total)
    band = config.surface_width_voxels * voxel
    centre = torch.where(has, surface_t, t_near) if surface_t is not None else t_near
    lo = (centre - band).clamp_min(config.near)
    ts_band = lo[:, None] + (centre + band - lo)[:, None] * _stratified(n, s_s, t_near, jitter)
    # Rays with a surface keep their stratified samples over the whole ray, as measured best with depth (over the
    # occupied bins only, the demo with depth lost 2.5 points of AUPRC); the others stay in the occupied bins.
    spread = whole(s_u)
    if proposal is not None:
        ts_band = torch.where(has[:, None], ts_band, proposal)
        if occupancy is not None:
            spread = torch.where(has[:, None], spread, stratified(s_u))
    ts_mixed = torch.cat([spread, ts_band], dim=1)
    mixed = has if proposal is None else torch.ones_like(has)
    ts = torch.where(mixed[:, None], ts_mixed, ts_uniform_all)
    return ts.sort(dim=1).values


@torch.no_grad()
def proposal_samples(model: EmbeddingField, origins: Tensor, dirs: Tensor, occupancy: tuple[Tensor, Tensor],
                     config: SamplingConfig, jitter: bool | torch.Generator) -> Tensor:
    """[N, num_surface] distances drawn where the current density puts each ray's weight: ``num_proposal``
    density-only samples over the occupied bins, their weights dilated by one sample and mixed with
    ``proposal_floor`` of the occupancy, inverted (no gradient: it only decides where the samples go)."""
    n = origins.shape[0]
    edges, occ = occupancy
    ts_p = sample_pdf(edges, occ, _stratified(n, config.num_proposal, edges, jitter))  # [N, P], sorted
    points = (origins[:, None, :] + dirs[:, None, :] * ts_p[..., None]).reshape(-1, 3)
    w = render_weights(model.density(points).view(ts_p.shape), ts_p)  # [N, P]
    w = F.max_pool1d(w[:, None], 3, stride=1, padding=1)[:, 0]
    # Work in occupied distance (the ray with its gaps removed): an interval between two proposal samples on either
    # side of a gap then holds no gap, and the floor is uniform over the occupied space. (The weights above measure
    # intervals in plain distance; weighting them in occupied distance, as the final pass does, was measured on the
    # demo without depth, seed 0, 300 steps: AUPRC 81.7 -> 81.0, FPR95 15.1 -> 14.9, depth AbsRel 0.195 -> 0.241.)
    s_p = occupied_distance(occupancy, ts_p)  # [N, P]
    span = (edges[:, 1:] - edges[:, :-1]).mul(occ).sum(dim=1, keepdim=True).clamp_min(1e-12)
    s_edges = torch.cat([torch.zeros_like(span), 0.5 * (s_p[:, 1:] + s_p[:, :-1]), span], dim=1)  # [N, P + 1]
    width = (s_edges[:, 1:] - s_edges[:, :-1]).clamp_min(0.0)
    total = w.sum(dim=1, keepdim=True)
    share = torch.where(total > 1e-6, w / total.clamp_min(1e-12), torch.zeros_like(w))
    pdf = (1.0 - config.proposal_floor) * share + config.proposal_floor * width / span
    pdf = torch.where(total > 1e-6, pdf, width / span)
    s_new = sample_pdf(s_edges, pdf, _stratified(n, config.num_surface, edges, jitter))
    return sample_pdf(edges, occ, (s_new / span).clamp(0.0, 1.0 - 1e-7))


def occupied_distance(occupancy: tuple[Tensor, Tensor], ts: Tensor) -> Tensor:
    """[N, S] distance along each ray up to ``ts`` [N, S] counted inside occupied bins only (``occupancy`` from
    :func:`occupied_bins`): a sample's interval then spans the allocated space up to the next sample, not a gap."""
    edges, occ = occupancy
    width = (edges[:, 1:] - edges[:, :-1]) * occ  # [N, B]
    cum = torch.cat([torch.zeros_like(width[:, :1]), torch.cumsum(width, dim=1)], dim=1)  # [N, B + 1]
    idx = torch.searchsorted(edges.contiguous(), ts.contiguous(), right=True).clamp(1, occ.shape[1]) - 1
    lo = edges.gather(1, idx)
    bin_width = edges.gather(1, idx + 1) - lo
    inside = torch.minimum((ts - lo).clamp_min(0.0), bin_width)
    return cum.gather(1, idx) + inside * occ.gather(1, idx)


def interval_widths(path: Tensor) -> Tensor:
    """[N, S] each sample's interval: the distance to the next sample along ``path`` [N, S], 1 mm for the last."""
    return torch.cat([path[:, 1:] - path[:, :-1], torch.full_like(path[:, :1], 1e-3)], dim=1).clamp_min(0.0)


def render_weights(sigma: Tensor, ts: Tensor, path: Tensor | None = None) -> Tensor:
    """Density [N, S] at distances [N, S] -> weights T_n * alpha_n [N, S] (eq. 1). ``path`` [N, S]: the distances
    that measure each sample's interval (:func:`occupied_distance`; default ``ts``)."""
    deltas = interval_widths(ts if path is None else path)
    alpha = 1.0 - torch.exp(-sigma * deltas)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1] + 1e-10], dim=1), dim=1)
    return alpha * trans


def free_space_loss(weights: Tensor, ts: Tensor, limit: Tensor) -> Tensor:
    """[N] per ray: the weight of the samples at distances ``ts`` [N, S] nearer than ``limit`` [N], a stretch of the
    ray that the camera saw through to a surface measured behind it (the line-of-sight prior of depth-supervised
    NeRFs: what lies in front of a measured surface is empty). ``weights`` [N, S] as :func:`render_weights`."""
    return (weights * (ts < limit[:, None])).sum(dim=1)


def distortion_loss(weights: Tensor, path: Tensor) -> Tensor:
    """Mip-NeRF 360's distortion loss, [N] per ray: sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 d_i over the
    samples' intervals (``path`` [N, S] their starts, as :func:`render_weights` measures them; m their midpoints,
    d their widths; the last interval is as short as there). Small when a ray's weight sits in one short stretch,
    so it pulls density into one surface and removes floaters. Computed in O(S) with prefix sums."""
    d = interval_widths(path)
    m = path + 0.5 * d
    w_before = torch.cumsum(weights, dim=1) - weights
    wm_before = torch.cumsum(weights * m, dim=1) - weights * m
    cross = 2.0 * (weights * (m * w_before - wm_before)).sum(dim=1)
    return cross + (weights.square() * d).sum(dim=1) / 3.0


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
    ts: Tensor | None = None
    """[N, S] the sample distances"""
    weights: Tensor | None = None
    """[N, S] each sample's weight T_n * alpha_n"""
    path: Tensor | None = None
    """[N, S] the distances that measure each sample's interval (``ts``, or occupied distance)"""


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
    occupancy = _occupancy(model, origins, dirs, t_near, t_far, config.occupancy_bins)
    proposal = None
    if config.num_proposal > 0 and config.num_surface > 0:
        unknown = (torch.ones_like(t_near, dtype=torch.bool) if surface_t is None else ~torch.isfinite(surface_t))
        if bool(unknown.any()):
            far = torch.maximum(t_far, t_near + 1e-3)
            occ = occupancy if occupancy is not None else _whole(t_near, far, config.num_proposal)
            sel = torch.nonzero(unknown, as_tuple=True)[0]
            proposal = torch.zeros(t_near.shape[0], config.num_surface, dtype=t_near.dtype, device=t_near.device)
            proposal[sel] = proposal_samples(model, origins[sel], dirs[sel], (occ[0][sel], occ[1][sel]), config,
                                             jitter)
    ts = sample_ts(t_near, t_far, surface_t, config, model.voxel_size, jitter, occupancy, proposal)  # [N, S]
    hit = (t_far > t_near).to(ts.dtype)
    n, s = ts.shape
    points = PointCorners((origins[:, None, :] + dirs[:, None, :] * ts[..., None]).reshape(-1, 3))
    sigma = model.density(points).view(n, s) * hit[:, None]
    path = ts if occupancy is None else occupied_distance(occupancy, ts)
    weights = render_weights(sigma, ts, path)  # [N, S]
    opacity = weights.sum(dim=1)
    depth = (weights * ts).sum(dim=1) + (1.0 - opacity) * t_far.clamp_min(t_near)
    flat_w = weights.reshape(-1)
    live = torch.nonzero(flat_w.detach() > config.min_weight, as_tuple=True)[0]  # [L]
    ray_of = torch.div(live, s, rounding_mode="floor")
    live_points = points.subset(live)  # colour and embedding read the same corners (the density's where it has them)
    rgb = None
    if with_color:
        colors = model.color(live_points, dirs[ray_of])  # [L, 3]
        rgb = torch.zeros(n, 3, dtype=ts.dtype, device=ts.device).index_add(0, ray_of, flat_w[live, None] * colors)
        rgb = rgb + (1.0 - opacity)[:, None] * model.env_color_at(dirs)
    features = None
    embeddings: dict[str, Tensor] = {}
    if with_features:
        # The paper keeps the embedding branch from disturbing the NeRF: its loss must not reach density.
        w = flat_w.detach()[live]
        feats = model.embedding_features(live_points)  # [L, C]
        features = torch.zeros(n, feats.shape[1], dtype=ts.dtype, device=ts.device).index_add(
            0, ray_of, w[:, None] * feats
        )
        op = opacity.detach()
        for level in levels:
            embeddings[level] = model.decode_embedding(features, level, op, dirs)
    return RenderOutputs(rgb=rgb, depth=depth, opacity=opacity, features=features, embeddings=embeddings, t_far=t_far,
                         ts=ts, weights=weights, path=path)


def _whole(t_near: Tensor, far: Tensor, bins: int) -> tuple[Tensor, Tensor]:
    """Edges [N, bins + 1] over [t_near, far] and all-ones occupancy [N, bins] (no occupancy test)."""
    frac = torch.arange(bins + 1, dtype=t_near.dtype, device=t_near.device) / bins
    edges = t_near[:, None] + (far - t_near)[:, None] * frac[None, :]
    return edges, torch.ones_like(edges[:, 1:])


def _occupancy(model: EmbeddingField, origins: Tensor, dirs: Tensor, t_near: Tensor, t_far: Tensor,
               bins: int) -> tuple[Tensor, Tensor] | None:
    """The rays' occupied bins (:func:`occupied_bins`), None when ``bins`` is 0."""
    if bins <= 0:
        return None
    return occupied_bins(model, origins, dirs, t_near, torch.maximum(t_far, t_near + 1e-3), bins)


SURFACE_SAMPLES = 1 << 17
"""Density samples :func:`estimate_surface` reads at once. A keyframe without depth joins the surface cloud through it
(4,800 rays of 128 samples in the node's soak): read at once, its grid reads made temporaries of ~150 MB, above
glibc's mmap threshold, so the node's resident set jumped by that much every time; in pieces of 131,072 samples each
temporary stays under ~10 MB and reuses the heap's free memory."""


@torch.no_grad()
def estimate_surface(model: EmbeddingField, origins: Tensor, dirs: Tensor, num_samples: int = 128,
                     near: float = 0.05, max_range: float = SamplingConfig.max_range,
                     occupancy_bins: int = SamplingConfig.occupancy_bins) -> Tensor:
    """Distance [N] where each ray's transmittance falls below 0.5, from density alone (NaN: the ray stays
    transparent). Used as the surface for a second, band-limited pass when no sensor depth is given. The samples
    cover the ray's occupied bins (``occupancy_bins``, see :class:`SamplingConfig`; 0: the whole bound). Rays go
    in pieces of at most ``SURFACE_SAMPLES`` samples (the result does not depend on it)."""
    step = max(1, SURFACE_SAMPLES // max(1, num_samples))
    if origins.shape[0] > step:
        return torch.cat([estimate_surface(model, origins[s : s + step], dirs[s : s + step], num_samples, near,
                                           max_range, occupancy_bins) for s in range(0, origins.shape[0], step)])
    t_near, t_far = ray_box_intersection(origins, dirs, model.aabb, near, max_range)
    n = t_near.shape[0]
    far = torch.maximum(t_far, t_near + 1e-3)
    occupancy = _occupancy(model, origins, dirs, t_near, t_far, occupancy_bins)
    if occupancy is None:
        occupancy = _whole(t_near, far, num_samples)
    ts = sample_pdf(occupancy[0], occupancy[1], _stratified(n, num_samples, t_near, False))
    points = (origins[:, None, :] + dirs[:, None, :] * ts[..., None]).reshape(-1, 3)
    sigma = model.density(points).view(n, num_samples) * (t_far > t_near).to(ts.dtype)[:, None]
    weights = render_weights(sigma, ts, occupied_distance(occupancy, ts))
    cum = weights.cumsum(dim=1)
    idx = (cum < 0.5).sum(dim=1).clamp_max(num_samples - 1)
    t = ts.gather(1, idx[:, None])[:, 0]
    return torch.where(cum[:, -1] >= 0.5, t, torch.full_like(t, float("nan")))
