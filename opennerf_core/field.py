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
        nx, ny, nz = grid_shape(aabb, config.resolution)
        # grid_sample reads [N, C, D, H, W] with coordinates (x, y, z) -> (W, H, D).
        self.density_grid = nn.Parameter(torch.full((1, 1, nz, ny, nx), float(config.density_init)))

        def grids(levels: tuple[int, ...], channels: int, scale: float) -> nn.ParameterList:
            out = []
            for res in levels:
                gx, gy, gz = grid_shape(aabb, res)
                out.append(nn.Parameter(torch.randn((1, channels, gz, gy, gx)) * scale))
            return nn.ParameterList(out)

        self.color_grids = grids(config.color_levels, config.color_channels_per_level, 0.0)
        self.color_mlp = nn.Sequential(
            nn.Linear(config.color_channels + 3, config.color_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.color_hidden, 3),
        )
        self.embed_grids = grids(config.embed_levels, config.embed_channels_per_level, 0.01)
        self.embed_heads = nn.ModuleDict({lv: nn.Linear(config.embed_channels, embedding_dim) for lv in config.levels})
        # Embedding of empty space / far background, composited like a background colour.
        self.embed_background = nn.ParameterDict(
            {lv: nn.Parameter(torch.zeros(embedding_dim)) for lv in config.levels}
        )
        self.rgb_background = nn.Parameter(torch.zeros(3))

    # --- parameter groups: the embedding branch is kept apart from density and colour ---
    def geometry_parameters(self) -> list[nn.Parameter]:
        return [self.density_grid]

    def color_parameters(self) -> list[nn.Parameter]:
        return [*self.color_grids, self.rgb_background, *self.color_mlp.parameters()]

    def embedding_parameters(self) -> list[nn.Parameter]:
        return [*self.embed_grids, *self.embed_heads.parameters(), *self.embed_background.parameters()]

    @property
    def voxel_size(self) -> float:
        extent = (self.aabb[1] - self.aabb[0]).max().item()
        return extent / float(self.config.resolution)

    def normalize(self, points: Tensor) -> Tensor:
        """[..., 3] world points -> [..., 3] grid coordinates in [-1, 1] (outside the box: beyond)."""
        return (points - self.aabb[0]) / (self.aabb[1] - self.aabb[0]) * 2.0 - 1.0

    @staticmethod
    def _sample(grid: Tensor, coords: Tensor) -> Tensor:
        """Trilinear read of ``grid`` [1, C, D, H, W] at ``coords`` [N, 3] in [-1, 1] -> [N, C] (zeros outside)."""
        out = F.grid_sample(grid, coords.view(1, -1, 1, 1, 3), mode="bilinear", align_corners=True)
        return out.view(grid.shape[1], -1).t()

    def inside(self, coords: Tensor) -> Tensor:
        return (coords.abs() <= 1.0).all(dim=-1)

    def density(self, points: Tensor) -> Tensor:
        """[N, 3] -> [N] density per metre (zero outside the box)."""
        coords = self.normalize(points)
        raw = self._sample(self.density_grid, coords)[:, 0]
        return F.softplus(raw) * self.inside(coords).to(raw.dtype)

    def color(self, points: Tensor, directions: Tensor) -> Tensor:
        """[N, 3] points and unit view directions -> [N, 3] RGB in [0, 1]."""
        coords = self.normalize(points)
        feats = torch.cat([self._sample(g, coords) for g in self.color_grids], dim=-1)
        return torch.sigmoid(self.color_mlp(torch.cat([feats, directions], dim=-1)))

    def embedding_features(self, points: Tensor) -> Tensor:
        """[N, 3] -> [N, embed_channels]: direction-independent; a head maps them to a level's embedding."""
        coords = self.normalize(points)
        return torch.cat([self._sample(g, coords) for g in self.embed_grids], dim=-1)

    def decode_embedding(self, features: Tensor, level: str, opacity: Tensor | None = None) -> Tensor:
        """Integrated features [N, C] (and their opacity [N]) -> [N, D] embeddings of ``level``.

        With ``opacity`` the affine head's bias is scaled by it and the background embedding fills the rest, which
        equals integrating per-point embeddings and compositing over the background.
        """
        head = self.embed_heads[level]
        out = features @ head.weight.t()
        if opacity is None:
            return out + head.bias
        return out + opacity[:, None] * head.bias + (1.0 - opacity)[:, None] * self.embed_background[level]

    def text_projection(self, text_embedding: Tensor, level: str) -> tuple[Tensor, Tensor]:
        """For a [D] text embedding t: (A^T t [C], b.t) so that relevancy = features . A^T t + opacity * b.t."""
        head = self.embed_heads[level]
        return head.weight.t() @ text_embedding, head.bias @ text_embedding


def field_state(field: EmbeddingField) -> dict:
    """Everything needed to rebuild a field (config, box, embedding size, weights) as plain objects."""
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(field.config).items()},
        "aabb": field.aabb.detach().cpu().numpy(),
        "embedding_dim": field.embedding_dim,
        "state_dict": {k: v.detach().cpu() for k, v in field.state_dict().items()},
    }


def field_from_state(state: dict, device: str | torch.device = "cpu") -> EmbeddingField:
    cfg = dict(state["config"])
    for key in ("levels", "color_levels", "embed_levels"):
        if key in cfg:
            cfg[key] = tuple(cfg[key])
    config = FieldConfig(**{k: v for k, v in cfg.items() if k in FieldConfig.__dataclass_fields__})
    model = EmbeddingField(config, aabb=np.asarray(state["aabb"]), embedding_dim=int(state["embedding_dim"]))
    model.load_state_dict(state["state_dict"])
    return model.to(device)


__all__ = ["EMBED_LEVELS", "EmbeddingField", "FieldConfig", "field_from_state", "field_state", "grid_shape"]
