"""Block-sparse voxel grids: space is split into cubic blocks that are allocated only where the cameras observed
something, addressed by integer block coordinates (nvblox's layout; Plenoxels' dense index over sparse data).

A :class:`BlockMap` owns the allocation (block coordinates -> slot, the last time each block was observed, the free
list); every :class:`SparseBlockGrid` of the field stores its voxels per slot, so density, appearance and embedding
layers share one index and are allocated and evicted together. The index itself is a dense int32 array over the
bounding box of the allocated blocks in *block* units (4 bytes per 15 cm block: 30 m x 5 m x 3 m is 2 MB), while
the voxel data (kilobytes per block and layer) exists only for allocated blocks: memory follows the observed
surface, not the trajectory's bounding box.

Reading matches a dense grid's trilinear interpolation wherever all 8 corners are allocated; a corner in an
unallocated block reads the layer's initial value and gets no gradient.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from opennerf_core.grid_kernels import fast_corner_rows_weights, fast_scatter_corner_gradients


class BlockMap:
    """Which blocks exist: slot per block coordinate, last observation per slot, free slots.

    ``voxel`` is the finest voxel edge (metres) and ``block_voxels`` the number of finest voxels along a block's edge.
    """

    GROWTH = 0.125
    """Fraction of the capacity added when the slots run out (each growth copies every grid once)."""

    def __init__(self, voxel: float, block_voxels: int = 8, device: torch.device | str = "cpu") -> None:
        if not voxel > 0:
            raise ValueError(f"BlockMap: voxel size must be positive, got {voxel}")
        self.voxel = float(voxel)
        self.block_voxels = int(block_voxels)
        self.device = torch.device(device)
        self.lo = torch.zeros(3, dtype=torch.int64)  # block coordinate of index[0, 0, 0]
        self.index = torch.full((0, 0, 0), -1, dtype=torch.int32, device=self.device)
        self.coords = torch.zeros((0, 3), dtype=torch.int64)  # [capacity, 3] block coordinate of each slot
        self.used = torch.zeros(0, dtype=torch.bool)
        self.last_seen = torch.zeros(0, dtype=torch.int64)
        self.clock = 0
        """Observation counter: ``touch`` stamps blocks with it (the engine advances it once per keyframe)."""
        self._free: list[int] = []
        self.limit = 0
        """Most slots that growth reserves (0: no limit); the map sets it from its memory cap."""
        self.make_room = None
        """callable(new, keep [M, 3]): frees used slots, never those of the blocks ``keep``, so that ``new`` more
        blocks fit within ``limit`` (the map's eviction); called before growth would pass ``limit``."""
        self.dropped = 0
        """Blocks not allocated because the slots were at ``limit`` (see :meth:`allocate`)."""
        self._grow_hooks: list = []  # callables(capacity)
        self._free_hooks: list = []  # callables(slots Tensor)
        self.version = 0

    # --- geometry ---
    @property
    def block_size(self) -> float:
        return self.voxel * self.block_voxels

    @property
    def capacity(self) -> int:
        return int(self.coords.shape[0])

    @property
    def num_blocks(self) -> int:
        return int(self.used.sum())

    def block_coords_of(self, points: np.ndarray | Tensor) -> Tensor:
        """[N, 3] world points -> [N, 3] int64 block coordinates."""
        p = torch.as_tensor(np.asarray(points) if not isinstance(points, Tensor) else points)
        return torch.floor(p.double() / self.block_size).long().cpu()

    def bounds(self) -> np.ndarray | None:
        """[2, 3] world box of the allocated blocks (None when there is none)."""
        if not bool(self.used.any()):
            return None
        c = self.coords[self.used]
        return np.stack([c.min(0).values.numpy(), c.max(0).values.numpy() + 1]).astype(np.float64) * self.block_size

    # --- hooks (grids and optimisers follow the allocation) ---
    def on_grow(self, hook) -> None:  # noqa: ANN001 - callable(capacity)
        self._grow_hooks.append(hook)

    def on_free(self, hook) -> None:  # noqa: ANN001 - callable(slots)
        self._free_hooks.append(hook)

    # --- lookup ---
    def lookup(self, blocks: Tensor) -> Tensor:
        """[..., 3] int64 block coordinates (any device) -> [...] int64 slot, -1 where not allocated."""
        if self.index.numel() == 0:
            return torch.full(blocks.shape[:-1], -1, dtype=torch.int64, device=blocks.device)
        dims = torch.tensor(self.index.shape, device=blocks.device)
        rel = blocks - self.lo.to(blocks.device)
        ok = ((rel >= 0) & (rel < dims)).all(dim=-1)
        rel = torch.where(ok[..., None], rel, torch.zeros_like(rel))
        flat = rel[..., 0] * (dims[1] * dims[2]) + rel[..., 1] * dims[2] + rel[..., 2]
        slots = self.index.view(-1).to(blocks.device)[flat].long()
        return torch.where(ok, slots, torch.full_like(slots, -1))

    # --- allocation ---
    def allocate(self, blocks: Tensor) -> Tensor:
        """Allocate the given block coordinates [M, 3] (duplicates and existing ones are fine); stamp them as observed
        now. Returns the slots of the newly allocated blocks.

        With a ``limit``, the slots never pass it: after ``make_room``, new blocks that still do not fit are not
        allocated, the last given first (callers list the nearest blocks first), and counted in ``dropped``."""
        blocks = torch.from_numpy(unique_in_order(torch.as_tensor(blocks, dtype=torch.int64).cpu().reshape(-1, 3)
                                                  .numpy()))
        if blocks.numel() == 0:
            return torch.zeros(0, dtype=torch.int64)
        new = blocks[self.lookup(blocks) < 0]
        if len(new):
            need = len(new) - len(self._free)
            if need > 0 and self.limit > 0 and self.make_room is not None and self.capacity + need > self.limit:
                self.make_room(len(new), blocks)  # evict first, then grow no further
                need = len(new) - len(self._free)
            if need > 0 and self.limit > 0 and self.capacity + need > self.limit:
                room = len(self._free) + max(0, self.limit - self.capacity)
                self.dropped += len(new) - room
                new = new[:room]
                need = len(new) - len(self._free)
        if len(new):
            self._cover(new)
            if need > 0:
                self._grow_capacity(self.capacity + need)
            taken = torch.tensor([self._free.pop() for _ in range(len(new))], dtype=torch.int64)
            self.coords[taken] = new
            self.used[taken] = True
            rel = (new - self.lo).to(self.index.device)
            self.index[rel[:, 0], rel[:, 1], rel[:, 2]] = taken.to(torch.int32).to(self.index.device)
            self.version += 1
        else:
            taken = torch.zeros(0, dtype=torch.int64)
        self.touch(blocks)
        return taken

    def touch(self, blocks: Tensor) -> None:
        """Stamp allocated blocks [M, 3] as observed now (eviction drops the least recently observed)."""
        slots = self.lookup(torch.as_tensor(blocks, dtype=torch.int64).cpu().reshape(-1, 3))
        slots = slots[slots >= 0]
        self.last_seen[slots] = self.clock

    def free(self, slots: Tensor) -> None:
        """Drop blocks (their voxels go back to the initial values; the slots are reused)."""
        slots = torch.as_tensor(slots, dtype=torch.int64).cpu().reshape(-1)
        slots = slots[self.used[slots]]
        if slots.numel() == 0:
            return
        rel = (self.coords[slots] - self.lo).to(self.index.device)
        self.index[rel[:, 0], rel[:, 1], rel[:, 2]] = -1
        self.used[slots] = False
        self._free.extend(int(s) for s in slots.tolist())
        for hook in self._free_hooks:
            hook(slots)
        self.version += 1

    def least_recently_observed(self, count: int, keep: Tensor | None = None) -> Tensor:
        """The ``count`` used slots observed longest ago (never those of the blocks ``keep`` [M, 3])."""
        used = self.used.clone()
        if keep is not None and len(keep):
            kept = self.lookup(torch.as_tensor(keep, dtype=torch.int64).cpu().reshape(-1, 3))
            used[kept[kept >= 0]] = False
        used = torch.nonzero(used, as_tuple=True)[0]
        order = torch.argsort(self.last_seen[used], stable=True)
        return used[order[:count]]

    def _cover(self, blocks: Tensor) -> None:
        """Grow the index so that it covers ``blocks`` (with a margin, so a moving robot does not re-pad each time)."""
        # One free block on every side: a voxel's upper corners may reach the next block (see grid_kernels).
        lo, hi = blocks.min(0).values - 1, blocks.max(0).values + 2
        if self.index.numel():
            cur_lo, cur_hi = self.lo, self.lo + torch.tensor(self.index.shape)
            if bool((lo >= cur_lo).all() and (hi <= cur_hi).all()):
                return
            lo, hi = torch.minimum(lo, cur_lo), torch.maximum(hi, cur_hi)
            margin = ((hi - lo) // 4).clamp_min(4)
            lo = torch.where(lo < cur_lo, lo - margin, lo)
            hi = torch.where(hi > cur_hi, hi + margin, hi)
        dims = (hi - lo).tolist()
        index = torch.full(dims, -1, dtype=torch.int32, device=self.device)
        if self.index.numel():
            o = (self.lo - lo).tolist()
            s = self.index.shape
            index[o[0] : o[0] + s[0], o[1] : o[1] + s[1], o[2] : o[2] + s[2]] = self.index
        self.index, self.lo = index, lo

    def _grow_capacity(self, needed: int, exact: bool = False) -> None:
        """Room for ``needed`` blocks, or ``exact``ly ``needed``: otherwise the capacity grows by ``GROWTH`` (at
        least 64 blocks), so that a map which gains a few blocks late in a long run takes a small step in memory
        rather than doubling it; never past ``limit`` unless ``needed`` itself is (the map evicts back under it)."""
        old = self.capacity
        if exact:
            capacity = max(needed, old)
        else:
            capacity = max(needed, old + max(64, int(np.ceil(self.GROWTH * old))))
            if self.limit > 0:
                capacity = max(needed, min(capacity, self.limit))
        self.coords = torch.cat([self.coords, torch.zeros((capacity - old, 3), dtype=torch.int64)])
        self.used = torch.cat([self.used, torch.zeros(capacity - old, dtype=torch.bool)])
        self.last_seen = torch.cat([self.last_seen, torch.zeros(capacity - old, dtype=torch.int64)])
        self._free.extend(range(capacity - 1, old - 1, -1))  # pop() hands out the lowest first
        for hook in self._grow_hooks:
            hook(capacity)

    # --- state ---
    def state(self) -> dict:
        """Arrays of the used blocks (coordinates, last observation) and the clock: enough to rebuild the index."""
        used = torch.nonzero(self.used, as_tuple=True)[0]
        return {
            "slots": used.numpy().astype(np.int64),
            "coords": self.coords[used].numpy().astype(np.int64),
            "last_seen": self.last_seen[used].numpy().astype(np.int64),
            "clock": int(self.clock),
            "capacity": self.capacity,
        }

    def load(self, state: dict) -> None:
        """Rebuild from :meth:`state` (the grids' rows stay where their slots say)."""
        capacity = int(state["capacity"])
        if capacity > self.capacity:
            self._grow_capacity(capacity, exact=True)
        slots = torch.as_tensor(np.asarray(state["slots"]), dtype=torch.int64)
        coords = torch.as_tensor(np.asarray(state["coords"]), dtype=torch.int64).reshape(-1, 3)
        if len(slots) != len(coords) or (len(slots) and (slots.min() < 0 or slots.max() >= self.capacity)):
            raise ValueError(f"block map: {len(slots)} slots for {len(coords)} coordinates within capacity "
                             f"{self.capacity}: inconsistent")
        self.used[:] = False
        self.index = torch.full((0, 0, 0), -1, dtype=torch.int32, device=self.device)
        if len(slots):
            self._cover(coords)
            self.coords[slots] = coords
            self.used[slots] = True
            self.last_seen[slots] = torch.as_tensor(np.asarray(state["last_seen"]), dtype=torch.int64)
            rel = (coords - self.lo).to(self.index.device)
            self.index[rel[:, 0], rel[:, 1], rel[:, 2]] = slots.to(torch.int32).to(self.index.device)
        self._free = sorted(set(range(self.capacity)) - set(slots.tolist()), reverse=True)
        self.clock = int(state["clock"])
        self.version += 1


class SparseBlockGrid(nn.Module):
    """One layer: ``channels`` values per voxel corner, ``factor`` times coarser than the map's finest voxel, stored
    as rows [capacity * n^3 + 1, C] (n = block_voxels / factor corners per block edge; the last row is a null row
    that unallocated corners point at, with zero weight)."""

    def __init__(self, blocks: BlockMap, factor: int, channels: int, init: float = 0.0, noise: float = 0.0) -> None:
        super().__init__()
        if blocks.block_voxels % factor:
            raise ValueError(f"SparseBlockGrid: block of {blocks.block_voxels} voxels is not divisible by {factor}")
        self.blocks = blocks
        self.factor = int(factor)
        self.n = blocks.block_voxels // self.factor
        self.init = float(init)
        self.noise = float(noise)
        self.weight = nn.Parameter(self._fresh(blocks.capacity * self.n**3 + 1, channels))
        self._gradient_sum: tuple[Tensor, Tensor] | None = None
        """(sum [rows, C], touched [rows]): a backward pass adds the corners' gradients there; zero between passes."""
        self._handed: tuple[int, int] | None = None
        """(data pointer, count) of the rows of the last gradient :meth:`row_gradient` made (see :meth:`_summed`)."""
        self.weight.register_post_accumulate_grad_hook(self._summed)
        blocks.on_grow(self._grow)
        blocks.on_free(self._reset)

    def _fresh(self, rows: int, channels: int, device: torch.device | None = None) -> Tensor:
        w = torch.full((rows, channels), self.init, device=device)
        if self.noise > 0:
            w += torch.randn_like(w) * self.noise
        return w

    @property
    def channels(self) -> int:
        return int(self.weight.shape[1])

    @property
    def voxel(self) -> float:
        return self.blocks.voxel * self.factor

    def _grow(self, capacity: int) -> None:
        old = self.weight.data
        rows = capacity * self.n**3 + 1
        new = self._fresh(rows, self.channels, device=old.device)
        new[: old.shape[0] - 1] = old[:-1]
        new[-1] = self.init
        self.weight.data = new  # the same Parameter: optimisers pad their state (LazyGridAdam)
        self._gradient_sum = None  # made again at the new size by the next backward pass

    def slot_rows(self, slots: Tensor) -> Tensor:
        """[S] slots -> [S * n^3] their rows."""
        per = self.n**3
        return (slots[:, None] * per + torch.arange(per)[None, :]).reshape(-1).to(self.weight.device)

    RESET_ROWS = 1 << 16
    """Rows re-initialised at a time when blocks are freed: an eviction of a third of a 1 GB map would otherwise
    build the fresh values of all its rows at once, a transient of a few hundred MB on top of the map."""

    def slot_chunks(self, slots: Tensor):  # noqa: ANN201 - a generator of [S'] slot tensors
        """``slots`` in pieces of at most ``RESET_ROWS`` rows."""
        step = max(1, self.RESET_ROWS // self.n**3)
        for s in range(0, len(slots), step):
            yield slots[s : s + step]

    @torch.no_grad()
    def _reset(self, slots: Tensor) -> None:
        for part in self.slot_chunks(slots):
            rows = self.slot_rows(part)
            self.weight.data[rows] = self._fresh(len(rows), self.channels, device=self.weight.device)

    def corner_rows(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """[N, 3] world points -> (rows [N, 8], trilinear weights [N, 8] (zero at unallocated corners),
        allocated weight [N] (sum of the weights that landed on allocated corners)); corner order x fastest
        (:func:`opennerf_core.grid_kernels.corner_rows_weights`, compiled on the CPU)."""
        index, null = self.blocks.index, self.weight.shape[0] - 1
        if index.numel() == 0:
            w = torch.zeros(points.shape[0], 8, dtype=points.dtype, device=points.device)
            return torch.full((points.shape[0], 8), null, dtype=torch.int64, device=points.device), w, w.sum(dim=1)
        device = points.device
        rows, w = fast_corner_rows_weights(
            points, index.view(-1).to(device), self.blocks.lo.to(device),
            torch.tensor(index.shape, dtype=torch.int64, device=device),
            torch.tensor(self.voxel, dtype=points.dtype, device=device), self.n, null)
        return rows, w, w.sum(dim=1)

    def forward(self, points: Tensor | PointCorners) -> tuple[Tensor, Tensor]:
        """[N, 3] world points (or their :class:`PointCorners`) -> ([N, C] trilinear values, [N] weight on allocated
        corners); unallocated corners read the initial value. The weight's gradient is row-sparse and coalesced (see
        :class:`_TrilinearRead`)."""
        rows, w, covered = points.of(self) if isinstance(points, PointCorners) else self.corner_rows(points)
        out = _TrilinearRead.apply(self.weight, rows, w, self)
        if self.init != 0.0:
            out = out + (1.0 - covered)[:, None] * self.init
        return out, covered

    @torch.no_grad()
    def row_gradient(self, rows: Tensor, w: Tensor, grad_out: Tensor) -> Tensor:
        """The gradient of the weight for a read of ``rows`` [N, 8] with trilinear weights ``w`` [N, 8] whose output
        got ``grad_out`` [N, C]: a coalesced sparse [rows, C] tensor of the touched rows, each summed once (in a
        persistent sum). An embedding lookup's gradient instead lists all 8 N (row, [C] value) pairs, and the step
        holds those of every layer from its backward pass to the next step's ``zero_grad``."""
        weight = self.weight
        acc = self._gradient_sum
        if acc is None or acc[0].shape != weight.shape or acc[0].device != weight.device:
            acc = (torch.zeros_like(weight), torch.zeros(weight.shape[0], dtype=torch.bool, device=weight.device))
            self._gradient_sum = acc
        total, flag = acc
        fast_scatter_corner_gradients(total, flag, rows, w.to(weight.dtype), grad_out.to(weight.dtype))
        touched = torch.nonzero(flag, as_tuple=True)[0]
        flag[touched] = False
        values = total.index_select(0, touched)
        total.index_fill_(0, touched, 0.0)
        rows_of = touched[None]
        self._handed = (rows_of.data_ptr(), int(touched.numel()))
        return torch.sparse_coo_tensor(rows_of, values, weight.shape, is_coalesced=True, check_invariants=False)

    def _summed(self, weight: Tensor) -> None:
        """After autograd stored the weight's gradient: autograd keeps a gradient's rows and values but not its
        coalesced flag; when the stored gradient is exactly the one :meth:`row_gradient` made (not a sum of several
        reads), mark it coalesced again, so the optimiser takes its rows as they are instead of summing them again."""
        handed, self._handed = self._handed, None
        grad = weight.grad
        if (handed is not None and grad is not None and grad.is_sparse and not grad.is_coalesced()
                and (grad._indices().data_ptr(), grad._nnz()) == handed):
            grad._coalesced_(True)

    @torch.no_grad()
    def set_nearest(self, points: Tensor, value: float) -> int:
        """Set the voxel corner nearest to each point [N, 3] (where allocated) to ``value``; returns how many."""
        g = torch.round(points / self.voxel).long()
        blk = torch.div(g, self.n, rounding_mode="floor")
        local = g - blk * self.n
        slots = self.blocks.lookup(blk)
        ok = slots >= 0
        rows = slots[ok] * self.n**3 + local[ok, 0] + self.n * (local[ok, 1] + self.n * local[ok, 2])
        self.weight.data[rows.to(self.weight.device)] = value
        return int(rows.numel())

    def bytes_per_block(self) -> int:
        return self.n**3 * self.channels * self.weight.element_size()


class PointCorners:
    """One set of points [N, 3] and their corner rows and weights (:meth:`SparseBlockGrid.corner_rows`), made once per
    grid factor and shared by every grid of that factor: the grids of a field share one block map, so density,
    colour and embedding grids of one voxel size read the same rows. A :meth:`subset` (the samples a ray's colour
    and embedding are read at) gathers them from its parent where the parent has them.

    Measured on the demo without depth (one thread): the colour and embedding reads of a training step made their
    six corner computations on the density's samples again, 40 ms of a 0.8 s step."""

    def __init__(self, points: Tensor, parent: PointCorners | None = None, index: Tensor | None = None) -> None:
        self.points = points
        self._parent, self._index = parent, index
        self._made: dict[tuple[int, int], tuple[Tensor, Tensor, Tensor]] = {}

    def of(self, grid: SparseBlockGrid) -> tuple[Tensor, Tensor, Tensor]:
        """(rows [N, 8], weights [N, 8], allocated weight [N]) of these points in ``grid``."""
        key = (grid.factor, int(grid.weight.shape[0]))  # a grid's rows follow from its factor and the block map
        made = self._made.get(key)
        if made is None:
            have = self._parent._made.get(key) if self._parent is not None else None
            made = (tuple(t[self._index] for t in have) if have is not None else grid.corner_rows(self.points))
            self._made[key] = made
        return made

    def subset(self, index: Tensor) -> PointCorners:
        """The points ``index`` [L] of these, with the corners already made gathered instead of made again."""
        return PointCorners(self.points[index], self, index)


class _TrilinearRead(torch.autograd.Function):
    """``sum_k w[:, k] * weight[rows[:, k]]`` for rows [N, 8] and weights w [N, 8]; the backward pass hands the weight
    a coalesced row gradient (:meth:`SparseBlockGrid.row_gradient`). Neither pass makes the [N, 8, C] corner values."""

    @staticmethod
    def forward(ctx, weight: Tensor, rows: Tensor, w: Tensor, grid: SparseBlockGrid) -> Tensor:  # noqa: ANN001
        # A bag of 8 rows per point summed with the trilinear weights: never the [N, 8, C] corner values (for a step's
        # samples those were ~100 MB per layer, made and freed on every read).
        out = F.embedding_bag(rows, weight, per_sample_weights=w.to(weight.dtype), mode="sum")
        ctx.save_for_backward(rows, w, weight)
        ctx.grid = grid
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # noqa: ANN001, ANN205 - autograd's signature
        rows, w, weight = ctx.saved_tensors
        grad_weight = ctx.grid.row_gradient(rows, w, grad_out) if ctx.needs_input_grad[0] else None
        grad_w = None
        if ctx.needs_input_grad[2]:
            grad_w = torch.stack([(weight.index_select(0, rows[:, k]) * grad_out).sum(dim=1)
                                  for k in range(rows.shape[1])], dim=1).to(w.dtype)
        return grad_weight, None, grad_w, None



def unique_in_order(rows: np.ndarray) -> np.ndarray:
    """The distinct rows of ``rows`` [M, 3] in the order of their first occurrence."""
    if len(rows) == 0:
        return rows
    _, first = np.unique(rows, axis=0, return_index=True)
    return rows[np.sort(first)]


__all__ = ["BlockMap", "PointCorners", "SparseBlockGrid", "unique_in_order"]
