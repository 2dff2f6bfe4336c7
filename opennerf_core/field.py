"""The embedding NeRF: block-sparse voxel grids for density and appearance (a map that grows where the cameras
look), and a separate, direction-independent embedding branch with one linear head per level.

Why voxel grids: on this project's CPUs a trilinear grid read costs a fraction of a hash grid or an MLP per sample,
and with depth (sensor, triangulated or rendered) the samples concentrate near surfaces, so a modest resolution
suffices; on CUDA the same code is simply faster. Why blocks: a robot's map has no fixed box; blocks are allocated
where surfaces are observed and evicted when the map outgrows its memory cap (opennerf_core/blocks.py). Why linear
heads: rendering commutes with an affine map, so the renderer integrates a low-dimensional feature
(``embed_channels``) instead of a D-dimensional embedding, and the result is exactly the paper's rendered embedding
of per-point embeddings ``e(x) = A_level f(x) + b_level``.

The embedding branch shares no parameter with density or colour, and the renderer detaches the sample weights before
integrating it, so the distillation loss reaches neither (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from opennerf_core.blocks import BlockMap, PointCorners, SparseBlockGrid

EMBED_LEVELS = ("object", "part", "background")
"""Embedding heads of the field: the paper's hierarchical levels (object and part distil the fused mask embeddings,
background the per-pixel features of every pixel; a query's "auto" level chooses among them,
:func:`opennerf_core.query.choose_level`)."""


@dataclass
class FieldConfig:
    """Configuration of :class:`EmbeddingField` (runtime values - voxel size, embedding size - go to ``setup``)."""

    resolution: int = 128
    """Voxels along the longest side of the first keyframes' bound, when ``voxel_size`` is 0: fixes the finest voxel
    edge once; the map then grows block by block wherever the cameras look, at that voxel size."""
    voxel_size: float = 0.0
    """Finest voxel edge in metres (density, and the finest appearance/embedding level); 0: from ``resolution``."""
    block_voxels: int = 8
    """Finest voxels along a block's edge (blocks are allocated, observed and evicted as units)."""
    density_coarse_factors: tuple[int, ...] = ()
    """Coarser density grids, each this many finest voxels per voxel (a divisor of ``block_voxels``), whose raw
    values are added to the finest grid's before the softplus. A coarse level sees the rays of many fine voxels and
    forms surfaces in few steps where no depth seeds them; the finest grid (the one depth seeds) adds detail."""
    density_coarse_factors_without_depth: tuple[int, ...] = (8, 4, 2)
    """``density_coarse_factors`` of a field whose first keyframes have no sensor depth (the engine picks it when
    it builds the field): measured on the demo without depth, 150 steps, they took the objects' AUPRC from 60 to
    81; with depth they cost time and raised FPR95, so a field with sensor depth keeps the finest grid alone."""
    without_depth: bool = False
    """Set by the engine on a field whose first keyframes have no sensor depth: it then has the coarse density
    levels above and trains and renders with ``TrainerConfig.sampling_without_depth`` (kept in checkpoints)."""
    color_levels: tuple[int, ...] = (32, 64, 128)
    """Resolutions of the appearance grids relative to ``resolution`` (128/32: a voxel 4x the finest); their
    features are concatenated. Coarse levels see many rays per voxel and converge in few steps; fine levels add
    detail."""
    color_channels_per_level: int = 8
    """Appearance features per voxel and level, decoded with the view direction by a small MLP."""
    embed_levels: tuple[int, ...] = (32, 64, 128)
    """Resolutions of the embedding feature grids (concatenated, like the appearance grids)."""
    embed_channels_per_level: int = 16
    """Embedding features per voxel and level; a linear head per hierarchy level maps them to an embedding."""
    color_hidden: int = 32
    """Hidden width of the colour MLP."""
    density_init: float = -4.0
    """Initial raw density of allocated voxels (softplus(-4) ~ 0.018 per metre: empty); unallocated space is empty."""
    levels: tuple[str, ...] = EMBED_LEVELS
    """Embedding heads to build."""
    env_resolution: tuple[int, int] = (16, 32)
    """(latitude, longitude) cells of the environment map that stands for everything beyond the allocated map."""

    @property
    def color_channels(self) -> int:
        return self.color_channels_per_level * len(self.color_levels)

    @property
    def embed_channels(self) -> int:
        return self.embed_channels_per_level * len(self.embed_levels)

    def voxel_for(self, bound: np.ndarray) -> float:
        """The finest voxel edge: ``voxel_size``, or the longest side of ``bound`` [2, 3] over ``resolution``."""
        if self.voxel_size > 0:
            return float(self.voxel_size)
        extent = np.asarray(bound[1], dtype=np.float64) - np.asarray(bound[0], dtype=np.float64)
        if not np.all(np.isfinite(extent)) or not extent.max() > 0:
            raise ValueError(f"scene bound must have positive extent, got min {bound[0]} max {bound[1]}")
        return float(extent.max()) / self.resolution

    def factor(self, level_resolution: int) -> int:
        """How many finest voxels one voxel of a level with this resolution spans."""
        f = self.resolution // int(level_resolution)
        if f < 1 or f * int(level_resolution) != self.resolution or self.block_voxels % f:
            raise ValueError(f"grid level {level_resolution}: expected a divisor of resolution {self.resolution} "
                             f"whose factor divides block_voxels {self.block_voxels}")
        return f

    def coarse_factor(self, factor: int) -> int:
        """A coarse density level's factor, checked: an integer > 1 that divides ``block_voxels``."""
        f = int(factor)
        if f != factor or f < 2 or self.block_voxels % f:
            raise ValueError(f"density coarse factor {factor!r}: expected an integer > 1 that divides block_voxels "
                             f"{self.block_voxels}")
        return f

    def setup(self, bound: np.ndarray, embedding_dim: int) -> EmbeddingField:
        """A field whose voxel size comes from ``bound`` [2, 3] (see ``voxel_for``), with that bound allocated."""
        field = EmbeddingField(self, voxel=self.voxel_for(bound), embedding_dim=embedding_dim)
        field.allocate_box(np.asarray(bound, dtype=np.float64))
        return field


