"""Ray sampling and volume rendering: box intersection, sample placement, weights (eq. 1), compositing, and the
linear head commuting with integration."""

import numpy as np
import pytest
import torch
from conftest import tiny_field_config

from opennerf_core.rendering import (
    SamplingConfig,
    distortion_loss,
    estimate_surface,
    free_space_loss,
    occupied_distance,
    ray_box_intersection,
    render_rays,
    render_weights,
    sample_pdf,
    sample_ts,
)

pytestmark = pytest.mark.usefixtures("torch_one_thread")

AABB = np.array([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]], np.float32)
DIM = 16


SLAB_SIGMA = 30.0
"""Density (per metre) of the slab |x| < 0.1 that the test fields hold."""


def slab_density(points: torch.Tensor) -> torch.Tensor:
    """[N, 3] -> [N]: an opaque slab |x| < 0.1 in a faint haze (analytic, so the test does not depend on how the
    field stores its grid). A render hands the field its samples as PointCorners."""
    points = getattr(points, "points", points)
    return torch.where(points[:, 0].abs() < 0.1, SLAB_SIGMA, 0.05) * (points.abs() <= 0.5).all(dim=-1)


def make_field(seed=0):
    torch.manual_seed(seed)
    model = tiny_field_config().setup(AABB, DIM)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.5)
    model.density = slab_density  # instance attribute: render_rays and estimate_surface read it
    return model


def rays_along_x(n=64, seed=0):
    """Rays starting at x = -1.5 in the y-z square, pointing roughly along +x."""
    g = torch.Generator().manual_seed(seed)
    origins = torch.cat([torch.full((n, 1), -1.5), (torch.rand(n, 2, generator=g) - 0.5) * 0.6], dim=1)
    dirs = torch.nn.functional.normalize(
        torch.cat([torch.ones(n, 1), (torch.rand(n, 2, generator=g) - 0.5) * 0.2], dim=1), dim=-1
    )
    return origins, dirs


