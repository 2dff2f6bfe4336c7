"""Whether an estimated camera's lens coefficients are kept: only where the images show the lens.

Without intrinsics the mapper estimates one shared camera with a lens (``SfmOptions.camera_model``, SIMPLE_RADIAL
by default, as COLMAP does). Where the images cannot tell the lens from the focal length and the structure (small
images, a narrow view: on the demo's 200x150 renders a lens of k1 = -0.1 fits as well as a pinhole, 0.254 against
0.257 px, and the estimated k1 ranged from -0.07 to -0.33 between runs), a lens would only bend the frames by a
guess. So the model is bundle-adjusted once more as a pinhole (coefficients 0, focal length refined), and the lens
is kept only when it explains the observations clearly better: a mean reprojection error at most
``SfmOptions.lens_max_error_ratio`` (0.9) of the pinhole's. On openMVG's Sceaux Castle (11 photographs, 2832x2128)
the lens (k = -0.16) gives 0.69 px against the re-adjusted pinhole's 1.55 px, and a focal length 2.3 % from the
dataset's calibration against 5.6 % (a pinhole model mapped on its own: 1.15 px, 6.5 %). Measured with `opennerf
poses` on the folder (2026-12-25), not by a bench; the demo figures come from ``tests/test_sfm_lens.py``'s scene at
36 frames (a probe) and 24 (the test).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LensChoice:
    """What :func:`choose_lens` decided."""

    kept: bool
    """The lens coefficients were kept (False: the pinhole model is used)."""
    lens_error_px: float
    """Mean reprojection error of the model with its lens."""
    pinhole_error_px: float
    """Mean reprojection error of the same model bundle-adjusted as a pinhole."""

    def line(self) -> str:
        what = "kept" if self.kept else "not kept (a pinhole explains the images as well)"
        return (f"lens coefficients {what}: reprojection error {self.lens_error_px:.3f} px with the lens, "
                f"{self.pinhole_error_px:.3f} px as a pinhole")


def has_lens_coefficients(reconstruction) -> bool:
    """Some camera of ``reconstruction`` has non-zero lens coefficients."""
    return any(any(cam.params[i] != 0.0 for i in cam.extra_params_idxs()) for cam in reconstruction.cameras.values())


def as_pinhole(reconstruction):
    """A copy of ``reconstruction`` with every lens coefficient 0, bundle-adjusted (poses, points, focal lengths;
    principal points fixed) so the pinhole camera gets its best fit."""
    import pycolmap

    pinhole = pycolmap.Reconstruction(reconstruction)
    for camera in pinhole.cameras.values():
        params = list(camera.params)
        for i in camera.extra_params_idxs():
            params[i] = 0.0
        camera.params = params
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_extra_params = False
    options.refine_focal_length = True
    options.refine_principal_point = False
    for _ in range(2):  # the second pass settles what the first moved (points far from their new projection)
        pycolmap.bundle_adjustment(pinhole, options)
    return pinhole


def choose_lens(reconstruction, max_error_ratio: float):
    """(the reconstruction to use, :class:`LensChoice`): ``reconstruction`` itself when its lens lowers the mean
    reprojection error to at most ``max_error_ratio`` of the pinhole's, else :func:`as_pinhole`'s copy."""
    pinhole = as_pinhole(reconstruction)
    for model in (reconstruction, pinhole):  # the points' stored errors, as of the current cameras and poses
        model.update_point_3d_errors()
    lens_error = float(reconstruction.compute_mean_reprojection_error())
    pinhole_error = float(pinhole.compute_mean_reprojection_error())
    kept = lens_error <= max_error_ratio * pinhole_error
    return (reconstruction if kept else pinhole), LensChoice(kept, lens_error, pinhole_error)
