"""Every knob of the simulated backend, in one dataclass (docs/SIMULATOR.md lists them with what each models)."""

from __future__ import annotations

from dataclasses import dataclass

_PROBABILITIES = (
    "drop_prob split_part_prob merge_parts_prob part_drop_prob boundary_noise_prob boundary_noise_wobble "
    "mask_merge_prob mask_leak_prob mask_hole_prob shadow_prob texture_patch_prob texture_min_region_fraction "
    "spurious_quality angle_penalty occlusion_penalty occluder_distractor_prob object_min_fraction part_min_fraction "
    "part_max_relative_area mixed_crop_min_share modality_gap_cosine swap_prob fragment_prob track_loss_prob "
    "boundary_error_prob pixel_quality min_fit_iou large_region_fraction pixel_distractor_weight"
).split()
_NON_NEGATIVE = (
    "box_jitter angle_exponent occlusion_box_margin occlusion_depth_margin noise_std pixel_noise_std pixel_blur_sigma "
    "front_max_elevation_deg mask_merge_max_relative_area mask_leak_max_colour_distance mask_leak_extent "
    "mask_hole_radius_fraction distractor_temperature"
).split()
_COUNTS = "boundary_noise_px boundary_error_px min_region_pixels neighbour_candidates seed".split()


@dataclass
class SimulatedConfig:
    """Knobs of the simulated backend. :meth:`clean` switches every failure off (outputs equal the annotations)."""

    seed: int = 0
    """Seed of every random draw (combined with the frame index, so each frame is reproducible on its own)."""

    # --- region proposer (proposer.py) --------------------------------------------------------------------------
    min_region_pixels: int = 16
    """Annotated regions with fewer visible pixels are not proposed (a detector misses specks)."""
    drop_prob: float = 0.15
    """Probability that a region gets no proposal in a view (at both levels)."""
    box_jitter: float = 0.05
    """Std of each box edge's offset, as a fraction of the box's width (x edges) or height (y edges)."""
    split_part_prob: float = 0.15
    """Object level: probability that an object's box is replaced by the box of one of its visible parts."""
    merge_parts_prob: float = 0.15
    """Part level: probability that an object's parts are proposed as one box around the whole object."""
    part_drop_prob: float = 0.1
    """Part level: extra probability (on top of ``drop_prob``) that a single part box is missing."""
    partless_objects_at_part_level: bool = True
    """Part level: propose objects that have no visible part as a whole (SAM's finest mask of a simple object)."""

    # --- masks of no object (spurious.py; proposed at both levels) -----------------------------------------------
    shadow_prob: float = 0.05
    """Probability per object (smaller than a large region, below) and frame of a shadow mask: an ellipse on the
    surface just below the object (SAM segments cast shadows as regions of their own)."""
    texture_patch_prob: float = 0.1
    """Probability per large region and frame of a texture-patch mask: a blob inside it (a wood knot, a tile, a
    stain that SAM's automatic masks pick out)."""
    texture_min_region_fraction: float = 0.05
    """Regions covering at least this fraction of the image carry texture patches; smaller objects cast shadows."""
    spurious_quality: float = 0.5
    """A shadow or texture crop is recognised as the background phrase with this weight, the rest a generic phrase
    (CLIP's embedding of a meaningless crop)."""

    # --- mask generator, SAM-like (masks.py; each failure in mask_failures.py) ----------------------------------
    min_fit_iou: float = 0.3
    """A box whose best-fitting annotated region (by bounding-box IoU) is below this gets an empty mask."""
    mask_merge_prob: float = 0.05
    """Probability that a mask also takes a whole touching object (of the same level): two objects, one mask."""
    mask_merge_max_relative_area: float = 2.0
    """Only objects up to this many times the mask's own region are merged in (a mug merges with its saucer, not
    with the table under it)."""
    mask_leak_prob: float = 0.15
    """Probability that a mask leaks into a touching region of similar colour (when one touches it)."""
    mask_leak_max_colour_distance: float = 40.0
    """Regions whose mean RGB (0-255) is within this Euclidean distance of the mask's region count as similar."""
    mask_leak_extent: float = 0.4
    """The leak reaches into the neighbour up to this fraction of the mask's size (square root of its area): drawn
    uniformly from a quarter of that to all of it."""
    mask_hole_prob: float = 0.1
    """Probability that a mask loses a disc inside it (a specular or dark spot that SAM leaves out)."""
    mask_hole_radius_fraction: float = 0.15
    """The hole's radius is up to this fraction of the mask's size (square root of its area), at least 1 px; it never
    touches the mask's boundary (no hole where none fits)."""
    boundary_noise_prob: float = 0.5
    """Probability that a mask's boundary is displaced (eroded or dilated, 50/50, and wobbling along it)."""
    boundary_noise_px: int = 3
    """Largest displacement of the boundary in pixels (each mask draws its radius uniformly from 1..this)."""
    boundary_noise_wobble: float = 0.5
    """Share of the displacement that varies smoothly along the boundary (0: a uniform erosion or dilation)."""

    # --- image encoder, CLIP-like crops (encoder.py) -------------------------------------------------------------
    modality_gap_cosine: float = 0.3
    """Cosine of a clean crop's (and a clean pixel feature's) embedding with its own name's text embedding: image
    embeddings are ``c * semantic + sqrt(1 - c^2) * g``, g one fixed image-modality direction (made orthogonal to
    each semantic vector), the constant offset of "Mind the Gap" (Liang et al., NeurIPS 2022). CLIP ViT-B/32's
    matching image-text cosines are around 0.3 (CLIPScore, Hessel et al. 2021, rescales by 2.5 because they rarely
    exceed 0.4). 0 turns the gap off: an image embedding is its semantic vector (cosine 1 to a clean crop's name)."""
    angle_penalty: float = 0.85
    """Recognition quality seen from an object's worst side is ``1 - angle_penalty`` (q_min)."""
    angle_exponent: float = 1.0
    """Shape of the fall-off: ``q_angle = 1 - angle_penalty * ((1 - cos(angle to front)) / 2) ** angle_exponent``."""
    front_max_elevation_deg: float = 30.0
    """Each object's front direction has a random azimuth and an elevation within +- this (world z up, REP 103)."""
    occlusion_penalty: float = 0.8
    """Quality is multiplied by ``1 - occlusion_penalty * occluded_fraction``."""
    large_region_fraction: float = 0.15
    """Masks covering at least this fraction of the image are recognised cleanly (no angle or occlusion effect):
    what fills the view fills its crop (1: never)."""
    occlusion_box_margin: float = 0.25
    """The mask's box is grown by this fraction of its size (+2 px) to look for occluder pixels."""
    occlusion_depth_margin: float = 0.03
    """An object occludes another when, along their shared image boundary, it is nearer by more than this (m)."""
    noise_std: float = 0.15
    """Std of the isotropic noise added to each crop embedding (noise vector ~ N(0, I/D), so about this long)."""
    occluder_distractor_prob: float = 0.7
    """When a mask is occluded, probability that its distractor is the occluder (else one from the pool below)."""
    neighbour_candidates: int = 2
    """How many of the nearest other visible objects (image distance) join the distractor pool."""
    distractor_temperature: float = 0.1
    """The pool's phrase is drawn with probability ``softmax(cos(name, phrase) / T)`` over the text embeddings: a
    crop is mistaken for a similar thing more often than for a dissimilar one. 0: uniformly."""
    generic_phrases: tuple[str, ...] = ("object", "thing", "stuff")
    """Generic phrases in the distractor pool (and the pixel features' generic embedding)."""
    object_min_fraction: float = 0.5
    """A mask covers objects when at least this fraction of its pixels is annotated (it is named after the most
    frequent one); else it is background."""
    part_min_fraction: float = 0.6
    """A mask is named after a part when at least this fraction of its pixels belongs to the part ..."""
    part_max_relative_area: float = 0.6
    """... and it is smaller than this fraction of the object's visible area (1: any mask short of the whole)."""
    mixed_crop_min_share: float = 0.2
    """A mask whose second object covers at least this share of its pixels (a merge, a leak) is recognised as a
    mix: its quality is scaled by the first object's share of the two and it drifts towards the second."""
    background_phrase: str = "background"
    """Name of unannotated pixels (masks mostly on background, pixel-feature cells with no object)."""
    unknown_name: str = "object"
    """Name used for annotated ids that the labels do not name."""

    # --- tracker (tracker.py) ----------------------------------------------------------------------------------
    swap_prob: float = 0.1
    """Probability per frame and level that two visible tracks swap ids for that frame."""
    fragment_prob: float = 0.1
    """Probability per track and stretch of ``fragment_length`` frames that the track gets a fresh id there."""
    fragment_length: int = 6
    """Length of a stretch (frames); stretches start at a per-track offset so tracks do not fragment in step."""
    track_loss_prob: float = 0.02
    """Probability per frame that a track is lost (its pixels untracked, id 0)."""
    boundary_error_prob: float = 0.3
    """Probability that a pixel near a region boundary takes a neighbouring pixel's id."""
    boundary_error_px: int = 1
    """Width of that boundary band and the largest offset of the copied neighbour (pixels)."""

    # --- pixel features, LSeg-like, background level (pixels.py) -------------------------------------------------
    pixel_stride: int = 4
    """The feature grid samples every ``pixel_stride``-th pixel (cell centres)."""
    pixel_quality: float = 0.6
    """Weight of the region's name embedding in a cell (the rest is the generic embedding); 1 = clean."""
    pixel_view_effects: bool = True
    """Multiply a cell's quality by its object's viewing-angle quality (per-pixel features suffer as crops do)."""
    pixel_distractor_weight: float = 0.5
    """Share of a cell's ``1 - quality`` that goes to a distractor of its object in this view (drawn from the crop
    encoder's pool: nearby objects, generic phrases) instead of the generic embedding."""
    pixel_noise_std: float = 0.2
    """Std of the per-cell noise (as ``noise_std``)."""
    pixel_blur_sigma: float = 1.0
    """Gaussian blur of the feature grid, in cells (0 = none)."""

    def __post_init__(self) -> None:
        for name in _PROBABILITIES:
            value = getattr(self, name)
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"SimulatedConfig.{name} must be in [0, 1], got {value}")
        for name in _NON_NEGATIVE:
            if float(getattr(self, name)) < 0:
                raise ValueError(f"SimulatedConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("pixel_stride", "fragment_length"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SimulatedConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in _COUNTS:
            if int(getattr(self, name)) < 0:
                raise ValueError(f"SimulatedConfig.{name} must be >= 0, got {getattr(self, name)}")
        self.generic_phrases = tuple(self.generic_phrases)
        if not self.generic_phrases:
            raise ValueError("SimulatedConfig.generic_phrases must name at least one phrase")

    @classmethod
    def clean(cls, **overrides) -> SimulatedConfig:
        """A configuration with every failure switched off and no modality gap (outputs equal the annotations, a
        crop's embedding is its name's text embedding); ``overrides`` switch single failures back on."""
        clean = dict(
            drop_prob=0.0, box_jitter=0.0, split_part_prob=0.0, merge_parts_prob=0.0, part_drop_prob=0.0,
            shadow_prob=0.0, texture_patch_prob=0.0, mask_merge_prob=0.0, mask_leak_prob=0.0, mask_hole_prob=0.0,
            boundary_noise_prob=0.0, modality_gap_cosine=0.0, angle_penalty=0.0, occlusion_penalty=0.0,
            noise_std=0.0, swap_prob=0.0, fragment_prob=0.0, track_loss_prob=0.0, boundary_error_prob=0.0,
            pixel_quality=1.0, pixel_noise_std=0.0, pixel_blur_sigma=0.0,
        )  # fmt: skip
        clean.update(overrides)
        return cls(**clean)