def test_ray_box_intersection_hits_and_misses():
    aabb = torch.tensor(AABB)
    o = torch.tensor([[-2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-2.0, 2.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    t0, t1 = ray_box_intersection(o, d, aabb, near=0.05)
    assert t0[0] == pytest.approx(1.5) and t1[0] == pytest.approx(2.5)
    assert t0[1] == pytest.approx(0.05) and t1[1] == pytest.approx(0.5)  # starts inside: clamped to near
    assert t1[2] <= t0[2]  # misses


def test_sample_ts_sorted_within_the_box_and_around_the_surface():
    cfg = SamplingConfig(num_uniform=8, num_surface=16, surface_width_voxels=2.0)
    t_near = torch.tensor([1.0, 1.0, 1.0])
    t_far = torch.tensor([3.0, 3.0, 3.0])
    surface = torch.tensor([2.0, float("nan"), 1.5])
    ts = sample_ts(t_near, t_far, surface, cfg, voxel=0.05, jitter=True)
    assert ts.shape == (3, 24)
    assert torch.all(ts[:, 1:] >= ts[:, :-1])
    assert torch.all((ts[1] >= 1.0) & (ts[1] <= 3.0))  # unknown surface: uniform only
    for row, c in ((0, 2.0), (2, 1.5)):
        band = (ts[row] - c).abs() <= 2.0 * 0.05 + 1e-6
        assert int(band.sum()) >= 16
    no_surface = sample_ts(t_near, t_far, None, cfg, voxel=0.05, jitter=False)
    expected = 1.0 + 2.0 * (torch.arange(24) + 0.5) / 24
    torch.testing.assert_close(no_surface[0], expected)


def test_render_weights_equal_a_direct_loop():
    g = torch.Generator().manual_seed(0)
    sigma = torch.rand(5, 12, generator=g) * 10
    ts = torch.sort(torch.rand(5, 12, generator=g) * 3, dim=1).values
    w = render_weights(sigma, ts)
    for r in range(5):
        trans = 1.0
        for s in range(12):
            delta = float(ts[r, s + 1] - ts[r, s]) if s < 11 else 1e-3
            alpha = 1.0 - np.exp(-float(sigma[r, s]) * delta)
            assert float(w[r, s]) == pytest.approx(trans * alpha, rel=1e-4, abs=1e-6)
            trans *= 1.0 - alpha
    assert torch.all(w.sum(dim=1) <= 1.0 + 1e-6)


def test_distortion_loss_equals_its_double_sum_and_prefers_one_surface():
    g = torch.Generator().manual_seed(0)
    w = torch.rand(4, 9, generator=g, dtype=torch.float64)
    path = torch.sort(torch.rand(4, 9, generator=g, dtype=torch.float64) * 2, dim=1).values
    d = torch.cat([path[:, 1:] - path[:, :-1], torch.full_like(path[:, :1], 1e-3)], dim=1)
    m = path + d / 2
    ref = (w[:, :, None] * w[:, None, :] * (m[:, :, None] - m[:, None, :]).abs()).sum((1, 2)) + (w**2 * d).sum(1) / 3
    torch.testing.assert_close(distortion_loss(w, path), ref)
    # The same total weight on one sample costs less than spread over two surfaces a metre apart.
    path = torch.linspace(0.0, 2.0, 21, dtype=torch.float64)[None]
    one = torch.zeros_like(path)
    one[0, 10] = 0.9
    two = torch.zeros_like(path)
    two[0, 5] = two[0, 15] = 0.45
    assert float(distortion_loss(one, path)) < 0.1 * float(distortion_loss(two, path))


def test_free_space_loss_is_the_weight_in_front_of_the_limit_and_carves_a_floater():
    ts = torch.linspace(0.0, 2.0, 21, dtype=torch.float64)[None].repeat(2, 1)  # samples every 0.1 m
    w = torch.zeros_like(ts)
    w[:, 15] = 0.8  # a surface at 1.5 m
    w[1, 5] = 0.15  # a floater at 0.5 m, in front of it
    limit = torch.tensor([1.4, 1.4], dtype=torch.float64)
    torch.testing.assert_close(free_space_loss(w, ts, limit), torch.tensor([0.0, 0.15], dtype=torch.float64))
    # Its gradient, through the rendering weights, lowers the density in front of the limit (the weight there is
    # 1 - transmittance at the limit) and leaves the surface's alone.
    sigma = torch.zeros_like(ts)
    sigma[:, 15], sigma[1, 5] = 50.0, 5.0
    sigma.requires_grad_(True)
    free_space_loss(render_weights(sigma, ts), ts, limit).sum().backward()
    front = ts[0] < 1.4
    assert torch.all(sigma.grad[:, front] > 0) and torch.all(sigma.grad[:, ~front] == 0)


def test_render_rays_composites_colour_and_depth_with_its_weights():
    model = make_field()
    o, d = rays_along_x()
    cfg = SamplingConfig(min_weight=0.0)
    out = render_rays(model, o, d, None, cfg, levels=("object",), jitter=False)
    assert out.rgb.shape == (64, 3) and out.depth.shape == (64,) and out.opacity.shape == (64,)
    assert torch.all(out.opacity > 0.9)  # the slab is opaque
    # Depth lands on the slab (x ~ -0.1 from x = -1.5 means t ~ 1.4 / cos).
    assert torch.all((out.depth > 1.3) & (out.depth < 1.55))
    # Reference composite from the same samples.
    ts = out.ts  # the field's box is allocated whole: occupancy leaves the intervals as they are
    pts = o[:, None] + d[:, None] * ts[..., None]
    sigma = model.density(pts.reshape(-1, 3)).view(ts.shape)
    w = render_weights(sigma, ts)
    col = model.color(pts.reshape(-1, 3), d[:, None].expand_as(pts).reshape(-1, 3)).view(*ts.shape, 3)
    ref = (w[..., None] * col).sum(1) + (1 - w.sum(1))[:, None] * model.env_color_at(d)
    torch.testing.assert_close(out.rgb, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.opacity, w.sum(1), rtol=1e-5, atol=1e-6)


def test_an_empty_field_shows_the_environment():
    model = tiny_field_config().setup(AABB, DIM)  # default init: nearly empty, zero colour/env
    o, d = rays_along_x(16)
    out = render_rays(model, o, d, None, SamplingConfig(), levels=("object",))
    assert torch.all(out.opacity < 0.05)
    torch.testing.assert_close(out.rgb, model.env_color_at(d) * (1 - out.opacity[:, None]) + 0.5
                               * out.opacity[:, None], rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("with_surface", [False, True])
@pytest.mark.parametrize("level", ["object", "part", "background"])
def test_rendering_commutes_with_the_linear_head(level, with_surface):
    """decode_embedding(integrated features) == sum_s w_s (A f_s + b) + (1 - opacity) env(dir)."""
    model = make_field(seed=1)
    o, d = rays_along_x(48, seed=2)
    d[:8] = torch.nn.functional.normalize(torch.tensor([[0.0, 1.0, 0.2]]).expand(8, 3), dim=-1)  # miss the slab
    cfg = SamplingConfig(min_weight=0.0)
    surface = torch.full((48,), 1.45) if with_surface else None
    out = render_rays(model, o, d, surface, cfg, levels=(level,), jitter=False)
    t_near, t_far = ray_box_intersection(o, d, model.aabb, cfg.near)
    ts = out.ts
    pts = (o[:, None] + d[:, None] * ts[..., None]).reshape(-1, 3)
    hit = (t_far > t_near).to(ts.dtype)
    w = render_weights(model.density(pts).view(ts.shape) * hit[:, None], ts)
    per_point = model.embed_heads[level](model.embedding_features(pts)).view(*ts.shape, DIM)  # e(x) = A f + b
    integrated = (w[..., None] * per_point).sum(1)
    env = model.env_embedding_at(d, level)
    ref = integrated + (1 - w.sum(1))[:, None] * env
    # The field may skip the environment read where a ray's transmittance is below 1e-3 (an approximation it
    # documents): allow that much of the environment's embedding, no more.
    env_slack = 1.01e-3 * float(env.detach().abs().max())
    torch.testing.assert_close(out.embeddings[level], ref, rtol=1e-4, atol=1e-5 + env_slack)
    # Exactly (no slack) on the rays that see much of the environment, and on the opaque rays without the
    # environment term.
    seen = (1 - w.sum(1)) > 0.05
    assert seen.any() and (~seen).any()
    torch.testing.assert_close(out.embeddings[level][seen], ref[seen], rtol=1e-4, atol=1e-5)
    # The default weight cut-off changes the result only by the dropped samples' weight.
    approx = render_rays(model, o, d, surface, SamplingConfig(), levels=(level,), jitter=False)
    torch.testing.assert_close(approx.embeddings[level], ref, rtol=1e-2, atol=1e-2)
    with torch.no_grad():
        model.env_embed[level].zero_()
    out0 = render_rays(model, o, d, surface, cfg, levels=(level,), jitter=False)
    torch.testing.assert_close(out0.embeddings[level], integrated.detach(), rtol=1e-4, atol=1e-5)


def test_without_colour_or_features():
    model = make_field()
    o, d = rays_along_x(8)
    out = render_rays(model, o, d, None, SamplingConfig(), with_color=False, with_features=False)
    assert out.rgb is None and out.features is None and out.embeddings == {}


def test_estimate_surface_finds_the_slab_and_nan_where_transparent():
    model = make_field()
    o, d = rays_along_x(16)
    t = estimate_surface(model, o, d, num_samples=256)
    x_hit = o[:, 0] + d[:, 0] * t
    assert torch.all((x_hit > -0.16) & (x_hit < 0.0)), x_hit
    empty = tiny_field_config().setup(AABB, DIM)
    assert torch.all(torch.isnan(estimate_surface(empty, o, d)))


# --- where samples go: occupancy of the block map, proposals ---
def test_sample_pdf_inverts_a_piecewise_constant_density():
    edges = torch.tensor([[0.0, 1.0, 2.0, 4.0]] * 3)
    frac = torch.tensor([[0.1, 0.5, 0.9]] * 3)
    uniform = sample_pdf(edges, torch.tensor([[1.0, 1.0, 2.0]] * 3), frac)  # weights proportional to width
    torch.testing.assert_close(uniform[0], frac[0] * 4.0)
    second = sample_pdf(edges, torch.tensor([[0.0, 1.0, 0.0]] * 3), frac)
    torch.testing.assert_close(second[0], 1.0 + frac[0])
    none = sample_pdf(edges, torch.zeros(3, 3), frac)  # no weight: uniform over the span
    torch.testing.assert_close(none[0], frac[0] * 4.0)


def gapped_field():
    """A field whose map has two allocated boxes along x (x in [-1, -0.6] and [0.6, 1]) and nothing between."""
    model = tiny_field_config().setup(np.array([[-1.0, -0.2, -0.2], [-0.6, 0.2, 0.2]], np.float32), DIM)
    model.allocate_box(np.array([[0.6, -0.2, -0.2], [1.0, 0.2, 0.2]]))
    return model


def test_samples_go_only_where_the_map_has_blocks():
    model = gapped_field()
    o, d = torch.tensor([[-1.5, 0.0, 0.0]] * 4), torch.tensor([[1.0, 0.0, 0.0]] * 4)
    bs = model.blocks.block_size
    out = render_rays(model, o, d, None, SamplingConfig(), with_color=False, with_features=False, jitter=True)
    x = (o[:, None, 0] + d[:, None, 0] * out.ts)
    # Every sample lies in an allocated block or within two bins of one (a bin next to an occupied one counts).
    bins = (out.t_far[0] - 0.05) / SamplingConfig.occupancy_bins
    xs = model.blocks.coords[model.blocks.used][:, 0].unique().double() * bs  # lower x of the allocated blocks
    gap = torch.clamp(torch.maximum(xs[None, None] - x[..., None], x[..., None] - xs[None, None] - bs), min=0)
    assert float(gap.min(dim=-1).values.max()) <= 2 * float(bins) + 1e-6, x
    in_blocks = (model.blocks.lookup(model.blocks.block_coords_of(o[:, None] + d[:, None] * out.ts[..., None]))
                 >= 0)
    assert float(in_blocks.float().mean()) > 0.9
    whole = render_rays(model, o, d, None, SamplingConfig(occupancy_bins=0, num_proposal=0), with_color=False,
                        with_features=False, jitter=True)
    x_whole = o[:, None, 0] + d[:, None, 0] * whole.ts
    assert float((x_whole.abs() < 0.5).float().mean()) > 0.4  # without the test, the gap takes its share


def test_a_gap_carries_no_density():
    """Haze in both boxes: the transmittance across the gap is that of the boxes' own lengths (0.8 m), not of the
    whole 2 m the samples span."""
    model = gapped_field()
    model.density = lambda p: torch.full((getattr(p, "points", p).shape[0],), 1.0)  # 1 per metre at every sample
    o, d = torch.tensor([[-1.5, 0.0, 0.0]]), torch.tensor([[1.0, 0.0, 0.0]])
    out = render_rays(model, o, d, None, SamplingConfig(num_uniform=64, num_surface=0), with_color=False,
                      with_features=False)
    occupied = 0.4 * 2 + 2 * model.blocks.block_size  # allocated length along the ray, blocks rounded outward
    assert 1.0 - float(out.opacity[0]) == pytest.approx(np.exp(-occupied), abs=0.08)
    t = torch.tensor([[0.5, 1.0, 2.0, 3.0]])
    edges, occ = torch.tensor([[0.0, 1.0, 2.0, 3.0, 4.0]]), torch.tensor([[1.0, 0.0, 0.0, 1.0]])
    torch.testing.assert_close(occupied_distance((edges, occ), t), torch.tensor([[0.5, 1.0, 1.0, 1.0]]))


def test_proposals_put_the_samples_of_rays_without_depth_at_the_surface():
    model = make_field()
    o, d = rays_along_x(256)
    cfg = SamplingConfig()
    out = render_rays(model, o, d, None, cfg, levels=("object",), jitter=True)
    x = o[:, None, 0] + d[:, None, 0] * out.ts
    near_slab = ((x > -0.2) & (x < 0.0)).float().sum(dim=1)  # the slab's front face is at x = -0.1
    assert float(near_slab.mean()) >= 0.5 * cfg.num_surface
    plain = render_rays(model, o, d, None, SamplingConfig(num_proposal=0), levels=("object",), jitter=True)
    x_plain = o[:, None, 0] + d[:, None, 0] * plain.ts
    assert float(((x_plain > -0.2) & (x_plain < 0.0)).float().sum(dim=1).mean()) < 0.25 * cfg.num_surface
    # The ray's depth is found more exactly with the proposals (the face is at t = 1.4 / d_x).
    face = 1.4 / d[:, 0]
    assert float((out.depth - face).abs().mean()) < float((plain.depth - face).abs().mean())


def test_estimate_surface_in_pieces_equals_one_pass(monkeypatch):
    import opennerf_core.rendering as rendering

    model = make_field()
    o, d = rays_along_x(100)
    whole = estimate_surface(model, o, d, num_samples=64)
    monkeypatch.setattr(rendering, "SURFACE_SAMPLES", 64 * 7)  # 7 rays a piece, the last piece short
    torch.testing.assert_close(estimate_surface(model, o, d, num_samples=64), whole, equal_nan=True)
