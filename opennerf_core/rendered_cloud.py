"""Keyframes without sensor depth in the surface cloud: depth rendered from the field once it has trained on a
keyframe a while (optionally rendered again later, replacing the first surface).

Queries read the surface cloud, so without a depth camera a keyframe's surface enters it only through the field. A
keyframe is rendered ``after_steps`` training steps after it joined (not after a fixed number of steps since the
start: a keyframe a robot records late is untrained at that point), and, if ``refresh_steps`` > ``after_steps``, once
more ``refresh_steps`` after it joined, when its points of the first render leave the cloud
(:meth:`SurfaceCloud.remove`) and the new ones take their place (off by default, see
``EngineConfig.rendered_cloud_refresh_steps``). At most one keyframe is rendered per training step, first renders
before refreshes. A render leaves out the points that its neighbours see through (:func:`seen_through`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from opennerf_core.field import EmbeddingField
from opennerf_core.geometry import pixel_rays
from opennerf_core.rendering import estimate_surface
from opennerf_core.surface import project_to_pixels
from opennerf_core.types import Frame

FREE_SPACE_RATIO = 0.9
"""A rendered point lies in another view's free space when its depth there is below this fraction of that view's depth
target at its pixel, and agrees with it within the rest of it (see :func:`seen_through`)."""
NEIGHBOUR_VIEWS = 12
"""Keyframes nearest to a rendered one (by camera centre) whose depth targets and rendered depth vote on its points."""

View = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(K [3, 3], camera-to-world [4, 4], z-depth [H, W] at that K, NaN where unknown): a view that votes on points."""


@dataclass
class SurfaceRender:
    points: np.ndarray
    """[N, 3] where the rays of every ``stride``-th pixel found a surface"""
    colors: np.ndarray
    """[N, 3] uint8, the keyframe's colours at those pixels"""
    origin: np.ndarray
    """[3] the camera centre"""
    view: View
    """the rendered z-depth as a view (intrinsics of the strided pixel grid; float16)"""


@torch.no_grad()
def render_surface(model: EmbeddingField, frame: Frame, stride: int, num_samples: int, occupancy_bins: int,
                   device: torch.device | str = "cpu") -> SurfaceRender:
    """A keyframe's surface as the field renders it, every ``stride`` pixels (``num_samples`` density samples a
    ray)."""
    rows, cols = torch.arange(0, frame.height, stride), torch.arange(0, frame.width, stride)
    v, u = torch.meshgrid(rows, cols, indexing="ij")
    v, u = v.reshape(-1), u.reshape(-1)
    c2w = np.asarray(frame.pose_c2w, np.float64)
    o, d, _ = pixel_rays(torch.as_tensor(frame.K, dtype=torch.float32), torch.as_tensor(c2w, dtype=torch.float32),
                         u, v)
    t = estimate_surface(model, o.to(device), d.to(device), num_samples, occupancy_bins=occupancy_bins).cpu()
    ok = torch.isfinite(t)
    pts = (o[ok] + d[ok] * t[ok, None]).numpy()
    z = np.full(len(t), np.nan, np.float32)
    z[ok.numpy()] = (pts - c2w[:3, 3]) @ c2w[:3, 2]  # along the optical axis
    K = np.asarray(frame.K, np.float64).copy()
    K[:2] /= stride  # pixel centres at integer coordinates: pixel (stride i, stride j) is (i, j) of the grid
    view = (K, c2w, z.reshape(len(rows), len(cols)).astype(np.float16))
    return SurfaceRender(pts, frame.rgb[v[ok].numpy(), u[ok].numpy()].copy(), c2w[:3, 3].copy(), view)


@dataclass
class _Due:
    step: int
    index: int  # frame index
    joined: int  # step count when the keyframe joined
    final: bool


def seen_through(points: np.ndarray, views: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 ratio: float = FREE_SPACE_RATIO) -> np.ndarray:
    """[N] bool: the rendered ``points`` [N, 3] that more ``views`` see through than see, i.e. floaters.

    ``views`` are (K, camera-to-world, depth targets [H, W], NaN where unknown: sensor depth, or triangulated and
    stereo targets) of other keyframes. A view sees through a point when the point projects in front of the target at
    its pixel (depth below ``ratio`` times the target's: the view measured free space there), and sees it when the two
    agree within ``1 - ratio`` of the target; a point behind the target (occluded) or where there is none gets no
    vote. This is the consistency check of depth-map fusion in multi-view stereo, with the targets the field trains on
    (a field without depth paints floaters in front of the views it trains on, where the other views see through)."""
    against = np.zeros(len(points), np.int32)
    support = np.zeros(len(points), np.int32)
    for K, c2w, depth in views:
        h, w = depth.shape
        u, v, z, front = project_to_pixels(points, K, c2w)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        t = np.full(len(points), np.nan, np.float32)
        t[inside] = depth[v[inside], u[inside]]
        t = t.astype(np.float32)
        known = np.isfinite(t)
        against += known & (z < ratio * t)
        support += known & (np.abs(z - t) <= (1.0 - ratio) * t)
    return against > support


