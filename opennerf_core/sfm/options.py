"""Options of structure from motion (one dataclass; pycolmap's own option objects are built from it)."""

from __future__ import annotations

import math
from dataclasses import dataclass

ESTIMATED_CAMERA_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE")
"""COLMAP camera models :attr:`SfmOptions.camera_model` may estimate (their lenses:
``conventions.COLMAP_LENS_MODELS``)."""


@dataclass
class SfmOptions:
    """How :func:`opennerf_core.sfm.run_sfm` and :func:`triangulate_with_poses` run pycolmap."""

    sfm_max_size: int = 1024
    """Images are downscaled so that their longer side is at most this many pixels for feature extraction
    (COLMAP scales the keypoints back, so cameras and points stay in full-resolution pixels)."""
    sfm_min_size: int = 400
    """Images whose longer side is smaller are upsampled (bicubic, by the smallest integer factor that reaches it, at
    most 4 and never past ``sfm_max_size``) for features, matching and mapping, and the model is scaled back to the
    images' own pixels. SIFT finds few and coarse keypoints on small images: on the 200x150 demo, 2x gave 3x the
    points and half the pose error (ATE 0.71 -> 0.28 % of the extent, rotation 1.1 -> 0.5 degrees). 0 turns it off."""
    max_num_features: int = 8192
    """SIFT features kept per image."""
    sift_dsp: bool = False
    """Domain-size pooling (DSP-SIFT, COLMAP's ``domain_size_pooling``): descriptors pooled over scales. On the
    upsampled demo one run gave ATE 0.20 % instead of 0.28 %; not measured further, so off."""
    matching: str = "auto"
    """"sequential" (video-like sequences: each image with its next ones, plus loop detection), "exhaustive" (every
    pair) or "auto": exhaustive up to ``exhaustive_max_images`` images, sequential above."""
    exhaustive_max_images: int = 100
    """``matching="auto"``: up to this many images every pair is matched; above it, sequential matching."""
    quadratic_overlap: bool = False
    """Sequential matching: also match images 2^k apart (COLMAP's default); off because on a camera orbit the images
    half a turn apart match repeated texture seen from the other side and fold the model."""
    sequential_overlap: int = 10
    """Sequential matching: each image is matched with this many following images (and quadratically further)."""
    loop_detection: bool = True
    """Sequential matching: also match each ``loop_detection_period``-th image with its most similar images found
    by a vocabulary tree (built from the sequence's own features when ``vocab_tree_path`` is empty)."""
    loop_detection_period: int = 10
    """Sequential matching: every this many images, look for loop closures."""
    vocab_tree_path: str = ""
    """A COLMAP vocabulary tree file for loop detection; empty = build one from this sequence's descriptors."""
    camera_model: str = "SIMPLE_RADIAL"
    """Camera model when no intrinsics are given (one shared camera, focal length and any lens coefficients
    refined): SIMPLE_RADIAL (COLMAP's default for an unknown camera: one radial coefficient), RADIAL, OPENCV,
    SIMPLE_PINHOLE or PINHOLE. A photograph's lens bends rays (measured in :mod:`opennerf_core.sfm.lens`); the
    posed frames are then undistorted with the estimated lens (``distortion`` of
    :class:`SfmResult`), where the lens is kept (:attr:`lens_max_error_ratio`). Given intrinsics (CameraInfo, whose
    images are rectified) are always a fixed PINHOLE."""
    lens_max_error_ratio: float = 0.9
    """An estimated camera keeps its lens coefficients only when its mean reprojection error is at most this
    fraction of the same model's as a pinhole (``opennerf_core.sfm.lens``); 1 keeps every lens, 0 none."""
    init_min_num_inliers: int = 30
    """Inlier matches the mapper's first image pair needs (COLMAP's default, 100, suits megapixel images; small
    images such as 200x150 have only ~200 SIFT features each)."""
    abs_pose_min_num_inliers: int = 15
    """Inlier 2D-3D matches an image needs to register (COLMAP's default: 30)."""
    max_error_px: float = 0.0
    """RANSAC and reprojection-error thresholds (pixels at the matching resolution): two-view verification, the
    first pair, registration (x3) and point filtering. 0 = automatic: COLMAP's 4 px for 1000-pixel images, scaled
    with the image size and clamped to [1, 4] (4 px on a 200x150 image lets wrong matches on repeated texture in)."""
    min_triangulation_angle_deg: float = 1.5
    """Smallest angle between the rays of a point's observations for it to be triangulated and kept (COLMAP's
    ``min_angle`` and ``filter_min_tri_angle``; its default 1.5). A larger one keeps fewer, more exact points."""
    min_registered: int = 3
    """Fewer registered frames than this is an error (:class:`TooFewRegisteredError`)."""
    num_threads: int = -1
    """Threads of extraction, matching and mapping (-1 = all cores). With several threads COLMAP's runs differ
    (the mapper's order of registration, so sometimes which frames register in the first pass: ``run_sfm`` then maps
    again from the partial model); 1 repeats a run exactly with ``seed``."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapper (repeatable runs)."""
    fold_step_deg: float = 60.0
    """Sequential matching (a video-like sequence): a model in which two consecutive registered frames differ by
    more than this rotation is folded (a block of views registered through repeated texture seen from the other
    side, ~180 degrees off); 0 turns the check off."""
    fold_retries: int = 5
    """A folded model is mapped again (features and matches kept) up to this many times, with the next seeds and,
    in the second half of the passes, without the folded frames' loop-closure pairs; the first model without a fold
    (and with 90 % of the frames) is kept, else the one with the fewest jumps, with a warning."""
    extraction_chunk: int = 8
    """Images per feature-extraction call (the progress bar advances per chunk)."""

    def upscale_factor(self, max_side: int) -> int:
        """The integer factor images whose longer side is ``max_side`` pixels are upsampled by (see
        :attr:`sfm_min_size`); 1 for images large enough."""
        if self.sfm_min_size <= 0 or max_side <= 0 or max_side >= self.sfm_min_size:
            return 1
        return int(max(1, min(4, math.ceil(self.sfm_min_size / max_side), self.sfm_max_size // max_side)))

    def error_threshold_px(self, max_side: int) -> float:
        """:attr:`max_error_px`, or its automatic value for images whose longer side is ``max_side`` pixels."""
        if self.max_error_px > 0:
            return float(self.max_error_px)
        return float(min(4.0, max(1.0, 4.0 * min(max_side, self.sfm_max_size) / 1000.0)))

    def colmap_pipeline(self, max_error: float):  # noqa: ANN201 - pycolmap.IncrementalPipelineOptions
        """pycolmap's pipeline options that mapping and triangulation with known poses share: threads, seed, and
        ``max_error`` (pixels) for filtering points and for merging and completing tracks."""
        import pycolmap

        pipeline = pycolmap.IncrementalPipelineOptions()
        pipeline.num_threads = self.num_threads
        pipeline.random_seed = self.seed
        pipeline.mapper.filter_max_reproj_error = max_error
        pipeline.triangulation.merge_max_reproj_error = max_error
        pipeline.triangulation.complete_max_reproj_error = max_error
        pipeline.triangulation.min_angle = self.min_triangulation_angle_deg
        pipeline.mapper.filter_min_tri_angle = self.min_triangulation_angle_deg
        return pipeline

    def validate(self) -> None:
        """Raise ValueError naming the first field out of range."""
        if self.sfm_min_size < 0:
            raise ValueError(f"sfm_min_size must be 0 (off) or a size in pixels, got {self.sfm_min_size}")
        if self.sfm_max_size < 64:
            raise ValueError(f"sfm_max_size must be at least 64 pixels, got {self.sfm_max_size}")
        if self.max_num_features < 64:
            raise ValueError(f"max_num_features must be at least 64, got {self.max_num_features}")
        if self.camera_model not in ESTIMATED_CAMERA_MODELS:
            raise ValueError(f"camera_model {self.camera_model!r}: expected one of "
                             f"{', '.join(ESTIMATED_CAMERA_MODELS)}")
        if not (math.isfinite(self.lens_max_error_ratio) and 0 <= self.lens_max_error_ratio <= 1):
            raise ValueError(f"lens_max_error_ratio must be in [0, 1], got {self.lens_max_error_ratio}")
        if self.num_threads == 0 or self.num_threads < -1:
            raise ValueError(f"num_threads must be -1 (all cores) or at least 1, got {self.num_threads}")
        if not (math.isfinite(self.min_triangulation_angle_deg) and 0 < self.min_triangulation_angle_deg < 90):
            raise ValueError(f"min_triangulation_angle_deg must be in (0, 90) degrees, got "
                             f"{self.min_triangulation_angle_deg}")
        if self.min_registered < 2:
            raise ValueError(f"min_registered must be at least 2, got {self.min_registered}")
        if self.matching not in ("auto", "sequential", "exhaustive"):
            raise ValueError(f"matching {self.matching!r}: expected auto, sequential or exhaustive")
        if not (math.isfinite(self.fold_step_deg) and 0 <= self.fold_step_deg < 180) or self.fold_retries < 0:
            raise ValueError(f"fold_step_deg must be in [0, 180) and fold_retries at least 0, got "
                             f"{self.fold_step_deg} and {self.fold_retries}")
        if self.sequential_overlap < 1 or self.loop_detection_period < 1 or self.extraction_chunk < 1:
            raise ValueError("sequential_overlap, loop_detection_period and extraction_chunk must be at least 1")
