"""Block-sparse grids and the growing map: exact trilinear reads where allocated, initial values and no gradient where
not, growth beyond the first bound, eviction at the memory cap that keeps the fused table."""

import dataclasses

import numpy as np
import pytest
import torch
from conftest import make_fast_backend, tiny_field_config

from opennerf_core.blocks import BlockMap, PointCorners, SparseBlockGrid
from opennerf_core.engine import Engine, EngineConfig
from opennerf_core.optim import LazyGridAdam
from opennerf_core.scene_map import MapConfig
from opennerf_core.training import TrainerConfig

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def corner_world(grid: SparseBlockGrid) -> torch.Tensor:
    """[rows - 1, 3] world position of every stored corner (the null row excluded)."""
    n, per = grid.n, grid.n**3
    rows = torch.arange(grid.weight.shape[0] - 1)
    slot, local = rows // per, rows % per
    lx, ly, lz = local % n, (local // n) % n, local // (n * n)
    g = grid.blocks.coords[slot] * n + torch.stack([lx, ly, lz], 1)
    return g.double() * grid.voxel


@pytest.mark.parametrize("factor", [1, 2, 4])
def test_reads_are_exactly_trilinear_where_every_corner_is_allocated(factor):
    blocks = BlockMap(0.05, block_voxels=8)
    grid = SparseBlockGrid(blocks, factor, 2)
    blocks.allocate(torch.tensor([[x, y, z] for x in range(-2, 2) for y in range(-1, 2) for z in range(0, 2)]))
    a, b = torch.tensor([[0.3, -1.2, 2.0], [1.5, 0.25, -0.7]], dtype=torch.float64), torch.tensor([0.1, -0.4])
    with torch.no_grad():  # a linear function of position: trilinear interpolation reproduces it exactly
        grid.weight[:-1] = (corner_world(grid) @ a.T + b).float()
    bs = blocks.block_size
    lo, hi = torch.tensor([-2 * bs, -bs, 0.0]), torch.tensor([2 * bs, 2 * bs, 2 * bs]) - grid.voxel - 1e-4
    pts = lo + torch.rand(500, 3) * (hi - lo)
    values, covered = grid(pts)
    torch.testing.assert_close(values.double(), pts.double() @ a.T + b, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(covered, torch.ones(500))


def test_unallocated_corners_read_the_initial_value_and_get_no_gradient():
    blocks = BlockMap(0.05, block_voxels=4)
    grid = SparseBlockGrid(blocks, 1, 1, init=-4.0)
    blocks.allocate(torch.tensor([[0, 0, 0]]))
    with torch.no_grad():
        grid.weight[:-1] = 2.0
    far = torch.tensor([[5.0, 5.0, 5.0], [-3.0, 0.1, 0.1]])
    values, covered = grid(far)
    torch.testing.assert_close(values[:, 0], torch.full((2,), -4.0))
    torch.testing.assert_close(covered, torch.zeros(2))
    # Half way out of the block along x: half the weight lands on allocated corners.
    edge = torch.tensor([[blocks.block_size - 0.5 * grid.voxel, 0.07, 0.07]])
    values, covered = grid(edge)
    assert covered.item() == pytest.approx(0.5, abs=1e-5)
    assert values.item() == pytest.approx(0.5 * 2.0 + 0.5 * -4.0, abs=1e-5)
    grid(far)[0].sum().backward()
    assert grid.weight.grad.coalesce().values().abs().sum() == 0


@pytest.mark.parametrize("mode", ["compiled", "eager", "eager, corner by corner"])
def test_the_gradient_is_one_summed_row_each_and_matches_an_embedding_lookup(mode, monkeypatch):
    """The read hands the weight a coalesced gradient (each touched row once, already summed), equal to that of a
    plain embedding lookup with the same trilinear weights; a grid read twice in one graph still gets the sum of both
    reads; in both cases the optimiser takes the same step as from the lookup's gradient. Every way of adding the
    corners' gradients: the compiled scatter, and eagerly all at once or corner by corner (reads above
    ``CORNER_VALUES_BYTES``)."""
    from opennerf_core import grid_kernels

    if mode != "compiled":
        monkeypatch.setattr(grid_kernels.fast_scatter_corner_gradients, "compiled", False)
    if mode == "eager, corner by corner":
        monkeypatch.setattr(grid_kernels, "CORNER_VALUES_BYTES", 0)
    torch.manual_seed(3)
    blocks = BlockMap(voxel=0.05, block_voxels=4)
    blocks.allocate(torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]]))
    grid = SparseBlockGrid(blocks, factor=1, channels=5, noise=0.1)
    points = torch.rand(300, 3) * 2 * blocks.block_size
    coef = torch.randn(300, 5)

    def lookup(reads: int) -> torch.nn.Parameter:
        """A copy of the weight with the gradient of ``reads`` embedding lookups (row, value) pairs with repeats."""
        weight = torch.nn.Parameter(grid.weight.detach().clone())
        rows, w, _ = grid.corner_rows(points)
        out = (torch.nn.functional.embedding(rows, weight, sparse=True) * w[..., None]).sum(dim=1)
        (out * coef * reads).sum().backward()
        return weight

    def lookup_gradient(reads: int) -> torch.Tensor:
        return lookup(reads).grad.coalesce().to_dense()

    (grid(points)[0] * coef).sum().backward()
    grad = grid.weight.grad
    assert grad.is_sparse and grad.is_coalesced()
    assert grad._indices().unique().numel() == grad._nnz()
    torch.testing.assert_close(grad.to_dense(), lookup_gradient(1))
    single, before = lookup(1), grid.weight.detach().clone()
    LazyGridAdam([grid.weight], lr=0.01).step()  # the summed rows, taken as they are
    LazyGridAdam([single], lr=0.01).step()  # the lookup's pairs, summed by the optimiser
    torch.testing.assert_close(grid.weight.detach(), single.detach())
    grid.weight.data.copy_(before)

    grid.weight.grad = None
    ((grid(points)[0] + grid(points)[0]) * coef).sum().backward()
    assert not grid.weight.grad.is_coalesced()  # two reads: the optimiser sums their rows itself
    torch.testing.assert_close(grid.weight.grad.coalesce().to_dense(), lookup_gradient(2))
    reference = lookup(2)
    LazyGridAdam([grid.weight], lr=0.01).step()
    LazyGridAdam([reference], lr=0.01).step()
    torch.testing.assert_close(grid.weight.detach(), reference.detach())


