"""The embedding NeRF: dense voxel grids for density and appearance, and a separate, direction-independent embedding
branch with one linear head per level.

Why dense grids: on this project's CPUs a dense grid read with ``grid_sample`` costs a fraction of a hash grid or an
MLP per sample, and with depth (sensor or rendered) the samples concentrate near surfaces, so a modest resolution
suffices; on CUDA the same code is simply faster. Why linear heads: rendering commutes with an affine map, so the
renderer integrates a low-dimensional feature (``embed_channels``) instead of a D-dimensional embedding, and the
result is exactly the paper's rendered embedding of per-point embeddings ``e(x) = A_level f(x) + b_level``.

The embedding branch shares no parameter with density or colour, and the renderer detaches the sample weights before
integrating it, so the distillation loss reaches neither (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from opennerf_core.voxels import VoxelGrid

EMBED_LEVELS = ("object", "part", "background")
"""Embedding heads of the field: the paper's hierarchical levels."""


@dataclass
class FieldConfig:
    """Configuration of :class:`EmbeddingField` (runtime values - bounds, embedding size - go to ``setup``)."""

    resolution: int = 128
    """Voxels along the longest side of the scene box for density (the finest level of the other grids too)."""
    color_levels: tuple[int, ...] = (32, 64, 128)
    """Resolutions (voxels along the longest side) of the appearance grids; their features are concatenated.
    Coarse levels see many rays per voxel and converge in few steps; fine levels add detail."""
    color_channels_per_level: int = 8
    """Appearance features per voxel and level, decoded with the view direction by a small MLP."""
    embed_levels: tuple[int, ...] = (32, 64, 128)
    """Resolutions of the embedding feature grids (concatenated, like the appearance grids)."""
    embed_channels_per_level: int = 16
    """Embedding features per voxel and level; a linear head per hierarchy level maps them to an embedding."""
    color_hidden: int = 32
    """Hidden width of the colour MLP."""
    density_init: float = -4.0
    """Initial raw density (softplus(-4) ~ 0.018 per metre: empty)."""
    levels: tuple[str, ...] = EMBED_LEVELS
    """Embedding heads to build."""
    env_resolution: tuple[int, int] = (16, 32)
    """(latitude, longitude) cells of the environment map that stands for everything outside the scene box."""

    @property
    def color_channels(self) -> int:
        return self.color_channels_per_level * len(self.color_levels)

    @property
    def embed_channels(self) -> int:
        return self.embed_channels_per_level * len(self.embed_levels)

    def setup(self, aabb: np.ndarray, embedding_dim: int) -> EmbeddingField:
        return EmbeddingField(self, aabb=aabb, embedding_dim=embedding_dim)


def grid_shape(aabb: np.ndarray, resolution: int) -> tuple[int, int, int]:
    """Voxels per axis (x, y, z) for a box, ``resolution`` along its longest side, at least 4 per axis."""
    extent = np.asarray(aabb[1], dtype=np.float64) - np.asarray(aabb[0], dtype=np.float64)
    if not np.all(extent > 0):
        raise ValueError(f"scene box must have positive extent, got min {aabb[0]} max {aabb[1]}")
    scale = resolution / float(extent.max())
    return tuple(int(max(4, round(e * scale))) for e in extent)  # type: ignore[return-value]