class EmbeddingField(nn.Module):
    """Density, view-dependent colour and per-level embeddings at 3D points of a block-sparse map that grows."""

    def __init__(self, config: FieldConfig, voxel: float, embedding_dim: int, capacity: int = 0) -> None:
        super().__init__()
        self.config = config
        self.embedding_dim = int(embedding_dim)
        self.blocks = BlockMap(voxel, config.block_voxels)
        if capacity:
            self.blocks._grow_capacity(int(capacity), exact=True)
        self.density_grid = SparseBlockGrid(self.blocks, 1, 1, init=config.density_init)
        self.density_coarse = nn.ModuleList(
            [SparseBlockGrid(self.blocks, config.coarse_factor(f), 1) for f in config.density_coarse_factors]
        )

        def grids(levels: tuple[int, ...], channels: int, noise: float) -> nn.ModuleList:
            return nn.ModuleList(
                [SparseBlockGrid(self.blocks, config.factor(r), channels, noise=noise) for r in levels]
            )

        self.color_grids = grids(config.color_levels, config.color_channels_per_level, 0.0)
        self.color_mlp = nn.Sequential(
            nn.Linear(config.color_channels + 3, config.color_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.color_hidden, 3),
        )
        self.embed_grids = grids(config.embed_levels, config.embed_channels_per_level, 0.01)
        self.embed_heads = nn.ModuleDict({lv: nn.Linear(config.embed_channels, embedding_dim) for lv in config.levels})
        # What lies beyond the map (far floor, walls, sky) is modelled as an environment map at infinity,
        # indexed by the ray direction: colour, and embedding features decoded by the same heads.
        eh, ew = config.env_resolution
        self.env_color = nn.Parameter(torch.zeros((1, 3, eh, ew)))
        self.env_embed = nn.ParameterDict(
            {lv: nn.Parameter(torch.zeros((1, embedding_dim, eh, ew))) for lv in config.levels}
        )
        self._aabb_version = -1
        self._aabb = torch.zeros(2, 3)

    # --- the map ---
    def grids(self) -> list[SparseBlockGrid]:
        return [self.density_grid, *self.density_coarse, *self.color_grids, *self.embed_grids]

    def _apply(self, fn, recurse=True):  # noqa: ANN001 - nn.Module's signature: .to(device) moves the index too
        out = super()._apply(fn, recurse)
        dev = self.density_grid.weight.device
        if self.blocks.device != dev:
            self.blocks.device = dev
            self.blocks.index = self.blocks.index.to(dev)
        self._aabb_version = -1
        return out

    @property
    def aabb(self) -> Tensor:
        """[2, 3] box of the allocated blocks (world frame), for ray-box tests; zero when nothing is allocated."""
        if self._aabb_version != self.blocks.version:
            b = self.blocks.bounds()
            dev = self.density_grid.weight.device
            self._aabb = torch.zeros(2, 3, device=dev) if b is None else torch.as_tensor(b, dtype=torch.float32,
                                                                                          device=dev)
            self._aabb_version = self.blocks.version
        return self._aabb

    def block_bytes(self) -> int:
        """Bytes of one block over every layer, with the optimiser's momentum and the gradient sum (x3)."""
        return 3 * sum(g.bytes_per_block() for g in self.grids())

    def map_bytes(self) -> int:
        """Bytes of the allocated blocks (what the memory cap bounds)."""
        return self.blocks.num_blocks * self.block_bytes()

    def reserved_bytes(self) -> int:
        """Bytes the grids hold: every slot of the capacity, allocated or free (at most about the cap)."""
        return self.blocks.capacity * self.block_bytes()

    def allocate_points(self, points: np.ndarray, margin: float = 0.0, origin: np.ndarray | None = None) -> int:
        """Allocate the blocks that hold ``points`` [N, 3] (and those within ``margin`` metres); mark them observed.
        Returns how many blocks were new. At the block map's limit the points nearest ``origin`` (the camera; default
        the given order) get their blocks first."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) == 0:
            return 0
        if origin is not None:
            pts = pts[np.argsort(np.linalg.norm(pts - np.asarray(origin, np.float64).reshape(1, 3), axis=1))]
        bs = self.blocks.block_size
        keys = np.floor(pts / bs).astype(np.int64)
        if margin > 0:
            # Neighbouring blocks only for points within ``margin`` of a face: a surface band, not a thick shell.
            frac = pts / bs - keys
            near_lo, near_hi = frac < margin / bs, frac > 1.0 - margin / bs
            extra = [keys]
            for axis in range(3):
                for near, step in ((near_lo, -1), (near_hi, 1)):
                    sel = near[:, axis]
                    if sel.any():
                        k = keys[sel].copy()
                        k[:, axis] += step
                        extra.append(k)
            keys = np.concatenate(extra)  # the points' own blocks first, then their neighbours in the band
        return int(self.blocks.allocate(torch.from_numpy(keys)).numel())  # it drops duplicates, keeping the order

    def allocate_box(self, box: np.ndarray) -> int:
        """Allocate every block that intersects ``box`` [2, 3]."""
        bs = self.blocks.block_size
        lo = np.floor(np.asarray(box[0], np.float64) / bs).astype(np.int64)
        hi = np.floor(np.asarray(box[1], np.float64) / bs).astype(np.int64)
        axes = [np.arange(a, b + 1) for a, b in zip(lo, hi)]
        keys = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        keys = keys[np.argsort(np.abs(keys - 0.5 * (lo + hi)).sum(axis=1), kind="stable")]  # the middle first
        return int(self.blocks.allocate(torch.from_numpy(keys)).numel())

    # --- parameter groups: the embedding branch is kept apart from density and colour ---
    def geometry_parameters(self) -> list[nn.Parameter]:
        return [self.density_grid.weight, *(g.weight for g in self.density_coarse)]

    def color_parameters(self) -> list[nn.Parameter]:
        return [*(g.weight for g in self.color_grids), self.env_color, *self.color_mlp.parameters()]

    def embedding_parameters(self) -> list[nn.Parameter]:
        return [*(g.weight for g in self.embed_grids), *self.env_embed.parameters(), *self.embed_heads.parameters()]

    @property
    def voxel_size(self) -> float:
        return self.blocks.voxel

    # Points are [N, 3] world points, or their PointCorners when several reads share them (one render's samples).
    def density(self, points: Tensor | PointCorners) -> Tensor:
        """[N, 3] -> [N] density per metre (zero where no block is allocated)."""
        raw, covered = self.density_grid(points)
        for grid in self.density_coarse:
            raw = raw + grid(points)[0]
        return F.softplus(raw[:, 0]) * (covered > 0).to(raw.dtype)

    def color(self, points: Tensor | PointCorners, directions: Tensor) -> Tensor:
        """[N, 3] points and unit view directions -> [N, 3] RGB in [0, 1]."""
        feats = torch.cat([g(points)[0] for g in self.color_grids], dim=-1)
        return torch.sigmoid(self.color_mlp(torch.cat([feats, directions], dim=-1)))

    def embedding_features(self, points: Tensor | PointCorners) -> Tensor:
        """[N, 3] -> [N, embed_channels]: direction-independent; a head maps them to a level's embedding."""
        return torch.cat([g(points)[0] for g in self.embed_grids], dim=-1)

    def decode_embedding(self, features: Tensor, level: str, opacity: Tensor, directions: Tensor) -> Tensor:
        """Integrated features [N, C], their opacity [N] and the rays' directions [N, 3] -> [N, D] embeddings.

        Each point's embedding is ``A f + b``, so integrating features first and applying the head once is exact:
        ``sum w (A f + b) = A (sum w f) + opacity b``; what the ray does not hit takes the environment's embedding.
        """
        head = self.embed_heads[level]
        out = features @ head.weight.t() + opacity[:, None] * head.bias
        rest = 1.0 - opacity
        # Only rays that see past the scene need the (D-channel) environment read.
        sel = torch.nonzero(rest > 1e-3, as_tuple=True)[0]
        if sel.numel() == 0:
            return out
        return out.index_add(0, sel, rest[sel, None] * self.env_embedding_at(directions[sel], level))

    @staticmethod
    def _env_coords(directions: Tensor) -> Tensor:
        """Unit directions [N, 3] -> [N, 2] (longitude, latitude) in [-1, 1] for grid_sample (world z up)."""
        lon = torch.atan2(directions[:, 1], directions[:, 0]) / torch.pi
        lat = torch.asin(directions[:, 2].clamp(-1.0, 1.0)) / (torch.pi / 2)
        return torch.stack([lon, -lat], dim=-1)

    def _env_sample(self, grid: Tensor, directions: Tensor) -> Tensor:
        coords = self._env_coords(directions).view(1, -1, 1, 2)
        out = F.grid_sample(grid, coords, mode="bilinear", padding_mode="border", align_corners=True)
        return out.view(grid.shape[1], -1).t()

    def env_color_at(self, directions: Tensor) -> Tensor:
        """[N, 3] unit directions -> [N, 3] colour of what lies beyond the box."""
        return torch.sigmoid(self._env_sample(self.env_color, directions))

    def env_embedding_at(self, directions: Tensor, level: str) -> Tensor:
        """[N, 3] unit directions -> [N, D] embedding (of ``level``) of what lies beyond the box."""
        return self._env_sample(self.env_embed[level], directions)

    def env_relevancy_at(self, directions: Tensor, level: str, text_embedding: Tensor) -> Tensor:
        """[N] dot products of the environment's embedding with a [D] text embedding (the map is projected first:
        one channel to sample instead of D)."""
        grid = torch.einsum("bdhw,d->bhw", self.env_embed[level], text_embedding)[:, None]
        return self._env_sample(grid, directions)[:, 0]


