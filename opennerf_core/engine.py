"""The engine: one pipeline from posed frames to answers, fed by any frame source (bag replay, the live node).

    engine = Engine(EngineConfig())
    engine.set_labels(labels)            # annotation labels, for the simulated backend
    for frame in frames: engine.add_keyframe(frame)
    engine.train(steps=600)
    result = engine.query("mug")         # segmented surface points, box, level used

Thread model (the node): ``add_keyframe`` and ``train_step`` take the engine lock; ``snapshot()`` copies what a query
needs under the lock (milliseconds), and queries then run on the snapshot without it, so a query never pauses
training for longer than its copy.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager

import numpy as np
import torch

from opennerf_core.answering import QueryResult, Snapshot, SplatCache, answer_query, auto_levels
from opennerf_core.backends.base import Backend2D, make_backend
from opennerf_core.engine_checkpoint import CHECKPOINT_VERSION as CHECKPOINT_VERSION  # imported from here too
from opennerf_core.engine_checkpoint import engine_state, load_engine, save_engine
from opennerf_core.engine_config import EngineConfig as EngineConfig
from opennerf_core.engine_config import dataclass_from_dict as dataclass_from_dict
from opennerf_core.engine_config import resolve_device
from opennerf_core.engine_geometry import plane_features, triangulate_keyframes
from opennerf_core.field import EmbeddingField
from opennerf_core.geometry import backproject_depth, image_rays
from opennerf_core.imaging import resize_frame as resize_frame  # moved there; evaluation and tests import it here
from opennerf_core.knowledge import KeyframeKnowledge, KnowledgeBase, prepare_keyframe
from opennerf_core.query import choose_level
from opennerf_core.ray_store import Keyframe, RayStore
from opennerf_core.rendered_cloud import RenderedCloud, neighbour_views, render_surface, seen_through
from opennerf_core.rendering import estimate_surface, render_rays
from opennerf_core.scene_map import SceneMap, first_bound
from opennerf_core.sfm.bounding_planes import rays_to_planes
from opennerf_core.snapshots import FeatureBuffers, take_snapshot
from opennerf_core.surface import SurfaceCloud
from opennerf_core.text_embeddings import TextEmbeddings
from opennerf_core.training import Trainer, sampling_for
from opennerf_core.types import Frame, SceneLabels

log = logging.getLogger("opennerf_core.engine")


class Engine:
    def __init__(self, config: EngineConfig | None = None, backend: Backend2D | None = None) -> None:
        self.config = config or EngineConfig()
        self.device = resolve_device(self.config.device)
        self._backend = backend
        self.labels = SceneLabels()
        self.kb = KnowledgeBase(self.config.knowledge)
        self.store = RayStore(tuple(self.config.field.levels), self.device)
        self.map = SceneMap(self.config.map)
        self.cloud: SurfaceCloud = self.map.cloud
        self._model: EmbeddingField | None = None
        self.trainer: Trainer | None = None
        self.lock = threading.RLock()
        """Guards the field, the training set and the cloud. Take it with :meth:`locked` (ahead of training)."""
        self._waiting = 0  # threads other than training waiting for the lock
        self._waiting_guard = threading.Lock()
        self.texts = TextEmbeddings(lambda: self.backend.text_encoder)
        self._snapshot: Snapshot | None = None
        self._feature_buffers = FeatureBuffers()
        self._triangulated: set[int] = set()  # frame indices of keyframes that got sparse depth
        self._deferred: set[int] = set()  # frame indices of keyframes without depth whose blocks wait for it
        self.triangulated_points = 0
        self.bounding_planes: torch.Tensor | None = None  # [P, 4], engine_geometry.update_bounding_planes
        self.plane_extents: torch.Tensor | None = None  # [P, K, 3], sfm.bounding_planes.plane_extents
        self.planes_version = 0
        self._plane_features: torch.Tensor | None = None  # [P, C], engine_geometry.plane_features
        self._plane_features_key: tuple | None = None
        self._splats = SplatCache()
        self._latest_view: tuple | None = None
        self.rendered = RenderedCloud(self.config.rendered_cloud_after_steps, self.config.rendered_cloud_refresh_steps)
        """When keyframes without sensor depth join the surface cloud with rendered depth (and are rendered again)."""
        self.frames_added = 0
        self.extra_views: list[dict] = []
        """Views saved with the checkpoint (key "views") when not empty, e.g. replay's held-out views: dicts of
        index, K, c2w, width, height and rgb ([H, W, 3] uint8), so `opennerf query` renders the same views."""

    # --- 2D knowledge ---
    @property
    def backend(self) -> Backend2D:
        if self._backend is None:
            options = dict(self.config.backend_options)
            if self.config.backend == "simulated":
                options.setdefault("seed", self.config.seed)
            self._backend = make_backend(self.config.backend, **options)
            self._backend.set_labels(self.labels)
            if self.config.tracker_rendered_depth and hasattr(self._backend.tracker, "set_depth_provider"):
                self._backend.tracker.set_depth_provider(self._rendered_depth)
        return self._backend

    def _rendered_depth(self, frame: Frame) -> np.ndarray | None:
        """Depth of a frame without sensor depth, rendered from the field once it has trained a while (for trackers
        that warp masks between views); None before that."""
        if self.model is None or self.step_count < self.config.rendered_cloud_after_steps:
            return None
        return self.render_view(frame.K, frame.pose_c2w, frame.width, frame.height, planes=False)["depth"]

    def set_labels(self, labels: SceneLabels) -> None:
        self.labels.merge(labels)
        if self._backend is not None:
            self._backend.set_labels(self.labels)

    @property
    def model(self) -> EmbeddingField | None:
        return self._model

    @model.setter
    def model(self, field: EmbeddingField | None) -> None:
        self._model = field
        self.map.field = field

    def add_keyframe(self, frame: Frame) -> KeyframeKnowledge:
        """Run the 2D stage on a keyframe and add it to the training set (and its depth to the surface cloud)."""
        frame, knowledge = prepare_keyframe(frame, self.backend, self.kb, self.config.knowledge_max_width,
                                            self.config.train_max_width)
        with self.locked():
            self.store.add(Keyframe(frame, knowledge))
            # Without depth, the keyframe's blocks wait for its triangulated and stereo targets (a frustum would
            # allocate all the empty space it looks through); one that gets none then allocates its frustum.
            defer = frame.depth is None and self.config.triangulate and self.model is not None
            self.map.observe(frame, frame.depth, self.config.cloud_stride, defer_frustum=defer)
            if defer:
                self._deferred.add(frame.index)
            if self.trainer is not None:
                self.trainer.seed_keyframe(len(self.store) - 1)
            if frame.depth is None:
                self.rendered.join(frame.index, self.step_count)
            self._latest_view = (frame.K, frame.pose_c2w, frame.width, frame.height, frame.rgb)
            self.frames_added += 1
        return knowledge

    def remove_keyframe(self, position: int) -> None:
        with self.locked():
            index = self.store.remove(position).frame.index
            self._deferred.discard(index)
            self.rendered.forget(index)

    def cloud_voxel(self) -> float:
        return self.map.voxel

    # --- the field ---
    def scene_box(self) -> np.ndarray:
        if self.config.scene_box is not None:
            return np.asarray(self.config.scene_box, dtype=np.float32).reshape(2, 3)
        depth_slots = self.store.stacked()["depth"].cpu().numpy() if len(self.store) else None
        return first_bound([kf.frame for kf in self.store.keyframes], depth_slots,
                           self.config.map.max_depth or self.config.map.max_depth_limit, self.config.focus_radius)

    def ensure_field(self) -> EmbeddingField:
        with self.locked():
            if self.model is None:
                if len(self.store) == 0:
                    raise RuntimeError("the field is built from keyframes: add at least one first")
                box = self.scene_box()
                field_config = self.config.field
                if not any(kf.frame.depth is not None for kf in self.store.keyframes):
                    # No depth camera: nothing seeds the fine density, coarse levels let surfaces form.
                    field_config = dataclasses.replace(
                        field_config, density_coarse_factors=field_config.density_coarse_factors_without_depth,
                        without_depth=True)
                with torch.random.fork_rng(devices=[]):  # the same seed gives the same field
                    torch.manual_seed(self.config.seed)
                    model = field_config.setup(box, self.backend.embedding_dim)
                    self.model = model
                    self.map.attach(model, box, np.stack([kf.frame.pose_c2w for kf in self.store.keyframes]),
                                    [kf.frame.depth for kf in self.store.keyframes if kf.frame.depth is not None])
                    # The keyframes so far grow the map beyond the first bound (their depth is in the cloud already).
                    for i, kf in enumerate(self.store.keyframes):
                        sparse, dense = self._target_points(i)
                        self.map.observe(kf.frame, kf.frame.depth, self.config.cloud_stride, add_to_cloud=False,
                                         sparse_points=sparse, dense_points=dense)
                    self.model = model.to(self.device)
                self.trainer = Trainer(self.model, self.kb, self.store, self.config.trainer, seed=self.config.seed)
            return self.model

    def _target_points(self, position: int, measured: bool = False) -> tuple[np.ndarray | None, np.ndarray | None]:
        """World points of a keyframe's depth targets without sensor depth: (triangulated, dense: stereo and, unless
        ``measured``, the bounding planes' depth), each None when it has none (both for a keyframe with sensor depth,
        whose blocks come from that depth)."""
        kf = self.store.keyframes[position]
        if kf.frame.depth is not None:
            return None, None
        data = self.store.stacked()
        d = self.store.measured_depth(position) if measured else data["depth"][position].cpu().numpy()
        dense = data["depth_dense"][position].cpu().numpy()
        parts = [np.where(part & np.isfinite(d), d, 0.0) for part in (~dense, dense)]
        pts = [backproject_depth(p, kf.frame.K, kf.frame.pose_c2w, stride=1)[0] if p.any() else None for p in parts]
        return pts[0], pts[1]

    @contextmanager
    def locked(self):
        """The engine lock, served before the training loop's next step.

        A training loop releases the lock after a step and takes it again at once; a plain lock is not fair, so a
        keyframe or a snapshot waiting for it could wait many steps (measured: a 0.3 s keyframe took 12 s while
        training ran). :meth:`train_step` lets every waiter in first.
        """
        with self._waiting_guard:
            self._waiting += 1
        try:
            self.lock.acquire()
        finally:
            with self._waiting_guard:
                self._waiting -= 1
        try:
            yield
        finally:
            self.lock.release()

    def train_step(self) -> dict[str, float]:
        """One optimisation step; every ``snapshot_every`` steps the training thread also refreshes the query
        snapshot and prepares it (:meth:`Snapshot.prepare`), so queries find a recent one without waiting."""
        self.ensure_field()
        deadline = time.monotonic() + 1.0
        while self._waiting and time.monotonic() < deadline:  # others first (see locked)
            time.sleep(0.0005)
        snap = None
        with self.lock:
            losses = self.trainer.step()
            self.rendered.step(self.trainer.step_count, self._render_surface, self.map.add_surface,
                               self.map.cloud.remove)
            if self.config.snapshot_every > 0 and self.trainer.step_count % self.config.snapshot_every == 0:
                snap = self._take_snapshot()
        if snap is not None:  # outside the lock: what the first queries on it would compute
            snap.prepare(self.text_embedding, auto_levels(self.config.field.levels), self.cloud_voxel(), self._splats)
        return losses

    def _render_surface(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The rendered surface of the stored keyframe of frame ``index`` (:func:`render_surface`), None when it is
        no longer stored."""
        position = next((i for i, kf in enumerate(self.store.keyframes) if kf.frame.index == index), None)
        if position is None:
            return None
        frame = self.store.keyframes[position].frame
        model = self.ensure_field()
        r = render_surface(model, frame, self.config.cloud_stride, self.config.rendered_cloud_samples,
                           sampling_for(model, self.config.trainer).occupancy_bins, self.device)
        frames = [kf.frame for kf in self.store.keyframes]
        keep = ~seen_through(r.points, neighbour_views(frames, self.store.stacked()["depth"], position,
                                                       self.rendered.views))
        self.rendered.views[index] = r.view
        return r.points[keep], r.colors[keep], r.origin

    def triangulate_keyframes(self, progress: bool = False, window: int | None = None) -> int:
        """Sparse geometry for keyframes without sensor depth that have none yet, over the latest ``window`` of them
        (default ``triangulate_window``; 0: all): returns how many keyframes got depth targets. The matching and
        triangulation run without the engine lock; their results are applied under it."""
        return triangulate_keyframes(self, progress, window)

    def _allocate_deferred_frusta(self, indices: list[int], positions: dict[int, int] | None = None) -> None:
        """Keyframes (frame ``indices``; ``positions``: frame index -> store position, if known) whose blocks waited
        for depth targets that did not come: their frusta."""
        if positions is None:
            positions = {kf.frame.index: i for i, kf in enumerate(self.store.keyframes)}
        for index in indices:
            if index in self._deferred and index in positions:
                self._deferred.discard(index)
                self.map.observe(self.store.keyframes[positions[index]].frame, None)

    def finish_cloud(self) -> None:
        """Render every keyframe still waiting for rendered depth into the surface cloud, as its last render (end
        of an offline replay)."""
        with self.lock:
            if len(self.rendered):
                self.ensure_field()
                self.rendered.finish(self._render_surface, self.map.add_surface, self.map.cloud.remove)

    @property
    def step_count(self) -> int:
        return 0 if self.trainer is None else self.trainer.step_count

    def train(
        self,
        steps: int,
        progress: bool = False,
        time_budget_s: float | None = None,
        callback: Callable[[int, dict[str, float]], None] | None = None,
    ) -> dict[str, float]:
        """Run ``steps`` optimisation steps (or until ``time_budget_s``), with a progress bar if asked."""
        self.ensure_field()
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=steps, desc="training", unit="step", dynamic_ncols=True)
        start = time.monotonic()
        losses: dict[str, float] = {}
        try:
            for i in range(steps):
                losses = self.train_step()
                if bar is not None:
                    bar.update(1)
                    if i % 10 == 0:
                        bar.set_postfix(psnr=f"{losses['psnr']:.1f}", embed=f"{losses['embed']:.2e}")
                if callback is not None:
                    callback(self.step_count, losses)
                if time_budget_s is not None and time.monotonic() - start > time_budget_s:
                    break
        finally:
            if bar is not None:
                bar.close()
            with self.locked():  # learnt pose corrections (TrainerConfig.refine_poses) become the keyframes' poses
                self.trainer.bake_poses()
        return losses

    # --- text (opennerf_core.text_embeddings) ---
    def text_embedding(self, text: str) -> np.ndarray:
        """[D] float32 embedding of ``text`` from the text encoder, through the engine's bounded LRU
        (:class:`~opennerf_core.text_embeddings.TextEmbeddings`, shared by parallel queries)."""
        return self.texts.embed(text)

    # --- rendering whole views (offline evaluation; on a CPU this is seconds per view) ---
    @torch.no_grad()
    def render_view(self, K: np.ndarray, c2w: np.ndarray, width: int, height: int,
                    planes: bool = True) -> dict[str, np.ndarray]:
        """Volume-render a view: rgb [H,W,3] uint8, depth [H,W] (z), opacity [H,W], features [H,W,C] and the
        rays' directions [H*W, 3]; with bounding planes (and ``planes``) also "plane" [H,W] (the plane each ray heads
        for within what was seen of it, -1 for none) and "plane_features" ([P, C],
        :func:`~opennerf_core.engine_geometry.plane_features`; rendered again after each training step)."""
        o, d, cos = image_rays(K, c2w, width, height)
        outs = {"rgb": [], "depth": [], "opacity": [], "features": []}
        beyond = {}
        with self.locked():
            features = plane_features(self) if planes else None
            if features is not None:
                index = rays_to_planes(o.to(torch.float64), d.to(torch.float64), self.bounding_planes.double(),
                                       self.plane_extents)[1]
                seen = features.abs().sum(dim=1) > 0  # a plane none of whose pixels was rendered is unknown
                index = torch.where(seen[index.clamp_min(0)] & (index >= 0), index, torch.full_like(index, -1))
                beyond = {"plane": index.numpy().reshape(height, width), "plane_features": features.numpy()}
            for sl, r in self.render_rays_in_chunks(o, d):
                outs["rgb"].append(r.rgb.cpu())
                outs["depth"].append((r.depth * cos[sl].to(self.device)).cpu())
                outs["opacity"].append(r.opacity.cpu())
                outs["features"].append(r.features.cpu())
        rgb = (torch.cat(outs["rgb"]).clamp(0, 1) * 255).round().to(torch.uint8).numpy().reshape(height, width, 3)
        return {
            "rgb": rgb,
            "depth": torch.cat(outs["depth"]).numpy().reshape(height, width),
            "opacity": torch.cat(outs["opacity"]).numpy().reshape(height, width),
            "features": torch.cat(outs["features"]).numpy().reshape(height, width, -1),
            "directions": d.numpy(),
            **beyond,
        }

    def render_rays_in_chunks(self, o: torch.Tensor, d: torch.Tensor):
        """Volume-render rays (origins, unit directions [N, 3]) in ``eval_chunk`` pieces, as held-out views are:
        yields (slice, :class:`~opennerf_core.rendering.RenderOutputs`). Call under the engine lock."""
        model = self.ensure_field()
        sampling = sampling_for(model, self.config.trainer)
        for s in range(0, o.shape[0], self.config.eval_chunk):
            sl = slice(s, s + self.config.eval_chunk)
            oc, dc = o[sl].to(self.device), d[sl].to(self.device)
            # Two passes, as without sensor depth: find the surface from density, then sample around it.
            surface = estimate_surface(model, oc, dc, self.config.eval_coarse_samples,
                                       occupancy_bins=sampling.occupancy_bins)
            yield sl, render_rays(model, oc, dc, surface, sampling, jitter=False)

    def heads(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        model = self.ensure_field()
        return {
            lv: (h.weight.detach().cpu().numpy().copy(), h.bias.detach().cpu().numpy().copy())
            for lv, h in model.embed_heads.items()
        }

    def view_relevancy(self, rendered: dict[str, np.ndarray], text: str, level: str) -> np.ndarray:
        """Relevancy image [H, W] of a rendered view at one level: the paper's dot product of the volume-rendered
        embedding, sum_i w_i (A f_i + b), with the text embedding.

        What a ray does not hit (1 - opacity) takes the embedding of the bounding plane it heads for (the floor
        beyond the map's depth range, :func:`~opennerf_core.engine_geometry.plane_features`) and adds nothing
        where it heads for none: the environment map that colours such rays is indexed by direction only, so for a
        camera that moves through a building it mixes whatever lay in that direction from anywhere (measured on the
        explore scene with depth: counting it put the hottest false positives of most queries on holes in the far
        wall, and dropping it raised the first table's pooled AUPRC from 35 to 71)."""
        model = self.ensure_field()
        t = self.text_embedding(text)
        head = model.embed_heads[level]
        with torch.no_grad():
            A, b = head.weight.detach().cpu().numpy(), head.bias.detach().cpu().numpy()
        rel = rendered["features"] @ (A.T @ t) + rendered["opacity"] * float(b @ t)
        planes = rendered.get("plane_features")
        if planes is not None:
            index = rendered["plane"]
            beyond = np.where(index >= 0, (planes @ (A.T @ t) + float(b @ t))[np.maximum(index, 0)], 0.0)
            rel = rel + (1.0 - rendered["opacity"]) * beyond
        return rel

    def view_relevancy_auto(self, rendered: dict[str, np.ndarray], text: str) -> tuple[np.ndarray, str]:
        """The relevancy image at the level :func:`~opennerf_core.query.choose_level` picks among the field's object,
        part and background levels (N = ``part_min_pixels`` pixels of this view), and that level."""
        levels = auto_levels(self.config.field.levels)
        rels = {lv: self.view_relevancy(rendered, text, lv) for lv in levels}
        level = choose_level(rels, self.config.query.part_min_pixels)
        return rels[level], level

    # --- queries on a snapshot (fast: no volume rendering) ---
    def snapshot(self, max_age_steps: int = 0) -> Snapshot:
        """A consistent copy of what queries need.

        Reused while training has advanced at most ``max_age_steps``; while a training step holds the lock, the
        previous snapshot is returned instead of waiting for the step (a query never waits for training).
        """
        snap = self._snapshot
        if snap is not None and self.step_count - snap.step <= max_age_steps:
            return snap
        if snap is not None:
            if not self.lock.acquire(blocking=False):
                return snap
            try:
                return self._take_snapshot()
            finally:
                self.lock.release()
        with self.locked():
            return self._take_snapshot()

    def _take_snapshot(self) -> Snapshot:
        snap = take_snapshot(self.ensure_field(), self.cloud, self.kb, self.heads(), self._latest_view, self.step_count,
                             self._feature_buffers)
        self._snapshot = snap
        return snap

    def query(
        self,
        text: str,
        level: str = "auto",
        threshold: float = 0.0,
        negatives: list[str] | None = None,
        max_points: int = 0,
        view: tuple[np.ndarray, np.ndarray, int, int] | None = None,
        render_image: bool = True,
        snapshot: Snapshot | None = None,
    ) -> QueryResult:
        """Segment the surface points relevant to ``text`` into one answer (found or not, with candidates); with
        ``render_image`` also a relevancy image of ``view`` (K, c2w, width, height; default: the latest keyframe's)
        made by splatting the points (no volume rendering). ``level``: "auto" (the paper's choice among the field's
        object, part and background levels, :func:`~opennerf_core.query.choose_level`) or one of the field's levels.
        See :func:`opennerf_core.answering.answer_query`."""
        text = (text or "").strip()
        if not text:
            raise ValueError("query text is empty: expected a phrase such as 'mug'")
        if len(text) > 500:
            raise ValueError(f"query text is {len(text)} characters long: expected at most 500")
        levels = tuple(self.config.field.levels)
        if level not in ("auto", *levels):
            raise ValueError(f"query level {level!r}: expected one of auto, {', '.join(levels)}")
        snap = snapshot or self.snapshot()
        return answer_query(snap, text, self.text_embedding, self.texts.vocabulary, self.config.query, levels,
                            self.cloud_voxel(), self._splats, level=level, threshold=threshold, negatives=negatives,
                            max_points=max_points, view=view, render_image=render_image)

    # --- checkpoints (opennerf_core.engine_checkpoint) ---
    def state_dict(self) -> dict:
        return engine_state(self)

    def save_checkpoint(self, path: str) -> None:
        """Write the field, the fused table and the surface cloud as one safetensors file (arrays as tensors, the
        rest as JSON in its header; :mod:`opennerf_core.checkpoint`), atomically: temp file, fsync, rename, fsync of
        the directory. A writer killed at any moment leaves the previous file at ``path`` intact."""
        save_engine(self, path)

    @classmethod
    def load_checkpoint(
        cls, path: str, config_overrides: dict | None = None, backend: Backend2D | None = None
    ) -> Engine:
        """Rebuild an engine that answers queries at once (training can continue with new keyframes).

        Nothing in the file is executed: it is read as safetensors and validated (every key, shape and dtype against
        the config it carries) before anything is built. Raises
        :class:`~opennerf_core.checkpoint.CheckpointError` (a ValueError naming the file and the key; a missing file
        is a ``CheckpointNotFoundError``, also a FileNotFoundError; an old ``.pt`` a ``LegacyCheckpointError`` that
        says how to regenerate it).
        """
        return load_engine(cls, path, config_overrides, backend)