class EmbeddingField(nn.Module):
    """Density, view-dependent colour and per-level embeddings at 3D points inside an axis-aligned box."""

    def __init__(self, config: FieldConfig, aabb: np.ndarray, embedding_dim: int) -> None:
        super().__init__()
        self.config = config
        self.embedding_dim = int(embedding_dim)
        self.register_buffer("aabb", torch.as_tensor(np.asarray(aabb, dtype=np.float32)))  # [2, 3]
        self.density_grid = VoxelGrid(grid_shape(aabb, config.resolution), 1, init=config.density_init)

        def grids(levels: tuple[int, ...], channels: int, noise: float) -> nn.ModuleList:
            return nn.ModuleList([VoxelGrid(grid_shape(aabb, res), channels, noise=noise) for res in levels])

        self.color_grids = grids(config.color_levels, config.color_channels_per_level, 0.0)
        self.color_mlp = nn.Sequential(
            nn.Linear(config.color_channels + 3, config.color_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.color_hidden, 3),
        )
        self.embed_grids = grids(config.embed_levels, config.embed_channels_per_level, 0.01)
        self.embed_heads = nn.ModuleDict({lv: nn.Linear(config.embed_channels, embedding_dim) for lv in config.levels})
        # What lies beyond the scene box (far floor, walls, sky) is modelled as an environment map at infinity,
        # indexed by the ray direction: colour, and embedding features decoded by the same heads.
        eh, ew = config.env_resolution
        self.env_color = nn.Parameter(torch.zeros((1, 3, eh, ew)))
        self.env_embed = nn.ParameterDict(
            {lv: nn.Parameter(torch.zeros((1, embedding_dim, eh, ew))) for lv in config.levels}
        )

    # --- parameter groups: the embedding branch is kept apart from density and colour ---
    def geometry_parameters(self) -> list[nn.Parameter]:
        return [self.density_grid.weight]

    def color_parameters(self) -> list[nn.Parameter]:
        return [*(g.weight for g in self.color_grids), self.env_color, *self.color_mlp.parameters()]

    def embedding_parameters(self) -> list[nn.Parameter]:
        return [*(g.weight for g in self.embed_grids), *self.env_embed.parameters(), *self.embed_heads.parameters()]

    @property
    def voxel_size(self) -> float:
        extent = (self.aabb[1] - self.aabb[0]).max().item()
        return extent / float(self.config.resolution)

    def normalize(self, points: Tensor) -> Tensor:
        """[..., 3] world points -> [..., 3] grid coordinates in [-1, 1] (outside the box: beyond)."""
        return (points - self.aabb[0]) / (self.aabb[1] - self.aabb[0]) * 2.0 - 1.0

    def inside(self, coords: Tensor) -> Tensor:
        return (coords.abs() <= 1.0).all(dim=-1)

    def density(self, points: Tensor) -> Tensor:
        """[N, 3] -> [N] density per metre (zero outside the box)."""
        coords = self.normalize(points)
        raw = self.density_grid(coords)[:, 0]
        return F.softplus(raw) * self.inside(coords).to(raw.dtype)

    def color(self, points: Tensor, directions: Tensor) -> Tensor:
        """[N, 3] points and unit view directions -> [N, 3] RGB in [0, 1]."""
        coords = self.normalize(points)
        feats = torch.cat([g(coords) for g in self.color_grids], dim=-1)
        return torch.sigmoid(self.color_mlp(torch.cat([feats, directions], dim=-1)))

    def embedding_features(self, points: Tensor) -> Tensor:
        """[N, 3] -> [N, embed_channels]: direction-independent; a head maps them to a level's embedding."""
        coords = self.normalize(points)
        return torch.cat([g(coords) for g in self.embed_grids], dim=-1)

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
    """Everything needed to rebuild a field (config, box, embedding size, weights) as plain objects."""
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(field.config).items()},
        "aabb": field.aabb.detach().cpu().numpy(),
        "embedding_dim": field.embedding_dim,
        # clone: on the CPU .cpu() is a view, and training may keep changing the weights while they are written
        "state_dict": {k: v.detach().cpu().clone() for k, v in field.state_dict().items()},
    }


def field_from_state(state: dict, device: str | torch.device = "cpu") -> EmbeddingField:
    cfg = dict(state["config"])
    for key in ("levels", "color_levels", "embed_levels", "env_resolution"):
        if key in cfg:
            cfg[key] = tuple(cfg[key])
    config = FieldConfig(**{k: v for k, v in cfg.items() if k in FieldConfig.__dataclass_fields__})
    model = EmbeddingField(config, aabb=np.asarray(state["aabb"]), embedding_dim=int(state["embedding_dim"]))
    model.load_state_dict(state["state_dict"])
    return model.to(device)


__all__ = ["EMBED_LEVELS", "EmbeddingField", "FieldConfig", "field_from_state", "field_state", "grid_shape"]
