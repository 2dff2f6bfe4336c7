"""Sparse points of a COLMAP reconstruction with their observations, in the project's pixel convention."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from opennerf_core.sfm.conventions import keypoints_from_colmap


@dataclass
class TriangulatedPoints:
    """3D points and where each input image sees them."""

    points: np.ndarray
    """[N, 3] float64 positions in the world frame of the poses."""
    errors: np.ndarray
    """[N] float64 mean reprojection error of each point, pixels."""
    observations: list[tuple[np.ndarray, np.ndarray]]
    """Per input image (input order): (uv [k, 2] float64 pixel coordinates, pixel centres at integers as in K;
    point_index [k] int64 into :attr:`points`). Empty arrays for an image that sees no point."""
    colors: np.ndarray | None = None
    """[N, 3] uint8 RGB of each point (COLMAP's, from the images), when known."""

    def __len__(self) -> int:
        return len(self.points)

    def scaled(self, s: float) -> TriangulatedPoints:
        """The same points in a world scaled by ``s`` about its origin."""
        return TriangulatedPoints(self.points * s, self.errors.copy(), self.observations, self.colors)

    def transformed(self, s: float, R: np.ndarray, t: np.ndarray) -> TriangulatedPoints:
        """The points under ``x -> s R x + t``."""
        return TriangulatedPoints(s * self.points @ np.asarray(R).T + np.asarray(t), self.errors.copy(),
                                  self.observations, self.colors)


def points_of_reconstruction(reconstruction, names: Sequence[str]) -> TriangulatedPoints:
    """Every 3D point of ``reconstruction`` and its observations in the images ``names`` (input order)."""
    ids = sorted(reconstruction.point3D_ids())
    index_of = {pid: i for i, pid in enumerate(ids)}
    xyz = np.zeros((len(ids), 3))
    err = np.zeros(len(ids))
    rgb = np.zeros((len(ids), 3), dtype=np.uint8)
    for pid, i in index_of.items():
        p = reconstruction.point3D(pid)
        xyz[i], err[i], rgb[i] = p.xyz, p.error, p.color
    by_name = {im.name: im for im in reconstruction.images.values()}
    observations = []
    for name in names:
        image = by_name.get(name)
        if image is None or not image.has_pose:
            observations.append((np.zeros((0, 2)), np.zeros(0, dtype=np.int64)))
            continue
        uv, idx = [], []
        for p2d in image.points2D:
            if p2d.has_point3D():
                uv.append(p2d.xy)
                idx.append(index_of[p2d.point3D_id])
        uv_arr = keypoints_from_colmap(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
        observations.append((uv_arr, np.asarray(idx, dtype=np.int64)))
    return TriangulatedPoints(points=xyz, errors=err, observations=observations, colors=rgb)
