"""Sparse geometry for an engine's keyframes without sensor depth: SIFT matches triangulated with their known poses
(pycolmap), stereo depth between them, applied to the keyframe store, the map and the density grid
(:meth:`Engine.triangulate_keyframes`). The matching and triangulation run without the engine lock; their results
are applied under it."""

from __future__ import annotations

import logging

import numpy as np
import torch

from opennerf_core.geometry import backproject_depth, pixel_rays

log = logging.getLogger("opennerf_core.engine")


def triangulate_keyframes(engine, progress: bool = False, window: int | None = None) -> int:
    """See :meth:`opennerf_core.engine.Engine.triangulate_keyframes`."""
    if not engine.config.triangulate:
        return 0
    with engine.locked():
        todo = [kf for kf in engine.store.keyframes if kf.frame.depth is None]
        window = engine.config.triangulate_window if window is None else window
        todo = todo[-window:] if window > 0 else todo
        if not any(kf.frame.index not in engine._triangulated for kf in todo) or len(todo) < 3:
            return 0
        images = [kf.frame.rgb.copy() for kf in todo]
        Ks = np.stack([np.asarray(kf.frame.K, np.float64) for kf in todo])
        poses = np.stack([np.asarray(kf.frame.pose_c2w, np.float64) for kf in todo])
        indices = [kf.frame.index for kf in todo]
    from opennerf_core.sfm import SfmOptions, sparse_depth_maps, triangulate_with_poses, with_stereo_depth
    from opennerf_core.sfm.errors import SfmError

    try:
        options = SfmOptions(sfm_min_size=engine.config.triangulate_min_size,
                             num_threads=engine.config.triangulate_threads)
        tri = triangulate_with_poses(images, Ks, poses, options, progress=progress)
    except SfmError as exc:
        log.warning("triangulation of %d keyframes without depth failed: %s", len(todo), exc)
        with engine.locked():
            engine._allocate_deferred_frusta(indices)
        return 0
    sparse = sparse_depth_maps(tri, Ks, poses, [(im.shape[1], im.shape[0]) for im in images])
    maps = with_stereo_depth(sparse, images, Ks, poses) if engine.config.stereo_depth else sparse
    dense = [np.isfinite(d) & ~np.isfinite(s) for (d, _), (s, _) in zip(maps, sparse)]
    done = 0
    with engine.locked():
        positions = {kf.frame.index: i for i, kf in enumerate(engine.store.keyframes)}
        for index, (depth, weight), stereo in zip(indices, maps, dense):
            pos = positions.get(index)
            if pos is None or not np.isfinite(depth).any():
                continue
            engine.store.set_sparse_depth(pos, depth, weight, dense=stereo)
            engine._triangulated.add(index)
            if index in engine._deferred:
                engine._deferred.discard(index)
                engine.map.allocate_sparse(*engine._target_points(pos),
                                         origin=engine.store.keyframes[pos].frame.pose_c2w[:3, 3])
            done += 1
        engine._allocate_deferred_frusta(indices, positions)  # those triangulation found no depth for
        if len(tri.points):
            colors = tri.colors if tri.colors is not None else np.full((len(tri), 3), 128, np.uint8)
            engine.map.add_surface(tri.points, colors, sparse=True)
            if engine.trainer is not None and engine.trainer._initialised:
                engine.model.density_grid.set_nearest(
                    torch.as_tensor(tri.points, dtype=torch.float32, device=engine.device),
                    engine.config.trainer.init_density_value)
    engine.triangulated_points = len(tri.points)
    if done:
        update_bounding_planes(engine)
    return done