def test_shared_corners_read_and_train_as_separate_reads(monkeypatch):
    """Grids of one factor read one set of points through PointCorners with the corners made once per factor, and a
    subset gathers them from its parent where the parent has them (a factor it lacks is made for the subset's points
    alone): values and gradients equal those of each grid reading the points itself."""
    torch.manual_seed(4)
    blocks = BlockMap(voxel=0.05, block_voxels=4)
    blocks.allocate(torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]]))
    fine = [SparseBlockGrid(blocks, factor=1, channels=c, noise=0.1) for c in (1, 3)]
    coarse = SparseBlockGrid(blocks, factor=2, channels=4, noise=0.1)
    points = torch.rand(400, 3) * 2 * blocks.block_size
    index = torch.randperm(400)[:150]

    def reads(shared: bool) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        for g in (*fine, coarse):
            g.weight.grad = None
        whole = PointCorners(points) if shared else points
        part = whole.subset(index) if shared else points[index]
        out = [fine[0](whole)[0], fine[1](part)[0], coarse(part)[0], fine[0](part)[0]]
        sum((o * (k + 1)).sum() for k, o in enumerate(out)).backward()
        return out, [g.weight.grad.coalesce().to_dense() for g in (*fine, coarse)]

    made = []
    corner_rows = SparseBlockGrid.corner_rows
    monkeypatch.setattr(SparseBlockGrid, "corner_rows", lambda self, p: made.append((self.factor, len(p)))
                        or corner_rows(self, p))
    values, grads = reads(shared=True)
    assert made == [(1, 400), (2, 150)]  # the subset's fine rows gathered, its coarse ones made once for both reads
    made.clear()
    ref_values, ref_grads = reads(shared=False)
    assert len(made) == 4
    for a, b in zip(values + grads, ref_values + ref_grads):
        torch.testing.assert_close(a, b)