def field_state(field: EmbeddingField) -> dict:
    """Everything needed to rebuild a field (config, voxel size, embedding size, block map, weights): nested dicts
    whose numpy/tensor leaves are data and whose other leaves are JSON values."""
    # Compacted: the used blocks become slots 0..B-1 and only their rows (and each grid's null row) are kept, so a
    # checkpoint grows with the map, not with the capacity the block map has reserved for growth.
    used = torch.nonzero(field.blocks.used, as_tuple=True)[0]
    blocks = {**field.blocks.state(), "slots": np.arange(len(used), dtype=np.int64), "capacity": int(len(used))}
    grids = {f"{name}.weight": grid for name, grid in field.named_modules() if isinstance(grid, SparseBlockGrid)}
    state_dict = {}
    for key, value in field.state_dict().items():
        grid = grids.get(key)
        if grid is not None:
            rows = grid.slot_rows(used)
            null = torch.tensor([value.shape[0] - 1], device=rows.device)
            state_dict[key] = value[torch.cat([rows, null])].detach().cpu()  # a gather: a copy
        else:
            # clone: on the CPU .cpu() is a view, and training may keep changing the weights while they are written
            state_dict[key] = value.detach().cpu().clone()
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(field.config).items()},
        "voxel": field.voxel_size,
        "embedding_dim": field.embedding_dim,
        "blocks": blocks,
        "state_dict": state_dict,
    }


def field_config_from_dict(cfg: dict) -> FieldConfig:
    cfg = dict(cfg)
    for key in ("levels", "color_levels", "embed_levels", "env_resolution", "density_coarse_factors",
                "density_coarse_factors_without_depth"):
        if key in cfg:
            cfg[key] = tuple(cfg[key])
    cfg.setdefault("density_coarse_factors", ())  # files written before coarse density levels hold the finest only
    return FieldConfig(**{k: v for k, v in cfg.items() if k in FieldConfig.__dataclass_fields__})


def field_skeleton(state: dict) -> EmbeddingField:
    """The field a state describes, with fresh weights of the right shapes (its JSON part is enough)."""
    return EmbeddingField(field_config_from_dict(state["config"]), voxel=float(state["voxel"]),
                          embedding_dim=int(state["embedding_dim"]), capacity=int(state["blocks"]["capacity"]))


def field_from_state(state: dict, device: str | torch.device = "cpu") -> EmbeddingField:
    model = field_skeleton(state)
    model.blocks.load(state["blocks"])
    model.load_state_dict(state["state_dict"])
    return model.to(device)


__all__ = ["EMBED_LEVELS", "EmbeddingField", "FieldConfig", "field_from_state", "field_skeleton", "field_state"]