def update_bounding_planes(engine, per_keyframe: int = 2000) -> int:
    """Fit the bounding planes (:func:`opennerf_core.sfm.bounding_planes.fit_bounding_planes`) to the measured
    depth targets of every keyframe without sensor depth (at most ``per_keyframe`` points of each), keep them as
    ``engine.bounding_planes`` (with how far each was seen, ``engine.plane_extents``) and give the pixels of the
    masks that lie on one the plane's depth (:func:`~opennerf_core.sfm.bounding_planes.plane_depth_targets`), with
    the map's blocks around them. The fits run without the engine lock. Returns how many planes there are."""
    from opennerf_core.sfm.bounding_planes import (
        fit_bounding_planes,
        masks_on_planes,
        plane_depth_targets,
        plane_extents,
        plane_seen_points,
    )

    cfg = engine.config
    rng = np.random.default_rng(cfg.seed)
    with engine.locked():
        if cfg.plane_target_weight <= 0:
            return 0
        chunks, centres, views = [], [], []
        for pos, kf in enumerate(engine.store.keyframes):
            if kf.frame.depth is not None:
                continue
            centres.append(np.asarray(kf.frame.pose_c2w, np.float64)[:3, 3])
            got = [p for p in engine._target_points(pos, measured=True) if p is not None and len(p)]
            if got:
                pts = np.concatenate(got)
                chunks.append(pts[rng.choice(len(pts), per_keyframe, replace=False)] if len(pts) > per_keyframe
                              else pts)
            rows = kf.knowledge.rows.get("object")
            if rows is not None:
                views.append((kf.frame.index, engine.store.measured_depth(pos), rows, kf.frame.K, kf.frame.pose_c2w))
    if not chunks:
        return 0
    points = np.concatenate(chunks)
    planes = fit_bounding_planes(points, np.stack(centres), seed=cfg.seed)
    # As far as sensor depth would reach: twice the median measured target depth (the map's max_depth when set).
    limit = cfg.map.auto_max_depth(np.concatenate([d.reshape(-1) for _, d, *_ in views]) if views else np.zeros(0))
    # Which masks of each keyframe lie on a plane: judged once, used for the extents and the plane depth.
    on = {index: masks_on_planes(depth, rows, K, c2w, planes) for index, depth, rows, K, c2w in views}
    # How far each plane was seen: its targets and, twice as far as they reach, the rays of the masks on it.
    seen = [plane_seen_points(depth, rows, K, c2w, planes, 2.0 * limit, masks=on[index])
            for index, depth, rows, K, c2w in views]
    extents = plane_extents(np.concatenate([points, *seen]), planes, np.stack(centres), seed=cfg.seed)
    # Every keyframe gets its plane depth anew (none where the planes are gone: the old is cleared).
    plane_depths = {index: plane_depth_targets(depth, rows, K, c2w, planes, limit, masks=on[index])
                    for index, depth, rows, K, c2w in views}
    filled = 0
    with engine.locked():
        engine.bounding_planes = torch.as_tensor(planes, dtype=torch.float32)
        engine.plane_extents = torch.as_tensor(extents, dtype=torch.float32)
        engine.planes_version += 1
        positions = {kf.frame.index: i for i, kf in enumerate(engine.store.keyframes)}
        for index, depth in plane_depths.items():
            pos = positions.get(index)
            if pos is None:
                continue
            filled += engine.store.set_plane_depth(pos, depth, cfg.plane_target_weight)
            if engine.model is not None and np.isfinite(depth).any():
                kf = engine.store.keyframes[pos]
                pts = backproject_depth(np.nan_to_num(depth, nan=0.0), kf.frame.K, kf.frame.pose_c2w, stride=2)[0]
                engine.map.allocate_sparse(None, pts, origin=kf.frame.pose_c2w[:3, 3])
    if len(planes):
        log.info("%d bounding planes (n . x + d = 0, cameras on the positive side): %s; %d pixels of %d keyframes "
                 "take a plane's depth (within %.1f m)", len(planes),
                 "; ".join(" ".join(f"{v:+.3f}" for v in plane) for plane in planes), filled, len(plane_depths), limit)
    return len(planes)


@torch.no_grad()
def plane_features(engine, samples: int = 4096) -> torch.Tensor | None:
    """``[P, C]`` the field's embedding features of each bounding plane where it formed: over (up to ``samples``)
    pixels that take a plane's depth, the rendered features divided by the rendered opacity (what a ray that the
    plane stopped entirely would give; a zero row for a plane without such pixels). None without planes. The heads
    turn a row into each level's embedding as they do a rendered pixel's (:meth:`Engine.view_relevancy`).

    Why: the map's blocks reach as far as depth targets do (twice the median depth), so the far part of a floor
    has no field; a ray towards it ended in nothing and its relevancy was 0, tied with the empty sky, and "the
    floor" could not reach 95 % recall without every sky pixel (demo without depth: FPR95 41-77 for the floor's
    paraphrases; with depth too). A bounding plane is what a ray heading for it meets once it has passed the field
    (within what was seen of it, :func:`~opennerf_core.sfm.bounding_planes.plane_extents`), so the rest of such a
    ray (1 - opacity) takes the plane's embedding. The field's own, not the 2D stage's targets: the rendered
    embeddings are shorter than their unit targets, and the targets' unit mean gave the far floor more relevancy
    for "book" than the book's own fainter pixels (demo without depth, seeds 0 / 1: "book" FPR95 0.1 -> 42 / 48).

    Cached on the engine and recomputed when the planes, the field (a training step) or the depth targets change;
    an engine without keyframes (loaded from a checkpoint) keeps what it has. Call under the engine lock."""
    planes = engine.bounding_planes
    if planes is None or len(planes) == 0:
        return None
    if len(engine.store) == 0:
        return engine._plane_features
    key = (engine.planes_version, engine.step_count, engine.store.depth_version, len(engine.store))
    if key == engine._plane_features_key:
        return engine._plane_features
    data = engine.store.stacked()
    f, v, u = torch.nonzero(data["depth_plane"], as_tuple=True)
    if len(f) > samples:  # evenly spread over all the plane's pixels, the same ones for the same targets
        pick = torch.linspace(0, len(f) - 1, samples).round().long().to(f.device)
        f, v, u = f[pick], v[pick], u[pick]
    o, d, cos = pixel_rays(data["K"][f], data["c2w"][f], u, v)
    x = o + d * (data["depth"][f, v, u] / cos)[:, None]
    P = planes.to(x.device, x.dtype)
    which = (x @ P[:, :3].T + P[:, 3]).abs().argmin(dim=1).cpu() if len(f) else torch.zeros(0, dtype=torch.int64)
    channels = engine.ensure_field().config.embed_channels
    sums, opacity = torch.zeros(len(P), channels), torch.zeros(len(P))
    for sl, r in engine.render_rays_in_chunks(o.to(torch.float32), d.to(torch.float32)):
        sums.index_add_(0, which[sl], r.features.cpu().to(torch.float32))
        opacity.index_add_(0, which[sl], r.opacity.cpu().to(torch.float32))
    engine._plane_features = torch.where(opacity[:, None] > 1e-6, sums / opacity.clamp_min(1e-6)[:, None],
                                         torch.zeros_like(sums))
    engine._plane_features_key = key
    return engine._plane_features