def test_a_read_differentiates_its_trilinear_weights_too():
    """Where the weights themselves need a gradient (points that require one), the read's own backward pass gives
    it, checked against finite differences."""
    from opennerf_core.blocks import _TrilinearRead

    blocks = BlockMap(voxel=0.5, block_voxels=2)
    blocks.allocate(torch.tensor([[0, 0, 0], [1, 0, 0]]))
    grid = SparseBlockGrid(blocks, factor=1, channels=3, noise=0.5).double()
    rows, w, _ = grid.corner_rows(torch.rand(6, 3, dtype=torch.float64) * 0.9)
    w = w.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: _TrilinearRead.apply(grid.weight.detach(), rows, x, grid), (w,))


def test_growth_keeps_values_and_reuses_freed_blocks_with_fresh_state():
    blocks = BlockMap(0.1, block_voxels=2)
    grid = SparseBlockGrid(blocks, 1, 3, init=0.5)
    opt = LazyGridAdam([grid.weight], lr=0.1)
    blocks.on_free(lambda slots: opt.reset_rows(grid.weight, grid.slot_rows(slots)))
    blocks.allocate(torch.tensor([[0, 0, 0], [1, 0, 0]]))
    p = torch.tensor([[0.05, 0.05, 0.05], [0.25, 0.05, 0.05]])
    for _ in range(3):  # train a little so the values and the momentum move
        opt.zero_grad()
        grid(p)[0].sum().backward()
        opt.step()
    before = grid(p)[0].detach().clone()
    capacity = blocks.capacity
    blocks.allocate(torch.tensor([[x, 40, -7] for x in range(capacity + 5)]))  # far away, beyond the capacity
    assert blocks.capacity > capacity and blocks.num_blocks == capacity + 7
    torch.testing.assert_close(grid(p)[0], before)  # growth moved nothing
    opt.zero_grad()
    grid(p)[0].sum().backward()
    opt.step()  # the optimiser follows the grown parameter
    slot = blocks.lookup(torch.tensor([[1, 0, 0]]))
    blocks.free(slot)
    assert blocks.lookup(torch.tensor([[1, 0, 0]])).item() == -1
    rows = grid.slot_rows(slot)
    torch.testing.assert_close(grid.weight[rows].detach(), torch.full((len(rows), 3), 0.5))
    assert opt.state[grid.weight]["m"][rows].abs().sum() == 0
    reused = blocks.allocate(torch.tensor([[9, 9, 9]]))
    assert reused.item() == slot.item()  # the freed slot serves the next block
    state = blocks.state()
    again = BlockMap(0.1, block_voxels=2)
    again.load(state)
    probe = torch.tensor([[9, 9, 9], [0, 0, 0], [1, 0, 0], [3, 40, -7]])
    torch.testing.assert_close(again.lookup(probe), blocks.lookup(probe))


def small_engine(small_scene, **map_overrides) -> Engine:
    frames, labels = small_scene
    config = EngineConfig(field=tiny_field_config(), trainer=TrainerConfig(rays_per_step=256), device="cpu",
                          map=MapConfig(**map_overrides))
    engine = Engine(config, backend=make_fast_backend(labels))
    engine.set_labels(labels)
    for f in frames[1:5]:
        engine.add_keyframe(f)
    engine.train(2)
    return engine


def shifted(frame, dx: float, index: int):
    pose = frame.pose_c2w.copy()
    pose[0, 3] += dx
    return dataclasses.replace(frame, pose_c2w=pose, index=index)


