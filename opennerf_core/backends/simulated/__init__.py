"""The "simulated" 2D backend: annotation images stand in for the detector, SAM, CLIP, LSeg and the tracker.

It is driven by a frame's ground-truth id images (``frame.gt_objects``, ``frame.gt_parts``), its RGB (mean colours,
for leaks) and the scene's names (:class:`~opennerf_core.types.SceneLabels`, handed over with ``set_labels``), and it
reproduces, each behind a knob of :class:`SimulatedConfig` (all listed in docs/SIMULATOR.md), the failures that
Open-NeRF's integrate-and-distill exists for and those that real models make:

- ``proposer``: proposals missing in some views, jittered boxes, granularity that changes between views (a part
  proposed instead of its object, parts merged into their object, part boxes missing);
- ``spurious``: masks of no object (cast shadows, texture patches), recognised as meaningless crops;
- ``masks`` and ``mask_failures``: masks restricted to their prompt box, merged with a touching object, leaking into
  a touching region of similar colour, with holes, with boundaries displaced by up to a few pixels;
- ``encoder``: crop embeddings that drift towards a distractor when the object is occluded, seen from its "poorly
  recognised" side (a per-object pseudo-random front direction) or mixed with another object in the crop; the
  distractor is drawn by text similarity (similar things are confused more); image embeddings sit apart from text
  embeddings by a constant modality offset (cosine ~0.3 to their own name, as CLIP's);
- ``tracker``: tracks that swap ids, fragment into fresh ids for a stretch of frames, get lost, and mislabel
  boundary pixels;
- ``pixels``: coarse, blurred, noisy per-pixel features (LSeg-like), in the image modality too.

``world`` holds what they share (config, labels, text encoder, the per-frame analysis), ``config`` the knobs.

The embedding space is all-MiniLM-L6-v2's (:class:`~opennerf_core.backends.minilm.MiniLMTextEncoder`): the semantic
part of a region's embedding is the text embedding of its name, so language queries score against it meaningfully.

The viewing-angle and occlusion effects need the scene's 3D: the frame's ground-truth depth (``frame.gt_depth``, the
annotation topic ``/opennerf/gt/depth`` that ``make-scene --no-depth`` writes in place of the depth camera's), else
its sensor depth. A frame with neither gets no viewing-angle or occlusion effects (the other failures still apply),
so a bag without any depth would be simulated more kindly than real models treat it.

Determinism: randomness is seeded per (``seed``, ``frame.index``, what is drawn, which region or box): the same frame
gives the same output whatever else was processed before, and raising a probability knob only adds failures (each
failure draws its uniforms from its own stream, first the one compared with its probability, so they do not move).
"""

from opennerf_core.backends.simulated.backend import make_simulated_backend
from opennerf_core.backends.simulated.config import SimulatedConfig
from opennerf_core.backends.simulated.encoder import MaskReport, SimulatedImageEncoder, apply_modality_gap
from opennerf_core.backends.simulated.masks import SimulatedMaskGenerator
from opennerf_core.backends.simulated.pixels import SimulatedPixelFeatures
from opennerf_core.backends.simulated.proposer import SimulatedRegionProposer
from opennerf_core.backends.simulated.tracker import SimulatedTracker
from opennerf_core.backends.simulated.world import BACKEND_NAME, FRESH_TRACK_BASE, Patch, Region

__all__ = [
    "BACKEND_NAME",
    "FRESH_TRACK_BASE",
    "MaskReport",
    "Patch",
    "Region",
    "SimulatedConfig",
    "SimulatedImageEncoder",
    "SimulatedMaskGenerator",
    "SimulatedPixelFeatures",
    "SimulatedRegionProposer",
    "SimulatedTracker",
    "apply_modality_gap",
    "make_simulated_backend",
]
