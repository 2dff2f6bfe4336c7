"""The map: which regions of space the field covers and the surface cloud that queries read, grown as the cameras
observe new places and bounded in memory.

Design (docs/ARCHITECTURE.md, "The map"): the field's grids are block-sparse (:mod:`opennerf_core.blocks`). Blocks
are allocated where a keyframe gives surface evidence - sensor depth, triangulated or rendered depth - in a band
around the surface; a keyframe without any depth allocates the blocks of its view frustum up to ``frustum_range``
(the space it saw, which training then carves), unless triangulation will give it depth targets: then it waits for
them (``observe(defer_frustum=True)``, :meth:`SceneMap.allocate_sparse`). The first keyframes' bound is allocated
whole, as the dense grid of earlier versions was. Every observation stamps its blocks; when the map's memory passes
``max_map_memory_mb`` the least recently observed blocks are freed (their fused objects stay in the knowledge
table) and the surface points in them are dropped, with a log line.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from opennerf_core.blocks import unique_in_order
from opennerf_core.field import EmbeddingField
from opennerf_core.geometry import backproject_depth, optical_axes_focus, scene_box_from_points
from opennerf_core.surface import SurfaceCloud
from opennerf_core.types import Frame

log = logging.getLogger("opennerf_core.map")


def first_bound(frames: list[Frame], depth_targets: np.ndarray | None, max_depth: float,
                focus_radius: float) -> np.ndarray:
    """[2, 3] bound of the first keyframes ``frames``: their surface points within ``max_depth`` (sensor depth,
    else the triangulated and stereo targets ``depth_targets`` [N, H, W], NaN where none), around the point their
    optical axes meet (``focus_radius`` times the cameras' median distance to it, 0: all points) when they look at
    one; without any depth, the cameras and what lies 1 m in front of them."""
    pts = []
    for i, f in enumerate(frames):
        if f.depth is not None:
            d = np.where(f.depth < max_depth, f.depth, 0.0)
            pts.append(backproject_depth(d, f.K, f.pose_c2w, stride=4)[0])
        elif depth_targets is not None and np.isfinite(depth_targets[i]).any():
            d = np.nan_to_num(np.where(depth_targets[i] < max_depth, depth_targets[i], 0.0), nan=0.0)
            pts.append(backproject_depth(d, f.K, f.pose_c2w, stride=1)[0])
    poses = np.stack([f.pose_c2w for f in frames])
    if pts and sum(len(p) for p in pts) >= 4:
        pts = np.concatenate(pts)
        focus = optical_axes_focus(poses)
        if focus is not None and focus_radius > 0:
            # Cameras that look at a common point: bound what lies around it, not the far floor and walls.
            radius = focus_radius * float(np.median(np.linalg.norm(poses[:, :3, 3] - focus, axis=1)))
            near = pts[np.linalg.norm(pts - focus, axis=1) <= radius]
            if len(near) >= 0.05 * len(pts):
                pts = near
        return scene_box_from_points(pts, margin=0.05)
    # No depth: bound the cameras and what lies in front of them (they look into the scene).
    centres = poses[:, :3, 3]
    ahead = centres + poses[:, :3, 2]
    return scene_box_from_points(np.concatenate([centres, ahead]), margin=0.1, trim=0.0)


@dataclass
class MapConfig:
    """How the map grows and what bounds it."""

    max_map_memory_mb: float = 3072.0
    """Cap on the map's memory: the field's blocks (voxels of every layer with the optimiser's state) and the
    surface cloud (``cloud_share`` of it); at the cap the least recently observed blocks are dropped with their
    surface points. 0: no cap."""
    cloud_share: float = 0.15
    """The surface cloud's share of ``max_map_memory_mb``, counted at :meth:`SceneMap.point_bytes` per point (the
    cloud and the two query snapshots of it, with their features, that exist while one is replaced); the blocks
    get the rest. A surface seen once fills well under it; a cloud that thickens (a drifting pose, depth noise) is
    kept to it: its least recently observed points are dropped. 0: the cloud is not bounded and the blocks get the
    whole cap."""
    max_depth: float = 0.0
    """Depth beyond this (metres) neither allocates blocks nor joins the surface cloud (what lies farther is the
    environment map's); 0: ``auto_depth_factor`` times the median depth of the first keyframes."""
    auto_depth_factor: float = 2.0
    """See ``max_depth``."""
    max_depth_limit: float = 8.0
    """Upper limit of the automatic ``max_depth`` (metres)."""
    surface_margin_voxels: float = 3.0
    """Blocks within this many finest voxels of an observed surface point are allocated too (the sampling band)."""
    sparse_margin_blocks: float = 1.0
    """Around sparse surface points (triangulated, without a depth camera) blocks are allocated this many blocks
    out: the points are far apart, the surfaces between them must be there too."""
    frustum_range: float = 0.0
    """Keyframes without depth allocate their view frustum up to this distance (metres); 0: twice the median
    distance from the first keyframes' cameras to their bound's centre."""
    frustum_stride: int = 8
    """Pixel stride of the rays that allocate a frustum."""
    evict_to: float = 0.9
    """At the cap, blocks are dropped until the map uses this fraction of it."""

    def auto_max_depth(self, depths: np.ndarray) -> float:
        """``max_depth`` when set, else ``auto_depth_factor`` times the median of ``depths`` (any shape, NaN and
        values <= 0 ignored), within ``max_depth_limit`` (the limit itself when there is no depth)."""
        if self.max_depth > 0:
            return float(self.max_depth)
        d = np.asarray(depths, np.float64).reshape(-1)
        d = d[np.isfinite(d) & (d > 0)]
        return float(min(self.max_depth_limit, self.auto_depth_factor * np.median(d))) if d.size \
            else float(self.max_depth_limit)


class SceneMap:
    """Allocation, observation stamps, eviction and the surface cloud of one field."""

    def __init__(self, config: MapConfig) -> None:
        self.config = config
        self.cloud = SurfaceCloud()
        self.field: EmbeddingField | None = None
        self.frustum_range = float(config.frustum_range)
        self.max_depth = float(config.max_depth)
        """Depth range that grows the map (fixed at ``attach`` when automatic)."""
        self.evicted_blocks = 0
        self.cloud_points_dropped = 0
        """Surface points dropped to keep the cloud to its share of the cap (``MapConfig.cloud_share``)."""
        self.evictions: list[dict] = []
        """One record per eviction (blocks dropped, points dropped, memory before and after), newest last."""

    # --- set-up ---
    def attach(self, field: EmbeddingField, bound: np.ndarray, poses_c2w: np.ndarray,
               depths: list[np.ndarray] | None = None) -> None:
        """Use ``field`` for this map: allocate the first keyframes' ``bound`` [2, 3] whole and fix the depth and
        frustum ranges from their cameras and ``depths``."""
        self.field = field
        self._apply_cap()
        field.allocate_box(bound)
        if self.max_depth <= 0:
            valid = [np.asarray(d, np.float64).reshape(-1) for d in depths or []]
            self.max_depth = self.config.auto_max_depth(np.concatenate(valid) if valid else np.zeros(0))
        if self.frustum_range <= 0:
            centre = 0.5 * (bound[0] + bound[1])
            dist = np.linalg.norm(np.asarray(poses_c2w)[:, :3, 3] - centre, axis=1)
            self.frustum_range = float(max(2.0 * np.median(dist), 8 * field.blocks.block_size))
        self.cloud.crop_to(self._allocated)

    @property
    def voxel(self) -> float:
        return 0.01 if self.field is None else self.field.voxel_size

    # --- observing keyframes ---
    def observe(self, frame: Frame, depth: np.ndarray | None, cloud_stride: int = 2, add_to_cloud: bool = True,
                sparse_points: np.ndarray | None = None, defer_frustum: bool = False,
                dense_points: np.ndarray | None = None) -> int:
        """Grow the map for one keyframe: allocate around its depth, else around its depth targets without it
        (``sparse_points`` [N, 3], triangulated, and ``dense_points`` [M, 3], stereo: :meth:`allocate_sparse`), else
        its view frustum; stamp what it saw, add its depth to the surface cloud, and evict at the cap.
        ``defer_frustum``: a keyframe with none of these only stamps the blocks its frustum holds (its depth targets
        will come from triangulation, :meth:`allocate_sparse`, or :meth:`observe` again without it). Returns how many
        blocks were new."""
        field = self.field
        self._apply_cap()
        dropped = 0 if field is None else field.blocks.dropped
        origin = np.asarray(frame.pose_c2w, np.float64)[:3, 3]
        pts = cols = None
        if depth is not None:
            limit = self.max_depth if self.max_depth > 0 else self.config.max_depth_limit
            d = np.where(np.isfinite(depth) & (depth < limit), depth, 0.0)
            pts, pix = backproject_depth(d, frame.K, frame.pose_c2w, stride=cloud_stride)
            cols = frame.rgb[pix[:, 0], pix[:, 1]]
        new = 0
        if field is not None:
            field.blocks.clock += 1
            if pts is not None and len(pts):
                new = field.allocate_points(pts, margin=self.config.surface_margin_voxels * field.voxel_size,
                                            origin=origin)
            elif _some(sparse_points) or _some(dense_points):
                new = self._allocate_targets(sparse_points, dense_points, origin)
            elif defer_frustum:
                field.blocks.touch(field.blocks.block_coords_of(self._frustum_points(frame)))
            else:
                new = field.allocate_points(self._frustum_points(frame), margin=0.0, origin=origin)
        if add_to_cloud and pts is not None and len(pts):
            self.cloud.add(pts, cols, self.voxel, stamp=self._clock())
        if field is not None:
            self.evict_to_cap()
            self._log_dropped(dropped, f"keyframe {frame.index}")
        return new

    def add_surface(self, points: np.ndarray, colors: np.ndarray, sparse: bool = False,
                    origin: np.ndarray | None = None) -> None:
        """Surface points found later (rendered depth of keyframes without sensor depth, seen from ``origin``, or
        ``sparse`` triangulated points): allocate around them and add them to the cloud."""
        if len(points) == 0:
            return
        if self.field is not None:
            self._apply_cap()
            dropped = self.field.blocks.dropped
            if sparse:
                self._allocate_sparse(points, origin)
            else:
                self.field.allocate_points(points, margin=self.config.surface_margin_voxels * self.field.voxel_size,
                                           origin=origin)
        self.cloud.add(points, colors, self.voxel, stamp=self._clock())
        if self.field is not None:
            self.evict_to_cap()  # after the points joined: the cloud's share counts them
            self._log_dropped(dropped, f"{len(points)} surface points")

    def _clock(self) -> int:
        return 0 if self.field is None else int(self.field.blocks.clock)

    def allocate_sparse(self, points: np.ndarray | None, dense_points: np.ndarray | None = None,
                        origin: np.ndarray | None = None) -> int:
        """Allocate the blocks around a keyframe's depth targets found after it was observed, evicting at the cap:
        ``sparse_margin_blocks`` out around triangulated ``points`` [N, 3] (few, and often centimetres off), the
        surface band of sensor depth (``surface_margin_voxels``) around ``dense_points`` [M, 3] (stereo: dense, and
        as close to the surface as sensor depth; a block out around each would allocate 27 blocks per surface
        block). At the cap, the blocks nearest ``origin`` (the keyframe's camera) come first. Returns how many blocks
        were new."""
        if self.field is None or not (_some(points) or _some(dense_points)):
            return 0
        self._apply_cap()
        dropped = self.field.blocks.dropped
        new = self._allocate_targets(points, dense_points, origin)
        self.evict_to_cap()
        self._log_dropped(dropped, "a keyframe's depth targets")
        return new

    def _allocate_targets(self, points: np.ndarray | None, dense_points: np.ndarray | None,
                          origin: np.ndarray | None) -> int:
        new = self._allocate_sparse(points, origin) if _some(points) else 0
        if _some(dense_points):
            new += self.field.allocate_points(dense_points, origin=origin,
                                              margin=self.config.surface_margin_voxels * self.field.voxel_size)
        return new

    def _log_dropped(self, before: int, what: str) -> None:
        """A warning when an allocation found the map's slots full (more than the cap holds, even after eviction)."""
        dropped = self.field.blocks.dropped - before
        if dropped > 0:
            log.warning("map at its cap (%.0f MB): %s needed %d more blocks than it holds even after eviction; the "
                        "farthest were not allocated (raise max_map_memory_mb to keep them)",
                        self.config.max_map_memory_mb, what, dropped)

    def _allocate_sparse(self, points: np.ndarray, origin: np.ndarray | None = None) -> int:
        bs = self.field.blocks.block_size
        m = int(np.ceil(self.config.sparse_margin_blocks))
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if origin is not None:  # the nearest first, for the cap
            pts = pts[np.argsort(np.linalg.norm(pts - np.asarray(origin, np.float64).reshape(1, 3), axis=1))]
        keys = unique_in_order(np.floor(pts / bs).astype(np.int64))
        offsets = np.stack(np.meshgrid(*[np.arange(-m, m + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
        offsets = offsets[np.argsort(np.abs(offsets).sum(axis=1), kind="stable")]  # each point's own block first
        keys = (keys[None, :, :] + offsets[:, None, :]).reshape(-1, 3)  # allocate drops duplicates, keeping the order
        return int(self.field.blocks.allocate(torch.from_numpy(keys)).numel())

    def _frustum_points(self, frame: Frame) -> np.ndarray:
        """Points every half block along a sparse grid of the frame's rays, up to the frustum range."""
        s = max(1, int(self.config.frustum_stride))
        v, u = np.mgrid[0 : frame.height : s, 0 : frame.width : s]
        K = np.asarray(frame.K, np.float64)
        rays = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], 1)
        step = 0.5 * self.field.blocks.block_size
        if self.frustum_range <= 0:  # a map loaded from a checkpoint: half the map's extent
            bound = self.field.blocks.bounds()
            extent = 0.0 if bound is None else float(np.linalg.norm(bound[1] - bound[0]))
            self.frustum_range = max(0.5 * extent, 16 * self.field.blocks.block_size)
        ts = np.arange(step, self.frustum_range + step, step)
        cam = (rays[:, None, :] * ts[None, :, None]).reshape(-1, 3)
        c2w = np.asarray(frame.pose_c2w, np.float64)
        return cam @ c2w[:3, :3].T + c2w[:3, 3]

    # --- memory ---
    def memory_bytes(self) -> int:
        """The blocks' bytes (``map_memory_mb`` in the node's status)."""
        return 0 if self.field is None else self.field.map_bytes()

    def point_bytes(self) -> int:
        """Bytes one surface point costs: the cloud's own (position and colour in float64, count, voxel key, stamp:
        72), two query snapshots' (position, colour, the embedding features at the point, the per-level values a
        snapshot keeps for its queries): the one queries read and the next, while it is made; and ~120 of
        temporaries (a query's relevancies and threshold, an eviction's block keys)."""
        channels = 48 if self.field is None else self.field.config.embed_channels
        return 72 + 2 * (12 + 3 + 4 * channels + 16) + 120

    def cloud_cap_points(self) -> int:
        """Points the surface cloud may hold (0: no bound)."""
        cap = self.config.max_map_memory_mb * 2**20
        if cap <= 0 or self.config.cloud_share <= 0:
            return 0
        return max(1, int(self.config.cloud_share * cap // self.point_bytes()))

    def reserved_bytes(self) -> int:
        """What the field's grids hold in memory, free slots included."""
        return 0 if self.field is None else self.field.reserved_bytes()

    def evict_to_cap(self) -> int:
        """Drop the least recently observed blocks while the map is over ``max_map_memory_mb``; returns how many.
        Also keeps the grids' growth within the cap (the slots they reserve)."""
        field, cap = self.field, self._apply_cap()
        if field is None or cap <= 0:
            return 0
        evicted = 0
        if field.map_bytes() > cap:
            target = int(self.config.evict_to * cap)
            evicted += self._evict(int(np.ceil((field.map_bytes() - target) / field.block_bytes())))
        limit = self.cloud_cap_points()
        if limit and len(self.cloud) > limit:
            # Points, not blocks: a cloud thickens inside blocks the map keeps observing (each lap of a drifting
            # pose adds a layer beside the last), so the least recently observed points go.
            before = len(self.cloud)
            dropped = self.cloud.drop_oldest(int(self.config.evict_to * limit))
            log.info("surface cloud at its share of the map's cap (%d points, at most %d): dropped the %d least "
                     "recently observed", before, limit, dropped)
            self.cloud_points_dropped += dropped
        return evicted

    def _apply_cap(self) -> float:
        """Give the grids' growth the slots of the blocks' part of the cap (before every allocation: the cap may
        have changed); that part in bytes (0: no cap)."""
        cap = self.config.max_map_memory_mb * 2**20
        if cap > 0 and self.config.cloud_share > 0:
            cap *= 1.0 - min(self.config.cloud_share, 0.9)
        if self.field is not None:
            blocks = self.field.blocks
            blocks.limit = max(1, int(cap // self.field.block_bytes())) if cap > 0 else 0
            blocks.make_room = self._make_room
        return cap

    def _make_room(self, new: int, keep: torch.Tensor) -> None:
        """Before the grids would grow past the cap's slots: free the least recently observed blocks other than
        ``keep`` (those the keyframe being observed allocates or sees), so that with the ``new`` blocks the map uses
        ``evict_to`` of the cap."""
        blocks = self.field.blocks
        self._evict(blocks.num_blocks + new - int(self.config.evict_to * blocks.limit), keep)

    def _evict(self, count: int, keep: torch.Tensor | None = None) -> int:
        field = self.field
        count = min(count, field.blocks.num_blocks - 1)
        if count <= 0:
            return 0
        before = field.map_bytes()
        slots = field.blocks.least_recently_observed(count, keep)
        if len(slots) == 0:
            return 0
        coords = field.blocks.coords[slots].numpy()
        field.blocks.free(slots)
        dropped = self.cloud.drop_blocks(coords, field.blocks.block_size)
        self.evicted_blocks += len(slots)
        record = {"blocks": int(len(slots)), "points": int(dropped), "before_mb": before / 2**20,
                  "after_mb": field.map_bytes() / 2**20}
        self.evictions.append(record)
        del self.evictions[:-100]
        log.info("map at its cap (%.0f MB): dropped the %d least recently observed blocks (%.0f -> %.0f MB, %d "
                 "surface points); their objects stay in the fused table", self.config.max_map_memory_mb,
                 record["blocks"], record["before_mb"], record["after_mb"], dropped)
        return len(slots)

    def _allocated(self, points: np.ndarray) -> np.ndarray:
        """[N] whether each point lies in an allocated block."""
        if self.field is None or len(points) == 0:
            return np.ones(len(points), bool)
        blocks = self.field.blocks
        return (blocks.lookup(blocks.block_coords_of(points)) >= 0).numpy()



def _some(points: np.ndarray | None) -> bool:
    return points is not None and len(points) > 0


__all__ = ["MapConfig", "SceneMap"]