def test_capacity_grows_in_small_steps_up_to_the_limit():
    """A map that gains a few blocks late in a long run takes a small step in memory (not a doubling), and growth
    never reserves past the limit the map sets from its memory cap: an allocation that needs more keeps the blocks
    it lists first."""
    blocks = BlockMap(0.05, block_voxels=8)
    grid = SparseBlockGrid(blocks, 1, 1)
    blocks.allocate(torch.tensor([[x, 0, 0] for x in range(1000)]))
    cap = blocks.capacity
    blocks.allocate(torch.tensor([[x, 1, 0] for x in range(cap - 1000 + 1)]))  # one block past the capacity
    assert cap < blocks.capacity <= cap + max(64, int(np.ceil(BlockMap.GROWTH * cap)))
    assert grid.weight.shape[0] == blocks.capacity * grid.n**3 + 1
    blocks.limit = blocks.capacity + 10
    blocks.allocate(torch.tensor([[x, 2, 0] for x in range(blocks.capacity - blocks.num_blocks + 1)]))
    assert blocks.capacity == blocks.limit  # the growth step, cut at the limit
    more = blocks.capacity - blocks.num_blocks + 20  # 20 past the limit
    wanted = torch.tensor([[x, 3, 0] for x in range(more)]).flip(0)  # listed from the far end
    blocks.allocate(wanted)
    assert blocks.capacity == blocks.num_blocks == blocks.limit and blocks.dropped == 20
    assert bool((blocks.lookup(wanted[:-20]) >= 0).all()) and bool((blocks.lookup(wanted[-20:]) < 0).all())
    assert grid.weight.shape[0] == blocks.limit * grid.n**3 + 1


def test_the_map_grows_past_the_first_keyframes_bound(small_scene):
    frames, _ = small_scene
    engine = small_engine(small_scene)
    first = engine.model.aabb.numpy().copy()
    blocks = engine.model.blocks.num_blocks
    engine.add_keyframe(shifted(frames[6], 6.0, 100))  # the robot drove 6 m along x and looks at the same kind of scene
    box = engine.model.aabb.numpy()
    assert box[1, 0] > first[1, 0] + 3.0 and engine.model.blocks.num_blocks > blocks
    pts, _ = engine.cloud.arrays()
    assert (pts[:, 0] > first[1, 0] + 2.0).sum() > 100  # the new surface joined the query cloud
    engine.train_step()  # and trains
    snap = engine.snapshot()
    assert (snap.points[:, 0] > first[1, 0] + 2.0).any()
    # Memory follows the surface: 6 m of travel did not allocate the box between.
    per_block = engine.model.block_bytes()
    span = (box[1] - box[0]) / engine.model.blocks.block_size
    assert engine.model.map_bytes() < 0.5 * per_block * float(np.prod(span))


def test_dense_targets_allocate_the_surface_band_and_sparse_ones_a_block_out(small_scene):
    """Stereo targets are dense and on the surface: they allocate sensor depth's band, not the block-out margin of
    the few triangulated points (27 blocks around each), so a keyframe's stereo does not allocate the space around
    its surface."""
    engine = small_engine(small_scene)
    blocks, bs = engine.model.blocks, engine.model.blocks.block_size
    # A plane 5 m away, 20 x 20 blocks, sampled at 1 cm, at a block's middle depth (no face within the band).
    g = np.arange(0.0, 20 * bs, 0.01)
    u, v = np.meshgrid(g, g, indexing="ij")
    plane = np.stack([u.ravel() + 5.0, v.ravel() + 5.0, np.full(u.size, 5.0 + 0.5 * bs)], 1)
    before = blocks.num_blocks
    dense = engine.map.allocate_sparse(None, dense_points=plane)
    assert dense == blocks.num_blocks - before
    assert 400 <= dense <= 2 * 22 * 22  # one layer of blocks (two where the plane's edge meets a face)
    assert bool((blocks.lookup(blocks.block_coords_of(plane)) >= 0).all())
    sparse = engine.map.allocate_sparse(plane[::97] + [0.0, 0.0, 1.0])  # the same points as triangulated ones
    assert sparse >= 3 * 400  # three layers: a block out on either side of the plane


