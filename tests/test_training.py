"""Distillation: the embedding loss reaches neither density nor colour, the RGB loss not the embedding branch; the
ray store, the per-pixel targets and a few real training steps."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import HASH_DIM, make_fast_backend, tiny_field_config

from opennerf_core.geometry import pixel_rays
from opennerf_core.knowledge import KnowledgeBase, KnowledgeConfig, extract_knowledge
from opennerf_core.ray_store import Keyframe, RayStore
from opennerf_core.rendering import SamplingConfig, render_rays
from opennerf_core.training import Trainer, TrainerConfig, huber, surface_distance

pytestmark = pytest.mark.usefixtures("torch_one_thread")

AABB = np.array([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]], np.float32)
DIM = 16


def textured_field(seed=0):
    """A tiny field with random values in every parameter (density high enough that rays hit something)."""
    torch.manual_seed(seed)
    model = tiny_field_config().setup(AABB, DIM)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.5)
        for p in model.geometry_parameters():
            p.normal_(2.0, 2.0)
    return model


def rays(n=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    origins = torch.tensor([-1.5, 0.0, 0.0]).expand(n, 3).clone()
    dirs = F.normalize(torch.cat([torch.ones(n, 1), (torch.rand(n, 2, generator=g) - 0.5) * 0.6], 1), dim=-1)
    depth = 1.2 + torch.rand(n, generator=g) * 0.6  # "sensor" surface distances inside the box
    depth[::5] = float("nan")  # some rays without depth
    return origins, dirs, depth


def dense(g):
    """Grid gradients may be sparse (only the touched voxel rows)."""
    return g.to_dense() if g is not None and g.is_sparse else g


def is_zero(g):
    return g is None or bool(torch.all(dense(g) == 0))


@pytest.mark.parametrize("with_depth", [True, False])
def test_embedding_loss_gradient_is_zero_on_density_and_colour(with_depth):
    model = textured_field()
    o, d, depth = rays()
    out = render_rays(model, o, d, depth if with_depth else None, SamplingConfig(), levels=model.config.levels,
                      jitter=True)
    targets = F.normalize(torch.randn(o.shape[0], DIM), dim=-1)
    loss = sum(huber(out.embeddings[lv], targets, 1.25) for lv in model.config.levels)
    model.zero_grad(set_to_none=True)
    loss.backward()
    for p in [*model.geometry_parameters(), *model.color_parameters()]:
        assert is_zero(p.grad), "the embedding loss reached a density or colour parameter"
    got = [p for p in model.embedding_parameters() if not is_zero(p.grad)]
    # Grids, heads (weight and bias of each level) and the environment embeddings all learn.
    assert len(got) == len(model.embedding_parameters())


def test_rgb_and_depth_losses_give_no_gradient_to_the_embedding_branch():
    model = textured_field(seed=1)
    o, d, depth = rays(seed=1)
    out = render_rays(model, o, d, depth, SamplingConfig(), levels=model.config.levels, jitter=True)
    ok = torch.isfinite(depth)
    loss = F.mse_loss(out.rgb, torch.rand_like(out.rgb)) + (out.depth[ok] - depth[ok]).abs().mean()
    model.zero_grad(set_to_none=True)
    loss.backward()
    assert all(is_zero(p.grad) for p in model.embedding_parameters())
    assert all(not is_zero(p.grad) for p in model.geometry_parameters())
    assert all(not is_zero(p.grad) for p in model.color_parameters())


def test_total_loss_gives_density_and_colour_exactly_the_rgb_gradient():
    """Adding 0.1 Huber(embeddings) to the loss leaves the density and colour gradients bit for bit unchanged."""
    model = textured_field(seed=2)
    o, d, depth = rays(seed=2)
    rgb_gt = torch.rand(o.shape[0], 3)
    targets = F.normalize(torch.randn(o.shape[0], DIM), dim=-1)

    def run(with_embed):
        torch.manual_seed(7)  # same jitter
        out = render_rays(model, o, d, depth, SamplingConfig(), levels=("object",), jitter=True)
        loss = F.mse_loss(out.rgb, rgb_gt)
        if with_embed:
            loss = loss + 0.1 * huber(out.embeddings["object"], targets, 1.25)
        model.zero_grad(set_to_none=True)
        loss.backward()
        return [dense(p.grad).clone() for p in [*model.geometry_parameters(), *model.color_parameters()]]

    for a, b in zip(run(False), run(True)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_huber_and_surface_distance():
    a, b = torch.randn(10, 4), torch.randn(10, 4) * 3
    torch.testing.assert_close(huber(a, b, 1.25), F.huber_loss(a, b, delta=1.25))
    depth = torch.tensor([2.0, 0.0, float("nan"), 1.0])
    cos = torch.tensor([0.5, 1.0, 1.0, 1.0])
    t = surface_distance(depth, cos)
    assert t[0] == pytest.approx(4.0) and t[3] == pytest.approx(1.0)
    assert torch.isnan(t[1]) and torch.isnan(t[2])


# --- with real keyframes of the generated scene ---

@pytest.fixture(scope="module")
def keyframes(small_scene):
    frames, labels = small_scene
    backend = make_fast_backend(labels, clean=True)
    kb = KnowledgeBase(KnowledgeConfig())
    kfs = [Keyframe(f, extract_knowledge(f, backend, kb)) for f in frames[:6]]
    return kfs, kb


def scene_box(frames):
    from opennerf_core.geometry import backproject_depth, scene_box_from_points

    pts = np.concatenate([backproject_depth(f.depth, f.K, f.pose_c2w, stride=4)[0] for f in frames])
    pts = pts[np.linalg.norm(pts[:, :2], axis=1) < 1.0]  # the table and what is on it
    return scene_box_from_points(pts, margin=0.05)


def test_ray_store_stacks_keyframes_and_rejects_other_sizes(keyframes, small_scene):
    kfs, _ = keyframes
    store = RayStore(("object", "part", "background"), torch.device("cpu"))
    for kf in kfs[:3]:
        store.add(kf)
    data = store.stacked()
    assert data["rgb"].shape == (3, 60, 80, 3) and data["depth"].shape == (3, 60, 80)
    assert data["rows_object"].shape == (3, 60, 80) and data["bg"].shape[0] == 3 and data["bg"].shape[-1] == HASH_DIM
    store.add(kfs[3])
    assert store.stacked()["rgb"].shape[0] == 4  # rebuilt after a change
    store.remove(0)
    assert len(store) == 3 and store.stacked()["rgb"].shape[0] == 3
    import dataclasses

    small = dataclasses.replace(kfs[0].frame, rgb=np.zeros((30, 40, 3), np.uint8))
    with pytest.raises(ValueError, match="image size"):
        store.add(Keyframe(small, kfs[0].knowledge))


def test_ray_store_grows_in_place_and_removes_by_shifting(keyframes):
    """Past the first capacity (8) and after removals, the slots equal a direct stack of the remaining keyframes,
    and the stored keyframes' arrays are their slots (one copy in memory)."""
    import dataclasses

    kfs, _ = keyframes
    # 11 keyframes from the 6: distinct contents, so a wrong shift shows.
    many = [Keyframe(dataclasses.replace(kf.frame, rgb=(kf.frame.rgb.astype(np.int32) + i).astype(np.uint8),
                                         depth=None if i == 4 else kf.frame.depth), kf.knowledge)
            for i, kf in enumerate(kfs + kfs[:5])]
    store = RayStore(("object", "part", "background"), torch.device("cpu"))
    for kf in many:
        store.add(kf)
    for pos in (3, 0, len(many) - 3):
        removed = store.remove(pos)
        np.testing.assert_array_equal(removed.frame.rgb, many[pos].frame.rgb)
        del many[pos]

    def check():
        data = store.stacked()
        assert data["rgb"].shape[0] == len(store) == len(many)
        np.testing.assert_array_equal(data["rgb"].numpy(), np.stack([kf.frame.rgb for kf in many]))
        for level in ("object", "part"):
            np.testing.assert_array_equal(data[f"rows_{level}"].numpy(),
                                          np.stack([kf.knowledge.rows[level] for kf in many]))
        np.testing.assert_array_equal(data["bg"].numpy(), np.stack([kf.knowledge.background for kf in many]))
        depth = data["depth"].numpy()
        for i, kf in enumerate(many):
            if kf.frame.depth is None:
                assert np.isnan(depth[i]).all() and store.keyframes[i].frame.depth is None
            else:
                np.testing.assert_array_equal(depth[i], kf.frame.depth)
        for i, kf in enumerate(store.keyframes):
            np.testing.assert_array_equal(kf.frame.rgb, many[i].frame.rgb)
            assert np.shares_memory(kf.frame.rgb, data["rgb"].numpy())
            assert np.shares_memory(kf.knowledge.rows["object"], data["rows_object"].numpy())

    check()
    store.add(many[0])  # refills a freed slot
    many.append(many[0])
    check()


