"""LazyGridAdam: only touched voxels move, they move against the gradient, and it converges."""

import pytest
import torch

from opennerf_core import grid_kernels
from opennerf_core.optim import LazyGridAdam

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def grid(channels=3, shape=(4, 5, 6), seed=0) -> torch.nn.Parameter:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.Parameter(torch.randn((1, channels, *shape), generator=g))


def test_untouched_voxels_do_not_change():
    p = grid()
    before = p.detach().clone()
    opt = LazyGridAdam([p], lr=0.1)
    touched = torch.zeros(p.shape[2:], dtype=torch.bool)
    touched[1, 2, 3] = touched[0, 0, 0] = touched[3, 4, 5] = True
    for _ in range(3):
        opt.zero_grad()
        # Gradient on one channel only at two voxels, and on all channels at the third.
        loss = p[0, 1, 1, 2, 3] * 2.0 + p[0, 2, 0, 0, 0] - p[0, :, 3, 4, 5].sum()
        loss.backward()
        opt.step()
    changed = (p.detach() != before).any(dim=1)[0]  # [D, H, W]
    assert torch.equal(changed, touched)
    # The whole voxel is updated when any of its channels has a gradient; channels with zero gradient there have
    # zero momentum and stay put.
    assert p[0, 0, 1, 2, 3] == before[0, 0, 1, 2, 3]


def test_momentum_of_untouched_voxels_is_not_decayed():
    p = grid(channels=1, shape=(2, 2, 2))
    opt = LazyGridAdam([p], lr=0.1)
    opt.zero_grad()
    p[0, 0, 0, 0, 0].backward()
    opt.step()
    m_before = opt.state[p]["m"].clone()
    opt.zero_grad()
    p[0, 0, 1, 1, 1].backward()  # a different voxel
    opt.step()
    assert opt.state[p]["m"][0, 0] == m_before[0, 0]


def test_touched_voxels_move_opposite_the_gradient():
    p = grid(channels=2, shape=(3, 3, 3), seed=1)
    before = p.detach().clone()
    weights = torch.randn(p.shape, generator=torch.Generator().manual_seed(2))
    weights[..., 0, :, :] = 0.0  # a slab of untouched voxels
    opt = LazyGridAdam([p], lr=0.01)
    opt.zero_grad()
    (p * weights).sum().backward()
    opt.step()
    delta = p.detach() - before
    nz = weights != 0
    assert torch.all(torch.sign(delta[nz]) == -torch.sign(weights[nz]))
    assert torch.all(delta[~nz] == 0)


def test_step_is_clamped_and_grads_none_are_skipped():
    p = grid(channels=1, shape=(2, 2, 2))
    q = grid(channels=1, shape=(2, 2, 2), seed=3)
    q_before = q.detach().clone()
    opt = LazyGridAdam([{"params": [p], "lr": 0.5}, {"params": [q], "lr": 0.5}], max_step=2.0)
    before = p.detach().clone()
    g = torch.zeros_like(p)
    g[0, 0, 0, 0, 0] = 1e6  # dominates the grid's RMS: the others' normalised steps are tiny
    g[0, 0, 1, 1, 1] = 1e-3
    p.grad = g
    opt.step()
    delta = (p.detach() - before).abs()
    assert delta.max() <= 0.5 * 2.0 + 1e-6
    assert torch.equal(q.detach(), q_before) and q.grad is None


def test_converges_on_a_tiny_least_squares_problem():
    torch.manual_seed(0)
    target = torch.randn(1, 4, 6, 6, 6)
    p = torch.nn.Parameter(torch.zeros_like(target))
    opt = LazyGridAdam([p], lr=0.05)
    first = None
    gen = torch.Generator().manual_seed(0)
    for _ in range(400):
        opt.zero_grad()
        # Each step sees a random half of the voxels (sparse, like rays touching a grid).
        mask = (torch.rand(target.shape[2:], generator=gen) < 0.5).to(target.dtype)
        loss = (((p - target) ** 2) * mask).sum() / mask.sum()
        loss.backward()
        opt.step()
        first = float(loss.detach()) if first is None else first
    final = float(((p.detach() - target) ** 2).mean())
    assert final < 1e-2 * first, (first, final)


def test_sparse_row_gradients_update_only_the_gathered_rows():
    """Grids stored as rows [V, C] and read with a sparse embedding lookup (a gradient holding only touched rows)."""
    g = torch.Generator().manual_seed(5)
    weight = torch.nn.Parameter(torch.randn(50, 4, generator=g))
    before = weight.detach().clone()
    opt = LazyGridAdam([weight], lr=0.01)
    rows = torch.tensor([[3, 7, 7], [20, 3, 49]])
    coef = torch.randn(2, 3, 4, generator=g)
    opt.zero_grad()
    (torch.nn.functional.embedding(rows, weight, sparse=True) * coef).sum().backward()
    assert weight.grad.is_sparse
    dense_grad = weight.grad.to_dense()
    opt.step()
    delta = weight.detach() - before
    touched = torch.zeros(50, dtype=torch.bool)
    touched[rows.unique()] = True
    assert torch.all(delta[~touched] == 0)
    nz = dense_grad != 0
    assert torch.all(torch.sign(delta[nz]) == -torch.sign(dense_grad[nz]))


@pytest.mark.parametrize("compiled", [True, False])
def test_sparse_and_dense_layouts_take_the_same_step(compiled, monkeypatch):
    """Rows [V, C] with a row-sparse gradient (the step on the touched rows: compiled on the CPU, and eager) and a
    [1, C, *spatial] grid with a dense one (always eager) move alike."""
    if not compiled:
        monkeypatch.setattr(grid_kernels.fast_adam_rows, "compiled", False)
    g = torch.Generator().manual_seed(6)
    values = torch.randn(30, 2, generator=g)
    grad = torch.zeros(30, 2)
    grad[[1, 4, 9]] = torch.randn(3, 2, generator=g)
    rows_p = torch.nn.Parameter(values.clone())  # [V, C], sparse gradient
    grid_p = torch.nn.Parameter(values.t().reshape(1, 2, 2, 3, 5).clone())  # [1, C, *spatial], dense gradient
    opt = LazyGridAdam([rows_p, grid_p], lr=0.1)
    for _ in range(3):
        rows_p.grad = grad.to_sparse(1)  # row-sparse, like F.embedding(sparse=True)
        grid_p.grad = grad.t().reshape(1, 2, 2, 3, 5).clone()
        opt.step()
    torch.testing.assert_close(grid_p.detach().reshape(2, 30).t(), rows_p.detach())
