"""Structure from motion: poses (and a camera, when none is given) from images alone, with pycolmap."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opennerf_core.sfm.conventions import cam_from_world_to_c2w, colmap_camera_distortion, colmap_camera_to_K
from opennerf_core.sfm.errors import SfmError, TooFewRegisteredError
from opennerf_core.sfm.features import (
    ImageInput,
    _quiet_colmap,
    extract_features,
    match_features,
    prepare_images,
    to_input_pixels,
)
from opennerf_core.sfm.lens import LensChoice, choose_lens, has_lens_coefficients
from opennerf_core.sfm.options import SfmOptions
from opennerf_core.sfm.points import TriangulatedPoints, points_of_reconstruction


@dataclass
class SfmResult:
    """Poses of the registered images (in the model's arbitrary frame and scale) and the sparse model."""

    names: list[str]
    """Image name in the model, per input image (input order)."""
    registered: np.ndarray
    """[N] bool: the input image is in the model."""
    poses_c2w: np.ndarray
    """[N, 4, 4] camera(optical)-to-world per input image; NaN where not registered."""
    K: np.ndarray
    """[N, 3, 3] intrinsics per input image (the given ones, or the refined shared camera), project convention: the
    pinhole part of the camera; its lens is :attr:`distortion`."""
    points: TriangulatedPoints
    """The model's 3D points with their observations."""
    model_dir: Path | None
    """Where the model was written (COLMAP binary: cameras.bin, images.bin, points3D.bin, ...)."""
    matching: str
    """"exhaustive" or "sequential+loops" / "sequential"."""
    timings: dict[str, float] = field(default_factory=dict)
    """stage (extraction, matching, mapping) -> seconds."""
    distortion: list = field(default_factory=list)
    """Per input image: None (a pinhole camera), or (CameraInfo ``distortion_model``, D) of the estimated lens
    (``SfmOptions.camera_model`` SIMPLE_RADIAL and the like): the images must be undistorted with it before they
    are used as pinhole images with :attr:`K`."""
    lens: LensChoice | None = None
    """Whether an estimated lens was kept, and why (None: given intrinsics, or a pinhole camera model)."""
    reconstruction: object = None
    """The pycolmap Reconstruction."""
    folds: list[int] = field(default_factory=list)
    """Input indices i where the registered frame after i jumps by more than ``SfmOptions.fold_step_deg`` (a
    folded model; empty when none was found or the check does not apply)."""
    mapping_attempts: int = 1
    """Mapping passes run (more than one when earlier models were folded)."""

    @property
    def dropped(self) -> list[int]:
        """Input indices of the images that did not register."""
        return [int(i) for i in np.flatnonzero(~self.registered)]

    def dropped_warning(self) -> str:
        """One line naming how many and which images did not register ("" when all did)."""
        if not len(self.dropped):
            return ""
        which = ", ".join(self.names[i] for i in self.dropped[:20]) + (" ..." if len(self.dropped) > 20 else "")
        return (f"{len(self.dropped)} of {len(self.names)} images did not register in the SfM model and are dropped: "
                f"{which}")

    def fold_warning(self) -> str:
        """One line when the kept model is folded ("" when it is not)."""
        if not self.folds:
            return ""
        at = ", ".join(f"{self.names[i]} -> next" for i in self.folds[:6]) + (" ..." if len(self.folds) > 6 else "")
        return (f"the SfM model looks folded after {self.mapping_attempts} mapping passes: consecutive frames jump "
                f"in rotation at {at} (a block of views registered through repeated texture seen from the other "
                "side); its poses are unreliable")


def fold_jumps(poses_c2w: np.ndarray, registered: np.ndarray, max_step_deg: float) -> list[int]:
    """Input indices i whose next registered frame's rotation differs from frame i's by more than
    ``max_step_deg``: in a video-like sequence consecutive frames are close, so such jumps mark a folded model."""
    idx = np.flatnonzero(registered)
    if max_step_deg <= 0 or len(idx) < 2:
        return []
    R = poses_c2w[idx, :3, :3]
    cos = (np.einsum("nij,nij->n", R[:-1], R[1:]) - 1.0) / 2.0  # trace(R_a^T R_b) = sum of R_a * R_b
    step = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return [int(idx[k]) for k in np.flatnonzero(step > max_step_deg)]


def run_sfm(
    images: Sequence[ImageInput],
    cameras: np.ndarray | Sequence[np.ndarray] | None = None,
    options: SfmOptions | None = None,
    workdir: str | Path | None = None,
    names: Sequence[str] | None = None,
    progress: bool = True,
    model_dir: str | Path | None = None,
) -> SfmResult:
    """Incremental structure from motion over ``images`` (arrays [H, W, 3] uint8 RGB, or image paths, in sequence
    order).

    ``cameras``: None (one shared pinhole camera, focal length refined by the mapper), one K [3, 3] for all images or
    one per image [N, 3, 3] (held fixed). ``workdir`` keeps the database and the images COLMAP read (a temporary
    folder when None); the model is written to ``model_dir`` when given. ``names`` are the images' names in the
    model (default: ``frame_NNNNNN.png`` for arrays, ``NNNNNN_<file name>`` for paths). Images that do not register
    are marked in
    :attr:`SfmResult.registered`; fewer than ``options.min_registered`` is a :class:`TooFewRegisteredError`.
    """
    from tqdm.auto import tqdm

    options = options or SfmOptions()
    options.validate()
    _quiet_colmap()
    with tempfile.TemporaryDirectory(prefix="opennerf_sfm_") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        database = work / "database.db"
        if database.exists():
            database.unlink()  # features of another run must not mix in
        prepared = prepare_images(images, work, names, options)
        n = len(prepared.names)
        if n < options.min_registered:
            raise TooFewRegisteredError(f"{n} images given; structure from motion needs at least "
                                        f"{options.min_registered}")
        extract_features(prepared, database, cameras, options, progress)
        matching = match_features(prepared, database, options, work, progress)

        pipeline = mapping_options(options, fixed=cameras is not None,
                                     max_error=options.error_threshold_px(max(max(s) for s in prepared.sizes)))
        t0 = time.monotonic()
        bar = tqdm(total=n, desc="SfM 3/3 mapping (registered)", unit="image", disable=not progress,
                   dynamic_ncols=True)
        models = mapping_pass(database, prepared.image_dir, work / "sparse", pipeline,
                               initial_image_pair_callback=lambda: bar.update(2),
                               next_image_callback=lambda: bar.update(1))
        bar.close()
        if not models:
            raise TooFewRegisteredError(
                f"structure from motion found no model in {n} images (too few matches: images need overlap and "
                "texture)")
        reconstruction = largest_model(models)
        if options.min_registered <= reconstruction.num_reg_images() < n:
            reconstruction = register_remaining(reconstruction, database, prepared.image_dir, work, pipeline)
        _quiet_colmap()
        result = sfm_result(reconstruction, prepared.names, matching, {})
        if matching.startswith("sequential"):
            result = unfolded(result, options, database, prepared, work, pipeline)
        mapped = result.reconstruction
        if cameras is None and has_lens_coefficients(mapped):  # the pinhole re-adjusted instead, unless the lens pays
            result.reconstruction, result.lens = choose_lens(mapped, options.lens_max_error_ratio)
        result.timings = {**prepared.timings, "mapping": time.monotonic() - t0}
        reconstruction = result.reconstruction
        if prepared.scale > 1:  # mapped on upsampled images: back to the input's pixels
            to_input_pixels(reconstruction, prepared.scale)
        if reconstruction is not mapped or prepared.scale > 1:
            again = sfm_result(reconstruction, prepared.names, matching, {})
            result.poses_c2w, result.registered = again.poses_c2w, again.registered
            result.K, result.points, result.distortion = again.K, again.points, again.distortion
        if int(result.registered.sum()) < options.min_registered:
            raise TooFewRegisteredError(
                f"only {int(result.registered.sum())} of {n} images registered; structure from motion needs at "
                f"least {options.min_registered}")
        if model_dir is not None:
            result.model_dir = Path(model_dir)
            result.model_dir.mkdir(parents=True, exist_ok=True)
            reconstruction.write(result.model_dir)
        return result


def unfolded(result: SfmResult, options: SfmOptions, database: Path, prepared, work: Path, pipeline) -> SfmResult:
    """``result``, or when it is folded (:func:`fold_jumps`) the first of up to ``options.fold_retries`` mappings
    that is not and registers at least 90 % of its frames; else the one with the fewest jumps, then the most frames
    (``folds`` set when it is still folded). Each pass moves the mapper's seed on (its first pair and order of
    registration decide whether wrong matches on repeated texture fold the model); in the second half of the passes
    the loop-closure pairs of the frames the last model folded are deleted from the database first
    (:func:`drop_loop_pairs`; features and the other matches are kept, a mapping pass is seconds), which unfolds the
    model but can leave those frames unregistered."""
    result.folds = fold_jumps(result.poses_c2w, result.registered, options.fold_step_deg)
    best = candidate = result
    for attempt in range(1, options.fold_retries + 1 if best.folds else 1):
        if candidate.folds and attempt > options.fold_retries // 2:  # first new seeds alone, then pruning too
            drop_loop_pairs(database, prepared.names, folded_frames(candidate), options.sequential_overlap)
        pipeline.random_seed = options.seed + attempt
        models = mapping_pass(database, prepared.image_dir, work / f"sparse_retry{attempt}", pipeline)
        model = largest_model(models)
        if model is None:
            continue
        if options.min_registered <= model.num_reg_images() < len(prepared.names):
            model = register_remaining(model, database, prepared.image_dir, work / f"retry{attempt}", pipeline)
        _quiet_colmap()
        candidate = sfm_result(model, prepared.names, result.matching, {})
        candidate.folds = fold_jumps(candidate.poses_c2w, candidate.registered, options.fold_step_deg)
        if (len(candidate.folds), -int(candidate.registered.sum())) < (len(best.folds), -int(best.registered.sum())):
            best = candidate  # the fewest jumps, then the most frames
        best.mapping_attempts = attempt + 1
        if not best.folds and best.registered.sum() >= 0.9 * result.registered.sum():
            break  # unfolded, and nearly every frame the first model had
    pipeline.random_seed = options.seed
    return best


def folded_frames(result: SfmResult) -> set[int]:
    """Input indices of the registered frames the model folded: each fold jump turns the orientation over, so the
    frames fall in two groups by the parity of the jumps before them; the smaller group is the folded one."""
    groups: tuple[list[int], list[int]] = ([], [])
    side = 0
    for i in (int(k) for k in np.flatnonzero(result.registered)):
        groups[side].append(i)
        if i in result.folds:
            side = 1 - side
    return set(min(groups, key=len))


def drop_loop_pairs(database: Path, names: Sequence[str], frames: set[int], overlap: int) -> int:
    """Delete from the database the verified pairs of images more than ``overlap`` apart in the sequence (loop
    closures, not sequential neighbours) that involve one of ``frames``: wrong matches on repeated texture seen from
    the other side are such pairs, and the frames' sequential pairs keep them connected. Returns how many."""
    import pycolmap

    position = {name: i for i, name in enumerate(names)}
    dropped = 0
    with pycolmap.Database.open(database) as db:
        where = {im.image_id: position.get(im.name, -1) for im in db.read_all_images()}
        pair_ids, _ = db.read_two_view_geometries()
        for pair_id in pair_ids:
            a, b = divmod(int(pair_id), 2147483647)  # COLMAP's pair id: id1 * kMaxNumImages + id2
            i, j = where.get(a, -1), where.get(b, -1)
            if i < 0 or j < 0 or abs(i - j) <= overlap or not ({i, j} & frames):
                continue
            db.delete_two_view_geometry(a, b)
            db.delete_inlier_matches(a, b)
            dropped += 1
    return dropped


def mapping_options(options: SfmOptions, fixed: bool, max_error: float):
    """pycolmap's incremental mapping options from ``options`` (``fixed``: the given intrinsics are held fixed;
    ``max_error``: the reprojection threshold in pixels)."""
    pipeline = options.colmap_pipeline(max_error)
    pipeline.extract_colors = True
    pipeline.ba_refine_focal_length = not fixed
    pipeline.ba_refine_principal_point = False
    pipeline.ba_refine_extra_params = not fixed  # the lens coefficients of an estimated camera
    pipeline.mapper.abs_pose_refine_focal_length = not fixed
    pipeline.mapper.abs_pose_refine_extra_params = not fixed
    pipeline.min_model_size = options.min_registered
    pipeline.mapper.init_min_num_inliers = options.init_min_num_inliers
    pipeline.mapper.abs_pose_min_num_inliers = options.abs_pose_min_num_inliers
    pipeline.mapper.init_max_error = max_error
    pipeline.mapper.abs_pose_max_error = 3.0 * max_error
    return pipeline


def largest_model(models: dict):
    """The model with the most registered images of a mapping pass's ``models`` (None when there is none)."""
    return max(models.values(), key=lambda r: r.num_reg_images(), default=None)


def mapping_pass(database: Path, image_dir: Path, out: Path, pipeline, input_model: Path | None = None,
                  **callbacks) -> dict:
    """One run of COLMAP's incremental mapper into ``out`` (from ``input_model`` when given): its models."""
    import pycolmap

    out.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(pipeline.random_seed)
    return pycolmap.incremental_mapping(database, image_dir, out, options=pipeline,
                                        input_path=str(input_model) if input_model is not None else "", **callbacks)


def register_remaining(reconstruction, database: Path, image_dir: Path, work: Path, pipeline):
    """A second mapping pass that starts from ``reconstruction`` and tries again the images it left out: with
    several threads the mapper's order of registration varies from run to run, and an image tried before its
    neighbours were in the model can stay out (frame 0 of a 12-frame orbit, once in many runs). Returns the model
    with more registered images (``reconstruction`` when the pass adds none)."""
    start = work / "sparse_partial"
    start.mkdir(parents=True, exist_ok=True)
    reconstruction.write(start)
    models = mapping_pass(database, image_dir, work / "sparse_completed", pipeline, input_model=start)
    best = largest_model(models)
    return best if best is not None and best.num_reg_images() > reconstruction.num_reg_images() else reconstruction


def sfm_result(reconstruction, names: list[str], matching: str, timings: dict[str, float]) -> SfmResult:
    n = len(names)
    registered = np.zeros(n, dtype=bool)
    poses = np.full((n, 4, 4), np.nan)
    Ks = np.full((n, 3, 3), np.nan)
    lenses: list = [None] * n
    by_name = {im.name: im for im in reconstruction.images.values()}
    for i, name in enumerate(names):
        image = by_name.get(name)
        if image is None:
            continue
        Ks[i] = colmap_camera_to_K(reconstruction.camera(image.camera_id))
        lenses[i] = colmap_camera_distortion(reconstruction.camera(image.camera_id))
        if image.has_pose:
            registered[i] = True
            poses[i] = cam_from_world_to_c2w(image.cam_from_world())
    if not registered.any():
        raise SfmError("the SfM model registered none of the given images")
    # Images outside the model still get the shared camera (same size), so callers can build frames for them.
    first = int(np.flatnonzero(registered)[0])
    outside = np.isnan(Ks[:, 0, 0])
    Ks[outside] = Ks[first]
    lenses = [lenses[first] if outside[i] else lens for i, lens in enumerate(lenses)]
    return SfmResult(
        names=list(names), registered=registered, poses_c2w=poses, K=Ks, distortion=lenses,
        points=points_of_reconstruction(reconstruction, names), model_dir=None, matching=matching,
        timings=timings, reconstruction=reconstruction,
    )