def neighbour_views(frames: list[Frame], depth: torch.Tensor, position: int, rendered: dict[int, View] | None = None,
                    count: int = NEIGHBOUR_VIEWS) -> list[View]:
    """:func:`seen_through`'s views for the keyframe at ``position``: the depth targets (``depth`` [N, H, W]) of the
    ``count`` keyframes (``frames``) whose cameras are nearest to its own, not itself, and their last rendered depth
    where ``rendered`` (frame index -> view) has one."""
    centres = np.stack([f.pose_c2w[:3, 3] for f in frames])
    order = np.argsort(np.linalg.norm(centres - centres[position], axis=1), kind="stable")
    near = [int(i) for i in order if i != position][:count]
    views = [(frames[i].K, frames[i].pose_c2w, depth[i].cpu().numpy()) for i in near]
    rendered = rendered or {}
    return views + [rendered[frames[i].index] for i in near if frames[i].index in rendered]


class RenderedCloud:
    """Which keyframe without depth to render into the cloud when, and what its last render put there.

    ``render(index) -> (points [N, 3], colours [N, 3] uint8, camera centre [3]) | None`` renders a keyframe (None: it
    is no longer stored); ``add(points, colours, origin=)`` and ``remove(points, colours)`` put points into the
    surface cloud and take them out."""

    def __init__(self, after_steps: int, refresh_steps: int) -> None:
        self.after_steps = max(0, int(after_steps))
        self.refresh_steps = int(refresh_steps)
        self._first: deque[_Due] = deque()
        self._again: deque[_Due] = deque()
        self._in_cloud: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        """Frame index -> the points and colours of a render that a later one replaces (dropped after the last)."""
        self.views: dict[int, View] = {}
        """Frame index -> its last render's depth, which votes on its neighbours' points (:func:`seen_through`)."""
        self.renders = 0

    def join(self, index: int, step: int) -> None:
        """A keyframe without sensor depth (frame ``index``) joined the training set at training step ``step``."""
        final = self.refresh_steps <= self.after_steps
        self._first.append(_Due(step + self.after_steps, index, step, final))

    def __len__(self) -> int:
        """Renders still to come."""
        return len(self._first) + len(self._again)

    def step(self, step: int, render: Callable, add: Callable, remove: Callable) -> bool:
        """Render the next keyframe due at training step ``step``, if any (one that is no longer stored is
        skipped); returns whether one was rendered."""
        queue = next((q for q in (self._first, self._again) if q and q[0].step <= step), None)
        if queue is None:
            return False
        return self._render(queue.popleft(), render, add, remove)

    def finish(self, render: Callable, add: Callable, remove: Callable) -> int:
        """Render every keyframe still waiting for a render, as its last (the end of an offline run); returns how
        many."""
        pending = list(self._first) + list(self._again)
        self._first.clear()
        self._again.clear()
        for due in pending:
            due.final = True
            self._render(due, render, add, remove)
        return len(pending)

    def _render(self, due: _Due, render: Callable, add: Callable, remove: Callable) -> bool:
        out = render(due.index)
        old = self._in_cloud.pop(due.index, None)
        if out is None:  # the keyframe left the training set: its last render's points stay
            return False
        self.renders += 1
        if old is not None:
            remove(*old)
        points, colors, origin = out
        add(points, colors, origin=origin)
        if not due.final:
            self._in_cloud[due.index] = (np.asarray(points, np.float32), np.asarray(colors, np.uint8))
            self._again.append(_Due(due.joined + self.refresh_steps, due.index, due.joined, True))
        return True

    def forget(self, index: int) -> None:
        """A keyframe left the training set: its points stay in the cloud, and it is not rendered again."""
        self._in_cloud.pop(index, None)
        self.views.pop(index, None)
        for q in (self._first, self._again):
            for due in [d for d in q if d.index == index]:
                q.remove(due)

    def held_bytes(self) -> int:
        return (sum(p.nbytes + c.nbytes for p, c in self._in_cloud.values())
                + sum(v[2].nbytes for v in self.views.values()))
