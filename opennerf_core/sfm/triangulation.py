"""Sparse points from images whose poses and intrinsics are known (COLMAP's point triangulator, via pycolmap).

Used to give a field without a depth camera sparse geometry: seeds for density and depth targets along the rays
that see the points (as DS-NeRF does), weighted by each point's reprojection error (:mod:`sparse_depth`).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from opennerf_core.sfm.conventions import c2w_to_cam_from_world
from opennerf_core.sfm.errors import SfmError
from opennerf_core.sfm.features import (
    ImageInput,
    _quiet_colmap,
    extract_features,
    match_features,
    prepare_images,
    to_input_pixels,
)
from opennerf_core.sfm.options import SfmOptions
from opennerf_core.sfm.points import TriangulatedPoints, points_of_reconstruction
from opennerf_core.transforms import is_rigid


def triangulate_with_poses(
    images: Sequence[ImageInput],
    K_per_image: np.ndarray | Sequence[np.ndarray],
    poses_c2w: np.ndarray | Sequence[np.ndarray],
    options: SfmOptions | None = None,
    workdir: str | Path | None = None,
    progress: bool = False,
) -> TriangulatedPoints:
    """Match SIFT features between ``images`` ([H, W, 3] uint8 RGB arrays or paths, e.g. keyframes) and triangulate
    them with the given intrinsics ``K_per_image`` ([N, 3, 3], or one [3, 3] for all; project pixel convention) and
    camera(optical)-to-world ``poses_c2w`` [N, 4, 4], which stay fixed.

    Returns every point that passed COLMAP's triangulation and filtering (angle, reprojection error), in the poses'
    world frame, with its mean reprojection error and its observations per image (input order). Matching follows
    ``options`` (exhaustive up to ``exhaustive_max_images``). ``workdir`` keeps the database and the model
    (``workdir/colmap``); by default a temporary folder is used and removed.
    """
    import pycolmap

    options = options or SfmOptions()
    options.validate()
    _quiet_colmap()
    poses = np.asarray(poses_c2w, dtype=np.float64)
    n = len(images)
    if poses.shape != (n, 4, 4):
        raise SfmError(f"poses_c2w: expected [{n}, 4, 4] (one per image), got shape {poses.shape}")
    bad = [i for i in range(n) if not is_rigid(poses[i], tol=1e-4)]
    if bad:
        raise SfmError(f"poses_c2w: poses {bad[:5]} are not finite rigid [4, 4] transforms")
    if n < 2:
        raise SfmError(f"triangulation needs at least 2 images, got {n}")
    with tempfile.TemporaryDirectory(prefix="opennerf_tri_") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        database = work / "database.db"
        if database.exists():
            database.unlink()
        prepared = prepare_images(images, work, options=options)
        extract_features(prepared, database, K_per_image, options, progress)
        match_features(prepared, database, options, work, progress)

        t0 = time.monotonic()
        reconstruction = pycolmap.Reconstruction()
        with pycolmap.Database.open(database) as db:
            for camera in db.read_all_cameras():
                reconstruction.add_camera_with_trivial_rig(camera)
            by_name = {im.name: im for im in db.read_all_images()}
            for name, pose in zip(prepared.names, poses, strict=True):
                db_image = by_name[name]
                image = pycolmap.Image(name=name, camera_id=db_image.camera_id, image_id=db_image.image_id)
                reconstruction.add_image_with_trivial_frame(image, c2w_to_cam_from_world(pose))
        pipeline = options.colmap_pipeline(options.error_threshold_px(max(max(s) for s in prepared.sizes)))
        # Two-view tracks are what a pair of keyframes gives; with known poses they are trustworthy.
        pipeline.triangulation.ignore_two_view_tracks = False
        model_dir = work / "colmap"
        model_dir.mkdir(exist_ok=True)
        reconstruction = pycolmap.triangulate_points(
            reconstruction, database, prepared.image_dir, model_dir, clear_points=True, options=pipeline,
            refine_intrinsics=False,
        )
        _quiet_colmap()
        to_input_pixels(reconstruction, prepared.scale)
        points = points_of_reconstruction(reconstruction, prepared.names)
        prepared.timings["triangulation"] = time.monotonic() - t0
        return points
