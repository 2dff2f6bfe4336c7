"""The embedding field: block allocation, disjoint parameter groups, heads, environment map and state round trip."""

import numpy as np
import pytest
import torch
from conftest import tiny_field_config

from opennerf_core.field import EMBED_LEVELS, FieldConfig, field_from_state, field_skeleton, field_state

pytestmark = pytest.mark.usefixtures("torch_one_thread")

AABB = np.array([[-0.5, -0.4, 0.0], [0.5, 0.4, 0.5]], np.float32)
DIM = 24


def make_field(seed=0, **overrides):
    torch.manual_seed(seed)
    model = tiny_field_config(**overrides).setup(AABB, DIM)
    with torch.no_grad():
        # Random, non-trivial values everywhere (the defaults are constant or zero).
        for p in model.parameters():
            p.normal_(0.0, 0.5)
    return model


def test_voxel_size_comes_from_the_longest_side_of_the_first_bound():
    assert FieldConfig(resolution=32).voxel_for(AABB) == pytest.approx(1.0 / 32)
    assert FieldConfig(resolution=32, voxel_size=0.02).voxel_for(AABB) == 0.02
    with pytest.raises(ValueError, match="positive extent"):
        FieldConfig().voxel_for(np.array([[0, 0, 0], [0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="divisor of resolution"):
        FieldConfig(resolution=30, color_levels=(7,)).setup(AABB, DIM)


def test_the_bound_is_allocated_in_blocks_and_nothing_else():
    model = make_field()
    bs = model.blocks.block_size
    lo, hi = np.floor(AABB[0] / bs), np.floor(AABB[1] / bs)
    assert model.blocks.num_blocks == int(np.prod(hi - lo + 1))
    box = model.aabb.numpy()
    assert np.all(box[0] <= AABB[0]) and np.all(box[1] >= AABB[1])
    assert np.all(box[1] - box[0] < AABB[1] - AABB[0] + 2 * bs)


def test_parameter_groups_are_disjoint_and_cover_the_field():
    model = make_field()
    groups = [model.geometry_parameters(), model.color_parameters(), model.embedding_parameters()]
    ids = [{id(p) for p in g} for g in groups]
    assert all(len(a & b) == 0 for i, a in enumerate(ids) for b in ids[i + 1:])
    assert set().union(*ids) == {id(p) for p in model.parameters()}
    per_block = model.config.block_voxels**3  # one density value per finest voxel of each block, and a null row
    assert sum(p.numel() for p in model.geometry_parameters()) == model.blocks.capacity * per_block + 1
    assert set(model.embed_heads) == set(EMBED_LEVELS)


def test_density_is_zero_outside_the_allocated_blocks_and_positive_inside():
    model = make_field()
    inside = torch.tensor([[0.0, 0.0, 0.25], [0.4, -0.3, 0.1]])
    outside = torch.tensor([[0.0, 0.0, 1.6], [-1.6, 0.0, 0.25], [0.0, 1.5, 0.1]])
    assert torch.all(model.density(inside) > 0)
    assert torch.all(model.density(outside) == 0)
    assert model.density(inside).shape == (2,)


def test_density_is_softplus_of_the_grid_and_interpolates_within_its_values():
    model = make_field()
    (density,) = model.geometry_parameters()
    with torch.no_grad():
        density.fill_(1.5)
    pts = torch.rand(20, 3) * torch.tensor(AABB[1] - AABB[0]) + torch.tensor(AABB[0])
    torch.testing.assert_close(model.density(pts), torch.nn.functional.softplus(torch.full((20,), 1.5)))
    with torch.no_grad():
        density.uniform_(-2.0, 3.0)
    sp = torch.nn.functional.softplus
    got = model.density(pts)
    assert torch.all((got >= sp(torch.tensor(-2.0)) - 1e-5) & (got <= sp(torch.tensor(3.0)) + 1e-5))
    # Trilinear: continuous, so nearby points have nearby densities.
    torch.testing.assert_close(model.density(pts + 1e-5), got, rtol=1e-2, atol=1e-2)


def test_colour_is_in_unit_range_and_embedding_features_ignore_direction():
    model = make_field()
    pts = torch.rand(50, 3) * torch.tensor(AABB[1] - AABB[0]) + torch.tensor(AABB[0])
    dirs = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    rgb = model.color(pts, dirs)
    assert rgb.shape == (50, 3) and torch.all((rgb >= 0) & (rgb <= 1))
    feats = model.embedding_features(pts)
    assert feats.shape == (50, model.config.embed_channels)
    # With full opacity the decoded embedding does not depend on the ray direction (no environment term).
    ones = torch.ones(50)
    e1 = model.decode_embedding(feats, "object", ones, dirs)
    e2 = model.decode_embedding(feats, "object", ones, -dirs)
    torch.testing.assert_close(e1, e2)
    head = model.embed_heads["object"]
    torch.testing.assert_close(e1, head(feats))


def test_decode_embedding_blends_the_environment_by_transmittance():
    model = make_field()
    feats = torch.randn(8, model.config.embed_channels)
    op = torch.rand(8)
    dirs = torch.nn.functional.normalize(torch.randn(8, 3), dim=-1)
    head = model.embed_heads["part"]
    ref = feats @ head.weight.t() + op[:, None] * head.bias + (1 - op)[:, None] * model.env_embedding_at(dirs, "part")
    torch.testing.assert_close(model.decode_embedding(feats, "part", op, dirs), ref)


def test_snapshot_relevancy_is_the_dot_product_of_the_decoded_embedding():
    """Queries project the text through the heads (f . A^T t + b.t) instead of decoding every point's embedding."""
    from opennerf_core.engine import Snapshot

    model = make_field()
    feats = torch.randn(10, model.config.embed_channels)
    text = torch.nn.functional.normalize(torch.randn(DIM), dim=0)
    heads = {lv: (h.weight.detach().numpy(), h.bias.detach().numpy()) for lv, h in model.embed_heads.items()}
    snap = Snapshot(0, np.zeros((10, 3)), np.zeros((10, 3), np.uint8), feats.numpy(), heads, None)
    for level in EMBED_LEVELS:
        with torch.no_grad():
            direct = model.embed_heads[level](feats) @ text
        np.testing.assert_allclose(snap.point_relevancy(text.numpy(), level), direct.numpy(), rtol=1e-5, atol=1e-5)


def test_environment_relevancy_equals_the_dot_product_of_its_embedding():
    model = make_field()
    dirs = torch.nn.functional.normalize(torch.randn(40, 3), dim=-1)
    text = torch.nn.functional.normalize(torch.randn(DIM), dim=0)
    ref = model.env_embedding_at(dirs, "object") @ text
    torch.testing.assert_close(model.env_relevancy_at(dirs, "object", text), ref, rtol=1e-5, atol=1e-5)
    assert model.env_color_at(dirs).shape == (40, 3)


def test_coarse_density_levels_add_to_the_finest_before_the_softplus():
    model = make_field(density_coarse_factors=(4, 2))
    fine, *coarse = model.geometry_parameters()
    assert [g.factor for g in model.density_coarse] == [4, 2]
    with torch.no_grad():
        fine.fill_(-1.0)
        coarse[0].fill_(0.5)
        coarse[1].fill_(2.0)
    # Inside, away from the bound's upper faces (where a coarse voxel's upper corners lie in unallocated blocks).
    pts = torch.rand(20, 3) * 0.5 * torch.tensor(AABB[1] - AABB[0]) + torch.tensor(AABB[0])
    torch.testing.assert_close(model.density(pts), torch.nn.functional.softplus(torch.full((20,), 1.5)))
    # One coarse voxel is shared by the fine voxels it spans: a gradient at one point moves its neighbours too.
    model.zero_grad()
    model.density(torch.tensor([[0.0, 0.0, 0.25]])).sum().backward()
    touched = [int((p.grad.to_dense() if p.grad.is_sparse else p.grad).ne(0).any(dim=1).sum()) for p in (fine, *coarse)]
    assert all(t > 0 for t in touched)
    near = torch.tensor([[0.0, 0.0, 0.25], [0.06, 0.0, 0.25]])  # 2 fine voxels (1/32 m) apart, one coarse voxel
    with torch.no_grad():
        before = model.density(near)
        coarse[0].data[:-1] += 1.0
    assert torch.all(model.density(near) > before)
    rebuilt = field_from_state(field_state(model))
    torch.testing.assert_close(rebuilt.density(pts), model.density(pts), rtol=0, atol=0)
    for bad in (3, 1, 2.5):
        with pytest.raises(ValueError, match="density coarse factor"):
            make_field(density_coarse_factors=(bad,))


def test_a_state_without_coarse_density_levels_loads_as_the_finest_grid_alone():
    model = make_field(seed=2)
    state = field_state(model)
    del state["config"]["density_coarse_factors"]  # written before the option existed
    rebuilt = field_from_state(state)
    assert len(rebuilt.density_coarse) == 0
    pts = torch.rand(30, 3) * 0.4
    torch.testing.assert_close(rebuilt.density(pts), model.density(pts), rtol=0, atol=0)


def test_state_round_trip_answers_identically():
    model = make_field(seed=3, levels=("object", "part"))
    state = field_state(model)
    assert isinstance(state["config"]["color_levels"], list)  # plain objects, no tuples
    rebuilt = field_from_state(state)
    assert rebuilt.config == model.config
    skeleton = field_skeleton(state)  # the JSON part alone gives every tensor's shape
    shapes = {k: v.shape for k, v in state["state_dict"].items()}
    assert {k: v.shape for k, v in skeleton.state_dict().items()} == shapes
    pts = torch.rand(30, 3) * 0.4
    dirs = torch.nn.functional.normalize(torch.randn(30, 3), dim=-1)
    torch.testing.assert_close(rebuilt.density(pts), model.density(pts), rtol=0, atol=0)
    torch.testing.assert_close(rebuilt.color(pts, dirs), model.color(pts, dirs), rtol=0, atol=0)
    torch.testing.assert_close(rebuilt.embedding_features(pts), model.embedding_features(pts), rtol=0, atol=0)
    # The saved state is a copy: training on after saving does not change it.
    saved = {k: v.clone() for k, v in state["state_dict"].items()}
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    assert all(torch.equal(saved[k], v) for k, v in state["state_dict"].items())


def test_a_saved_state_holds_the_used_blocks_only_and_the_rebuilt_field_grows_on():
    model = make_field(seed=5)
    blocks = model.blocks
    used = torch.nonzero(blocks.used, as_tuple=True)[0]
    blocks.free(used[1::3])  # holes, as eviction leaves them
    blocks._grow_capacity(blocks.capacity * 4)  # room reserved for growth
    state = field_state(model)
    kept = int(blocks.used.sum())
    per = model.density_grid.n ** 3
    assert state["blocks"]["capacity"] == kept < blocks.capacity
    assert state["state_dict"]["density_grid.weight"].shape[0] == kept * per + 1
    rebuilt = field_from_state(state)
    assert rebuilt.blocks.capacity == kept and rebuilt.blocks.num_blocks == kept
    pts = torch.rand(400, 3) * 0.4
    torch.testing.assert_close(rebuilt.density(pts), model.density(pts), rtol=0, atol=0)
    torch.testing.assert_close(rebuilt.embedding_features(pts), model.embedding_features(pts), rtol=0, atol=0)
    # Growing after the load keeps what was loaded.
    far = torch.tensor([[3.0, 3.0, 3.0]])
    rebuilt.blocks.allocate(rebuilt.blocks.block_coords_of(far))
    assert rebuilt.blocks.num_blocks == kept + 1
    torch.testing.assert_close(rebuilt.density(pts), model.density(pts), rtol=0, atol=0)
