"""Distilling keyframes into the embedding field: total loss = RGB MSE + 0.1 * Huber(embeddings) (+ an optional
depth term when the source has depth). The embedding loss only optimises the embedding branch: one head per level
(object, part, background), the background head trained on the per-pixel features everywhere, and its weight acts
through the embedding branch's learning rates (``TrainerConfig.embed_loss_weight``)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from opennerf_core.field import EmbeddingField
from opennerf_core.geometry import pixel_rays
from opennerf_core.knowledge import KnowledgeBase
from opennerf_core.optim import LazyGridAdam
from opennerf_core.pose_refinement import PoseAdam, PoseRefinementConfig, corrected
from opennerf_core.ray_store import Keyframe, RayStore
from opennerf_core.rendering import SamplingConfig, distortion_loss, free_space_loss, render_rays


@dataclass
class TrainerConfig:
    """Optimisation of the field."""

    rays_per_step: int = 4096
    """Rays (pixels) per optimisation step, drawn uniformly from all keyframes."""
    embed_loss_weight: float = 0.1
    """lambda of L = L_p + lambda L_e (the paper's 0.1). L_e is the only loss that reaches the embedding branch, and
    its optimisers (LazyGridAdam for the grids, Adam for the heads and environment) divide each gradient by its own
    running RMS, so a constant factor on it alone would cancel (only Adam's eps would see it). The weight therefore
    acts as it would on a plain gradient step, where it scales the embedding branch's steps relative to the NeRF's:
    it multiplies the embedding groups' learning rates by lambda / 0.1 (``lr_embed`` is tuned at the paper's 0.1;
    0 freezes the embedding branch). Density and colour never see it."""
    huber_delta: float = 1.25
    """Threshold of the Huber loss of L_e, applied per element of (rendered embedding - target) over the D
    embedding values and averaged. The targets are unit vectors (fused sum/|sum| rows, unit pixel features), whose
    elements differ from a converging prediction's by at most 2 and typically by ~1/sqrt(D) (0.05 at D = 384), so
    at 1.25 the loss is quadratic (0.5 MSE) almost everywhere and linear only for outlying elements of an
    untrained, unnormalised prediction."""
    depth_loss_weight: float = 0.05
    """Weight of the L1 depth loss on rays with sensor depth (0 disables); triangulated depth is weighted per pixel
    by its reprojection error (DS-NeRF)."""
    distortion_loss_weight: float = 0.0
    """Weight of Mip-NeRF 360's distortion loss (:func:`opennerf_core.rendering.distortion_loss`, distances in
    metres) on a field trained with sensor depth (0 disables)."""
    distortion_loss_weight_without_depth: float = 0.1
    """The same on a field built without sensor depth (``FieldConfig.without_depth``): nothing else keeps its
    density in one surface, and the demo without depth had floaters in front of and holes in its small objects."""
    free_space_loss_weight: float = 0.0
    """Weight of the free-space loss (:func:`opennerf_core.rendering.free_space_loss`) on a field trained with
    sensor depth: on a ray with a depth target, the weight of its samples in front of the target, nearer than it by
    ``free_space_margin`` of it plus the surface band, is pushed to 0 (0 disables)."""
    free_space_loss_weight_without_depth: float = 0.5
    """The same on a field built without sensor depth, on the rays with a triangulated or stereo target, weighted
    per pixel as the depth loss is. Without it the demo without depth grew fog above the table: views see the
    background through it, nothing measures depth there, and the depth loss alone moves only a ray's mean depth;
    a ray that sees the table behind the fog is evidence that the fog is not there."""
    free_space_margin: float = 0.05
    """See ``free_space_loss_weight``: the fraction of the target depth in front of it that is not pushed empty
    (a triangulated or stereo depth is off by a few per cent)."""
    sparse_depth_rays: float = 0.25
    """Fraction of each step's rays drawn from pixels that have a sparse (triangulated) depth target, when there are
    such pixels: a random pixel rarely hits one of the few hundred points a view sees."""
    lr_density: float = 0.5
    """Adam learning rate of the density grid."""
    lr_color: float = 0.05
    """Adam learning rate of the appearance grid (the colour MLP uses a tenth of it)."""
    lr_embed: float = 0.05
    """Adam learning rate of the embedding grid at ``embed_loss_weight`` 0.1 (heads use a tenth of it; both are
    scaled by embed_loss_weight / 0.1)."""
    init_density_from_depth: bool = True
    """Seed the density grid from back-projected depth before the first step (fast convergence on a CPU)."""
    init_density_value: float = 60.0
    """Raw density given to voxels that depth marks as surface."""
    region_size: float = 2.0
    """Rays are drawn so that every region (a cell of this many metres around what a keyframe looks at) gets the
    same share: regions seen early are not forgotten while new ones train (0: uniform over keyframes)."""
    sampling: SamplingConfig = field(default_factory=lambda: SamplingConfig(occupancy_bins=0, num_proposal=0))
    """Where samples go along each ray of a field trained with sensor depth: stratified over the whole ray plus the
    band around the depth (the occupancy test and the proposals cost the demo with depth 2.5 to 4.5 points of
    AUPRC and doubled FPR95 in single-seed runs, so they are off there)."""
    sampling_without_depth: SamplingConfig = field(default_factory=SamplingConfig)
    """Where samples go on a field built without sensor depth (``FieldConfig.without_depth``): stratified over the
    occupied blocks only, and proposals from the field's own density on rays without a triangulated target."""

    refine_poses: bool = False
    """Learn a pose correction per keyframe with the field (:mod:`opennerf_core.pose_refinement`; nerfstudio's
    SO3xR3 camera optimiser; ``replay --refine-poses``). Off: on the demo without poses (SfM poses, ATE 0.31 %) it
    lowered the poses' image error from 1.4 to 1.3 px but not the AUPRC (82.3 against 82.6) nor the held-out PSNR."""
    pose: PoseRefinementConfig = field(default_factory=PoseRefinementConfig)
    """Learning rates and start of the keyframes' pose corrections, and the held-out views' alignment."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.huber_delta) and self.huber_delta > 0):
            raise ValueError(f"huber_delta {self.huber_delta!r}: expected a finite value > 0")
        for name in ("embed_loss_weight", "distortion_loss_weight", "distortion_loss_weight_without_depth",
                     "free_space_loss_weight", "free_space_loss_weight_without_depth", "free_space_margin"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} {value!r}: expected a finite value >= 0")

    @property
    def embed_lr_scale(self) -> float:
        """Factor on the embedding groups' learning rates that makes ``embed_loss_weight`` act as on a plain
        gradient step (see there): embed_loss_weight / EMBED_LOSS_WEIGHT_TUNED."""
        return float(self.embed_loss_weight) / EMBED_LOSS_WEIGHT_TUNED


EMBED_LOSS_WEIGHT_TUNED = 0.1
"""The embedding loss weight at which ``TrainerConfig.lr_embed`` was tuned (the paper's lambda)."""


def huber(pred: Tensor, target: Tensor, delta: float) -> Tensor:
    return F.huber_loss(pred, target, delta=delta, reduction="mean")


def sampling_for(model: EmbeddingField, config: TrainerConfig) -> SamplingConfig:
    """The sampling that ``model`` trains and renders with: ``config.sampling_without_depth`` for a field built
    without sensor depth, else ``config.sampling``."""
    return config.sampling_without_depth if model.config.without_depth else config.sampling


def surface_distance(depth: Tensor, cos: Tensor) -> Tensor:
    """z-depth [N] (NaN/0 invalid) -> distance along the unit ray [N] (NaN where unknown)."""
    valid = torch.isfinite(depth) & (depth > 0)
    return torch.where(valid, depth / cos.clamp_min(1e-6), torch.full_like(depth, float("nan")))


class Trainer:
    """Owns the optimiser; ``step()`` is one optimisation step over a random batch of keyframe pixels."""

    def __init__(
        self, model: EmbeddingField, kb: KnowledgeBase, store: RayStore, config: TrainerConfig, seed: int = 0
    ) -> None:
        self.model = model
        self.kb = kb
        self.store = store
        self.config = config
        self.levels = tuple(lv for lv in model.config.levels)
        self.step_count = 0
        self.last_losses: dict[str, float] = {}
        self._generator = torch.Generator(device="cpu").manual_seed(seed)
        self._tables: dict[str, Tensor] = {}
        self._table_version: tuple | int = -1
        self._bg_center: Tensor | None = None
        self._table_rows: dict[str, int] = {}
        cfg = config
        # Grids: lazy Adam (only touched voxels); the small MLPs and heads: ordinary Adam.
        self.grid_optimizer = LazyGridAdam(
            [
                {"params": model.geometry_parameters(), "lr": cfg.lr_density},
                {"params": [g.weight for g in model.color_grids], "lr": cfg.lr_color},
                {"params": [g.weight for g in model.embed_grids], "lr": cfg.lr_embed * cfg.embed_lr_scale},
            ]
        )
        self.optimizer = torch.optim.Adam(
            [
                {"params": [model.env_color, *model.color_mlp.parameters()], "lr": cfg.lr_color * 0.1},
                {"params": [*model.env_embed.parameters(), *model.embed_heads.parameters()],
                 "lr": cfg.lr_embed * 0.1 * cfg.embed_lr_scale},
            ],
            eps=1e-15,
        )
        self.sampling = sampling_for(model, config)
        self.pose_optimizer = PoseAdam(config.pose) if config.refine_poses else None
        self._initialised = False
        self._weights_key: tuple | None = None
        self._sparse_key: tuple | None = None
        self._sparse: Tensor | None = None
        self._weights: Tensor | None = None
        # Freed blocks are reused for other places: their voxels must not keep the old momentum.
        model.blocks.on_free(self._forget_blocks)

    def _forget_blocks(self, slots: Tensor) -> None:
        for g in self.model.grids():
            for part in g.slot_chunks(slots):
                self.grid_optimizer.reset_rows(g.weight, g.slot_rows(part))

    # --- targets ---
    def _refresh_tables(self) -> None:
        version = (self.kb.table.version, self.kb.background_version)
        rows = {lv: self.kb.num_rows(lv) for lv in self.levels if lv in self.kb.config.levels}
        if version == self._table_version and rows == self._table_rows:
            return
        dim = self.model.embedding_dim
        self._tables = {
            lv: torch.from_numpy(self.kb.dense_table(lv, dim)).to(self.store.device) for lv in rows
        }
        center = self.kb.background_center()
        self._bg_center = (torch.from_numpy(center.astype(np.float32)).to(self.store.device)
                           if center is not None else None)
        self._table_version, self._table_rows = version, rows

    def targets(self, data: dict[str, Tensor], f: Tensor, v: Tensor, u: Tensor) -> dict[str, Tensor]:
        """Per-pixel embedding targets of each level: for object and part, the fused embedding of the mask of that
        level that covers the pixel, and the per-pixel background features where no mask of that level does (the
        paper's "for pixels that remain unassigned"); for background, the per-pixel features at every pixel (the
        paper's third level, a head of its own)."""
        self._refresh_tables()
        bg_grid = data["bg"]  # [F, h, w, D]
        H, W = data["rgb"].shape[1:3]
        bh, bw = bg_grid.shape[1:3]
        bg = bg_grid[f, (v * bh) // H, (u * bw) // W].float()
        if self._bg_center is not None:  # KnowledgeConfig.center_embeddings
            bg = F.normalize(bg - self._bg_center, dim=-1)
        out = {"background": bg}
        if "object" in self._tables:
            rows = data["rows_object"][f, v, u].long()
            out["object"] = torch.where((rows > 0)[:, None], self._tables["object"][rows], bg)
        if "part" in self._tables:
            rows = data["rows_part"][f, v, u].long()
            out["part"] = torch.where((rows > 0)[:, None], self._tables["part"][rows], bg)
        return {lv: t for lv, t in out.items() if lv in self.levels}

    # --- initialisation ---
    @torch.no_grad()
    def init_density_from_depth(self, positions: list[int] | None = None) -> int:
        """Mark voxels hit by back-projected depth of the keyframes at ``positions`` (default: all) as surface.
        Returns how many voxels were set."""
        data = self.store.stacked()
        grid = self.model.density_grid
        count = 0
        for i in range(len(self.store)) if positions is None else positions:
            depth = data["depth"][i]
            Hh, Ww = depth.shape
            v, u = torch.meshgrid(torch.arange(0, Hh, 2), torch.arange(0, Ww, 2), indexing="ij")
            v, u = v.reshape(-1).to(depth.device), u.reshape(-1).to(depth.device)
            o, d, cos = pixel_rays(data["K"][i], data["c2w"][i], u, v)
            t = surface_distance(depth[v, u], cos)
            ok = torch.isfinite(t)
            if not ok.any():
                continue
            count += grid.set_nearest(o[ok] + d[ok] * t[ok, None], self.config.init_density_value)
        return count

    def seed_keyframe(self, position: int) -> None:
        """A keyframe that joins after the first step: seed its depth into the density (new regions start with the
        same prior as the first ones)."""
        if self._initialised and self.config.init_density_from_depth:
            self.init_density_from_depth([position])

    def _sparse_pixels(self, data: dict[str, Tensor]) -> Tensor | None:
        """[M, 3] (keyframe, row, column) of the pixels whose depth target is sparse (weight < 1 or set by
        :meth:`RayStore.set_sparse_depth`), None when there is none."""
        key = (len(self.store), self.store.depth_version)
        if self._sparse_key != key:
            n = len(self.store)
            w = data["depth_weight"][:n]
            sparse = (w > 0) & torch.isfinite(data["depth"][:n])
            sensor = torch.tensor([kf.frame.depth is not None for kf in self.store.keyframes], device=w.device)
            sparse &= ~sensor[:, None, None]
            idx = torch.nonzero(sparse).cpu()
            self._sparse, self._sparse_key = (idx if len(idx) else None), key
        return self._sparse

    # --- which keyframes a step draws from ---
    def _keyframe_weights(self, data: dict[str, Tensor]) -> Tensor | None:
        """Per-keyframe sampling weights so that every region (a cell of ``region_size`` metres around what the
        keyframe looks at) gets the same share of rays; None when all keyframes look at one region (uniform)."""
        n = len(self.store)
        if self.config.region_size <= 0 or n < 2:
            return None
        key = (n, id(data["c2w"]))
        if self._weights_key == key:
            return self._weights
        c2w = data["c2w"][:n].cpu()
        depth = data["depth"][:n].cpu()
        med = torch.nanmedian(depth.reshape(n, -1), dim=1).values
        med = torch.where(torch.isfinite(med), med, torch.full_like(med, self.config.region_size / 2))
        look = c2w[:, :3, 3] + c2w[:, :3, 2] * med[:, None]
        cells = torch.floor(look / self.config.region_size).long()
        _, region, counts = torch.unique(cells, dim=0, return_inverse=True, return_counts=True)
        weights = None if len(counts) == 1 else (1.0 / counts[region].double())
        self._weights_key, self._weights = key, weights
        return weights

    # --- one step ---
    def step(self) -> dict[str, float]:
        """One step; not thread-safe on its own (the engine holds its lock around it)."""
        if len(self.store) == 0:
            raise RuntimeError("no keyframes to train on")
        data = self.store.stacked()
        if not self._initialised:
            if self.config.init_density_from_depth and torch.isfinite(data["depth"]).any():
                self.init_density_from_depth()
            self._initialised = True
        losses = self._step(data)
        self.step_count += 1
        self.last_losses = losses
        return losses

    @torch.no_grad()
    def bake_poses(self) -> int:
        """Fold the keyframes' learnt pose corrections into their poses (the store's ``c2w`` and each keyframe's
        ``frame.pose_c2w``) and zero them (the moments stay). Returns how many keyframes moved."""
        if self.pose_optimizer is None or len(self.store) == 0:
            return 0
        data = self.store.stacked()
        delta = data["pose"][:, 0]
        moved = torch.nonzero(delta.abs().sum(dim=1) > 0, as_tuple=True)[0].tolist()
        if not moved:
            return 0
        new = corrected(data["c2w"][moved].double(), delta[moved].double())
        for j, i in enumerate(moved):
            data["c2w"][i] = new[j].to(data["c2w"].dtype)
            kf = self.store.keyframes[i]
            self.store.keyframes[i] = Keyframe(replace(kf.frame, pose_c2w=new[j].cpu().numpy()), kf.knowledge)
        delta[moved] = 0.0
        self._weights_key = None
        return len(moved)

    def _step(self, data: dict[str, Tensor]) -> dict[str, float]:
        cfg = self.config
        n_frames, H, W = data["rgb"].shape[:3]
        B = cfg.rays_per_step
        g = self._generator
        dev = self.store.device
        weights = self._keyframe_weights(data)
        if weights is None:
            f = torch.randint(0, n_frames, (B,), generator=g).to(dev)
        else:
            f = torch.multinomial(weights, B, replacement=True, generator=g).to(dev)
        v = torch.randint(0, H, (B,), generator=g).to(dev)
        u = torch.randint(0, W, (B,), generator=g).to(dev)
        sparse = self._sparse_pixels(data)
        if sparse is not None and cfg.sparse_depth_rays > 0:
            k = int(cfg.sparse_depth_rays * B)
            pick = sparse[torch.randint(0, sparse.shape[0], (k,), generator=g)].to(dev)
            f, v, u = f.clone(), v.clone(), u.clone()
            f[:k], v[:k], u[:k] = pick[:, 0], pick[:, 1], pick[:, 2]
        c2w = data["c2w"][f]
        delta = None
        if (self.pose_optimizer is not None and self.step_count >= cfg.pose.start_step
                and (self.step_count - cfg.pose.start_step) % max(1, cfg.pose.every) == 0):
            delta = data["pose"][:, 0].detach().clone().requires_grad_(True)  # [N, 6]
            c2w = corrected(c2w, delta[f])
        origins, dirs, cos = pixel_rays(data["K"][f], c2w, u, v)
        surface_t = surface_distance(data["depth"][f, v, u], cos)
        has_depth = torch.isfinite(surface_t)
        out = render_rays(
            self.model, origins, dirs, surface_t if has_depth.any() else None, self.sampling,
            levels=self.levels, jitter=g,
        )
        rgb_gt = data["rgb"][f, v, u].float() / 255.0
        loss_rgb = F.mse_loss(out.rgb, rgb_gt)
        loss = loss_rgb
        result = {"rgb": float(loss_rgb.detach())}
        in_box = has_depth & (surface_t <= out.t_far)
        without_depth = self.model.config.without_depth
        free = cfg.free_space_loss_weight_without_depth if without_depth else cfg.free_space_loss_weight
        if in_box.any() and (cfg.depth_loss_weight > 0 or free > 0):
            w = data["depth_weight"][f, v, u][in_box]  # the targets' weights, for both losses on them
            w_sum = w.sum().clamp_min(1e-6)
            if cfg.depth_loss_weight > 0:
                loss_depth = (w * (out.depth[in_box] - surface_t[in_box]).abs()).sum() / w_sum
                loss = loss + cfg.depth_loss_weight * loss_depth
                result["depth"] = float(loss_depth.detach())
            if free > 0:
                band = self.sampling.surface_width_voxels * self.model.voxel_size
                limit = surface_t[in_box] * (1.0 - cfg.free_space_margin) - band
                loss_free = (w * free_space_loss(out.weights[in_box], out.ts[in_box], limit)).sum() / w_sum
                loss = loss + free * loss_free
                result["free_space"] = float(loss_free.detach())
        distortion = cfg.distortion_loss_weight_without_depth if without_depth else cfg.distortion_loss_weight
        if distortion > 0:
            loss_dist = distortion_loss(out.weights, out.path).mean()
            loss = loss + distortion * loss_dist
            result["distortion"] = float(loss_dist.detach())
        targets = self.targets(data, f, v, u)
        loss_embed = sum(huber(out.embeddings[lv], targets[lv], cfg.huber_delta) for lv in targets) / max(
            1, len(targets)
        )
        loss = loss + cfg.embed_loss_weight * loss_embed
        result["embed"] = float(loss_embed.detach())
        self.optimizer.zero_grad(set_to_none=True)
        self.grid_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.grid_optimizer.step()
        if delta is not None and delta.grad is not None:
            self.pose_optimizer.step(data["pose"], delta.grad)
        with torch.no_grad():
            result["psnr"] = float(-10.0 * torch.log10(loss_rgb.detach().clamp_min(1e-10)))
        result["loss"] = float(loss.detach())
        return result