def test_a_keyframe_larger_than_the_cap_keeps_its_nearest_blocks_and_the_grids_stay_within_it(small_scene, caplog):
    """A view whose surface alone needs more blocks than the cap holds (a small cap, a wall of stereo depth) fills the
    map with the blocks nearest its camera, drops the rest with a warning, and the grids reserve no more than the
    cap: memory stays bounded however large one allocation is."""
    frames, _ = small_scene
    engine = small_engine(small_scene, max_map_memory_mb=40.0)
    blocks, bs = engine.model.blocks, engine.model.blocks.block_size
    limit = blocks.limit
    g = np.arange(0.0, 60 * bs, 0.5 * bs)  # a 60 x 60 block wall 4 m from the camera, 3600 blocks
    u, v = np.meshgrid(g - 30 * bs, g - 30 * bs, indexing="ij")
    camera = frames[1].pose_c2w[:3, 3]
    wall = np.stack([u.ravel(), v.ravel(), np.full(u.size, 4.0 + 0.5 * bs)], 1) + camera
    assert len(np.unique(np.floor(wall / bs), axis=0)) > limit
    with caplog.at_level("WARNING", logger="opennerf_core.map"):
        engine.map.allocate_sparse(None, dense_points=wall, origin=camera + [0.0, 0.0, 4.0])
    assert blocks.capacity <= limit and blocks.dropped > 0
    assert "were not allocated" in caplog.text
    held = blocks.lookup(blocks.block_coords_of(wall)) >= 0
    dist = np.linalg.norm(wall - (camera + [0.0, 0.0, 4.0]), axis=1)
    assert held.any() and dist[held.numpy()].max() < dist[~held.numpy()].min() + 2 * bs  # the nearest were kept
    engine.train_step()  # and the field trains on


def test_eviction_at_the_cap_drops_the_least_recently_observed_and_keeps_the_fused_table(small_scene):
    frames, _ = small_scene
    engine = small_engine(small_scene)
    ids_before = {lv: set(engine.kb.table.table(lv)[0].tolist()) for lv in engine.kb.table.levels}
    cap_mb = 1.2 * engine.model.map_bytes() / 2**20
    engine.map.config.max_map_memory_mb = cap_mb
    reserved = engine.model.reserved_bytes()
    first = engine.model.aabb.numpy().copy()
    for k in range(1, 5):
        engine.add_keyframe(shifted(frames[5 + k], 4.0 * k, 100 + k))
    assert engine.model.map_bytes() <= cap_mb * 2**20
    # What the grids hold in memory does not grow past the cap either: at the cap's slots, a keyframe's new blocks
    # take the slots of evicted ones (the capacity reserved before the cap was set stays).
    assert engine.model.reserved_bytes() <= max(reserved, cap_mb * 2**20 + engine.model.block_bytes())
    assert engine.map.evictions and engine.map.evicted_blocks > 0
    # The oldest region (the first bound) went first; the newest keyframe's surroundings are kept.
    pts, _ = engine.cloud.arrays()
    newest = pts[:, 0] > first[1, 0] + 10.0
    assert newest.sum() > 100
    assert (pts[:, 0] < first[1, 0]).sum() < 0.5 * newest.sum()
    for lv, ids in ids_before.items():  # every fused object is still in the table
        assert ids <= set(engine.kb.table.table(lv)[0].tolist())
    engine.train_step()
    assert engine.query("mug", render_image=False).text == "mug"