def test_ray_store_trajectory_keeps_the_removed_keyframes(keyframes):
    """The node's trajectory.tum lists every keyframe it trained on: the store remembers the poses of the keyframes
    it removed (at the keyframe cap) and gives them with the held ones, in stamp order."""
    import dataclasses

    kfs, _ = keyframes
    poses = []
    store = RayStore(("object", "part", "background"), torch.device("cpu"))
    for i, kf in enumerate(kfs):
        pose = kf.frame.pose_c2w.copy()
        pose[:3, 3] += [0.1 * i, 0.0, 0.0]
        poses.append(pose)
        store.add(Keyframe(dataclasses.replace(kf.frame, stamp_ns=(len(kfs) - i) * 10**9, pose_c2w=pose),
                           kf.knowledge))
    store.remove(2)
    store.remove(0)
    stamps, got = store.trajectory()
    assert len(store) == len(kfs) - 2
    assert stamps == sorted((len(kfs) - i) * 10**9 for i in range(len(kfs)))
    for stamp, pose in zip(stamps, got):
        np.testing.assert_array_equal(pose, poses[len(kfs) - stamp // 10**9])


def test_ray_store_capacity_grows_by_a_quarter(keyframes):
    """Slots are reserved a quarter at a time (at least 8), not doubled: a training set of n keyframes reserves
    at most n + max(8, n / 4) + 1 slots."""
    kfs, _ = keyframes
    store = RayStore(("object", "part", "background"), torch.device("cpu"))
    seen = []
    for i in range(70):
        store.add(kfs[i % len(kfs)])
        if not seen or store.capacity != seen[-1]:
            seen.append(store.capacity)
        assert store.capacity <= len(store) + max(8, np.ceil(0.25 * len(store))) + 1
    assert seen == [8, 16, 24, 32, 40, 50, 63, 79]


def make_trainer(keyframes, **cfg):
    kfs, kb = keyframes
    model = tiny_field_config().setup(scene_box([kf.frame for kf in kfs]), HASH_DIM)
    store = RayStore(model.config.levels, torch.device("cpu"))
    for kf in kfs:
        store.add(kf)
    config = TrainerConfig(rays_per_step=512, **cfg)
    return Trainer(model, kb, store, config, seed=0), model, store, kb


def test_targets_are_fused_rows_where_masks_cover_and_background_elsewhere(keyframes):
    trainer, model, store, kb = make_trainer(keyframes)
    data = store.stacked()
    n = 400
    g = torch.Generator().manual_seed(0)
    f = torch.randint(0, len(store), (n,), generator=g)
    v = torch.randint(0, 60, (n,), generator=g)
    u = torch.randint(0, 80, (n,), generator=g)
    targets = trainer.targets(data, f, v, u)
    assert set(targets) == {"object", "part", "background"}
    table = torch.from_numpy(kb.dense_table("object", HASH_DIM))
    rows = data["rows_object"][f, v, u].long()
    covered = rows > 0
    assert covered.any() and (~covered).any()
    torch.testing.assert_close(targets["object"][covered], table[rows[covered]])
    torch.testing.assert_close(targets["object"][~covered], targets["background"][~covered])
    bh, bw = data["bg"].shape[1:3]
    # The per-pixel features minus their keyframes' mean, renormalised (KnowledgeConfig.center_embeddings).
    center = torch.from_numpy(kb.background_center()).float()
    raw = data["bg"][f, (v * bh) // 60, (u * bw) // 80].float()
    torch.testing.assert_close(targets["background"], torch.nn.functional.normalize(raw - center, dim=-1))


def test_init_density_from_depth_marks_surface_voxels(keyframes):
    trainer, model, _, _ = make_trainer(keyframes)
    (density,) = model.geometry_parameters()
    before = density.detach().clone()
    count = trainer.init_density_from_depth()
    assert count > 0
    changed = density.detach() != before
    assert 0 < int(changed.sum()) <= count
    assert torch.all(density.detach()[changed] == trainer.config.init_density_value)


def test_a_few_steps_reduce_the_losses(keyframes):
    trainer, model, store, _ = make_trainer(keyframes)
    first = trainer.step()
    assert {"rgb", "embed", "loss", "psnr", "depth"} <= set(first)
    for _ in range(14):
        last = trainer.step()
    assert trainer.step_count == 15
    assert last["rgb"] < first["rgb"]
    assert last["embed"] < first["embed"]
    # Rendered depth of a training view's pixels is near the sensor depth after a few steps.
    data = store.stacked()
    v, u = torch.meshgrid(torch.arange(10, 50, 4), torch.arange(10, 70, 4), indexing="ij")
    v, u = v.reshape(-1), u.reshape(-1)
    o, d, cos = pixel_rays(data["K"][0], data["c2w"][0], u, v)
    t = surface_distance(data["depth"][0, v, u], cos)
    with torch.no_grad():
        out = render_rays(model, o, d, t, trainer.config.sampling, with_color=False, with_features=False)
    inside = torch.isfinite(t) & (t <= out.t_far)
    err = (out.depth[inside] - t[inside]).abs().median()
    assert err < 0.1, err


def test_step_without_keyframes_is_an_error(keyframes):
    kfs, kb = keyframes
    model = tiny_field_config().setup(AABB, HASH_DIM)
    trainer = Trainer(model, kb, RayStore(model.config.levels, torch.device("cpu")), TrainerConfig())
    with pytest.raises(RuntimeError, match="no keyframes"):
        trainer.step()


def train_with_weight(keyframes, weight, steps):
    torch.manual_seed(0)  # the same initial field (the heads and the colour MLP draw from torch's generator)
    trainer, model, _, _ = make_trainer(keyframes, embed_loss_weight=weight)
    losses = [trainer.step()["embed"] for _ in range(steps)]
    return model, losses


def test_embed_loss_weight_scales_the_embedding_steps_and_never_touches_density_or_colour(keyframes):
    """Adam normalises the embedding loss's gradient, so the weight acts through the embedding groups' learning
    rates (x weight / 0.1): from the same seed a larger weight learns the embeddings faster, 0 freezes them, and the
    density and colour parameters end bit for bit the same whatever the weight."""
    steps = 12
    runs = {w: train_with_weight(keyframes, w, steps) for w in (0.0, 0.05, 0.1, 0.2)}
    base_model = runs[0.1][0]
    for w, (model, _) in runs.items():
        for a, b in zip([*model.geometry_parameters(), *model.color_parameters()],
                        [*base_model.geometry_parameters(), *base_model.color_parameters()]):
            torch.testing.assert_close(a.detach(), b.detach(), rtol=0, atol=0)
        if w != 0.1:
            assert any(not torch.equal(a.detach(), b.detach())
                       for a, b in zip(model.embedding_parameters(), base_model.embedding_parameters()))
    # The same rays every step (same seed): the embedding loss of the last steps falls with the weight.
    late = {w: float(np.mean(losses[-4:])) for w, (_, losses) in runs.items()}
    assert late[0.2] < late[0.1] < late[0.05] < late[0.0], late
    # Weight 0: the embedding branch keeps its initial values.
    torch.manual_seed(0)
    fresh = make_trainer(keyframes)[1]
    for a, b in zip(runs[0.0][0].embedding_parameters(), fresh.embedding_parameters()):
        torch.testing.assert_close(a.detach(), b.detach(), rtol=0, atol=0)


def test_embedding_learning_rates_follow_the_weight(keyframes):
    trainer = make_trainer(keyframes, embed_loss_weight=0.3)[0]
    cfg = trainer.config
    assert cfg.embed_lr_scale == pytest.approx(3.0)
    assert trainer.grid_optimizer.param_groups[2]["lr"] == pytest.approx(3.0 * cfg.lr_embed)
    assert trainer.optimizer.param_groups[1]["lr"] == pytest.approx(0.3 * cfg.lr_embed)
    # density and colour keep theirs
    assert trainer.grid_optimizer.param_groups[0]["lr"] == cfg.lr_density
    assert trainer.grid_optimizer.param_groups[1]["lr"] == cfg.lr_color
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(0.1 * cfg.lr_color)
    for bad in ({"embed_loss_weight": -0.1}, {"embed_loss_weight": float("nan")}, {"huber_delta": 0.0},
                {"distortion_loss_weight": -1.0}, {"distortion_loss_weight_without_depth": float("inf")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            TrainerConfig(**bad)


def test_huber_is_quadratic_on_differences_of_unit_embeddings():
    """The paper's Huber loss on unit embeddings: per-element differences stay far below delta 1.25, where the loss
    is half the mean squared error."""
    pred = F.normalize(torch.randn(64, 384), dim=-1)
    target = F.normalize(torch.randn(64, 384), dim=-1)
    assert float((pred - target).abs().max()) < 1.25
    torch.testing.assert_close(huber(pred, target, 1.25), 0.5 * F.mse_loss(pred, target))