def test_a_cloud_that_thickens_is_kept_to_its_share_of_the_cap(small_scene):
    """The same views again and again, each lap 1 cm higher (a drifting pose): every lap adds a layer of surface
    points inside blocks the map already has and keeps observing. The cloud stops at its share of the cap by
    dropping its least recently observed points; the blocks stay (within the rest of the cap), and so does the
    latest lap's surface."""
    frames, _ = small_scene
    engine = small_engine(small_scene)
    smap = engine.map
    points_per_lap = len(engine.cloud)
    blocks_mb = engine.model.map_bytes() / 2**20
    # A cap the blocks fit in with room to spare, whose cloud share holds about three laps' points.
    share = 3 * points_per_lap * smap.point_bytes() / 2**20
    smap.config.max_map_memory_mb = share + 3 * blocks_mb
    smap.config.cloud_share = share / smap.config.max_map_memory_mb
    limit = smap.cloud_cap_points()
    assert 2 * points_per_lap < limit < 4 * points_per_lap
    sizes = []
    for lap in range(1, 9):
        for f in frames[1:5]:
            pose = f.pose_c2w.copy()
            pose[2, 3] += 0.01 * lap
            engine.add_keyframe(dataclasses.replace(f, pose_c2w=pose, index=100 * lap + f.index))
        sizes.append(len(engine.cloud))
    assert max(sizes) <= limit and sizes[-1] > 0.5 * limit, (sizes, limit)
    assert smap.cloud_points_dropped > 0 and not smap.evictions  # points went, no block did
    assert engine.model.map_bytes() <= (1 - smap.config.cloud_share) * smap.config.max_map_memory_mb * 2**20
    # The latest lap's surface is in the cloud: its depth back-projected lands on cloud points.
    from opennerf_core.geometry import backproject_depth

    f = frames[4]
    pose = f.pose_c2w.copy()
    pose[2, 3] += 0.08
    near = np.where(f.depth < smap.max_depth, f.depth, 0.0)  # what the map takes of a keyframe's depth
    latest, _ = backproject_depth(near, f.K, pose, stride=4)
    pts, _ = engine.cloud.arrays()
    voxel = engine.cloud_voxel()
    have = {tuple(k) for k in np.floor(pts / voxel).astype(np.int64)}
    hit = np.mean([tuple(k) in have for k in np.floor(latest / voxel).astype(np.int64)])
    assert hit > 0.9, hit


def test_the_compiled_grid_read_equals_the_eager_one_and_falls_back_when_compiling_fails(monkeypatch, caplog):
    """The corner rows and weights from the CPU's compiled kernel are those of the eager function, on points inside
    allocated blocks, on block edges (upper corners in the next block), in unallocated blocks and outside the index;
    where ``torch.compile`` fails the eager function answers, with one warning."""
    from opennerf_core import grid_kernels

    torch.manual_seed(5)
    blocks = BlockMap(voxel=0.05, block_voxels=4)
    blocks.allocate(torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1], [3, 2, 1]]))
    edge = torch.tensor([[0.199, 0.05, 0.05], [0.15, 0.199, 0.199], [0.399, 0.399, 0.399]])  # voxels at block edges
    points = torch.cat([torch.rand(5000, 3) * 5 * blocks.block_size - 0.3, edge])
    for factor in (1, 2, 4):
        grid = SparseBlockGrid(blocks, factor=factor, channels=2)
        rows, w, covered = grid.corner_rows(points)
        args = (points, blocks.index.view(-1), blocks.lo, torch.tensor(blocks.index.shape), torch.tensor(grid.voxel),
                grid.n, grid.weight.shape[0] - 1)
        eager_rows, eager_w = grid_kernels.corner_rows_weights(*args)
        assert torch.equal(rows, eager_rows)
        torch.testing.assert_close(w, eager_w, rtol=0, atol=1e-6)
        assert 0 < int((covered > 0).sum()) < len(points)  # some points read allocated corners, some none
    assert grid_kernels.warm_up() in (True, False)

    def broken(fn, **kwargs):  # noqa: ANN001, ANN202
        def call(*a):  # noqa: ANN002, ANN202
            raise RuntimeError("no C++ compiler")
        return call

    kernel = grid_kernels.fast_corner_rows_weights
    monkeypatch.setattr(kernel, "compiled", None)
    monkeypatch.setattr(torch, "compile", broken)
    with caplog.at_level("WARNING", logger="opennerf_core.grid_kernels"):
        fallback = grid_kernels.fast_corner_rows_weights(*args)
        grid_kernels.fast_corner_rows_weights(*args)
    assert torch.equal(fallback[0], eager_rows)
    ours = [r.getMessage() for r in caplog.records if r.name == "opennerf_core.grid_kernels"]
    assert len(ours) == 1 and "eagerly" in ours[0]
    assert kernel.compiled is False
