"""How close a rendered view is to the recorded one: PSNR and SSIM of the colour, AbsRel of the depth.

SSIM is scikit-image's ``structural_similarity`` with the settings of Wang et al. (2004) that NeRF papers and
nerfstudio (torchmetrics) report: an 11x11 Gaussian window with sigma 1.5, population covariances, K1 = 0.01,
K2 = 0.03, on colours in [0, 1], averaged over the three channels.
"""

from __future__ import annotations

import numpy as np

SSIM_SIGMA = 1.5
"""Gaussian window's standard deviation in pixels (scikit-image truncates it at 3.5 sigma: an 11x11 window)."""


def _as_unit_rgb(image: np.ndarray, name: str) -> np.ndarray:
    """[H, W, 3] uint8 (0..255) or float (0..1) -> float64 in [0, 1]."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name}: expected an [H, W, 3] colour image, got shape {list(a.shape)}")
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name}: expected uint8 (0..255) or float (0..1) colours, got {a.dtype}")
    return a.astype(np.float64)


def _pair(rendered: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = _as_unit_rgb(rendered, "rendered"), _as_unit_rgb(reference, "reference")
    if x.shape != y.shape:
        raise ValueError(f"rendered image {list(x.shape)} and reference {list(y.shape)} differ in size")
    return x, y


def psnr(rendered: np.ndarray, reference: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB over all pixels and channels (peak 1 on [0, 1] colours; inf when equal)."""
    from skimage.metrics import peak_signal_noise_ratio

    x, y = _pair(rendered, reference)
    if np.array_equal(x, y):
        return float("inf")
    return float(peak_signal_noise_ratio(y, x, data_range=1.0))


def ssim(rendered: np.ndarray, reference: np.ndarray) -> float:
    """Mean structural similarity (Wang et al. 2004 settings, see the module docstring); images of at least 7x7."""
    from skimage.metrics import structural_similarity

    x, y = _pair(rendered, reference)
    if min(x.shape[:2]) < 7:
        raise ValueError(f"SSIM needs images of at least 7x7 pixels, got {x.shape[1]}x{x.shape[0]}")
    return float(structural_similarity(y, x, data_range=1.0, channel_axis=2, gaussian_weights=True,
                                       sigma=SSIM_SIGMA, use_sample_covariance=False))


def depth_abs_rel(rendered: np.ndarray, reference: np.ndarray) -> float:
    """Mean of |rendered - reference| / reference over the pixels with valid reference depth (finite, > 0);
    NaN when there is none. Depths [H, W] in the same unit (z along the optical axis)."""
    d, g = np.asarray(rendered, np.float64), np.asarray(reference, np.float64)
    if d.shape != g.shape:
        raise ValueError(f"rendered depth {list(d.shape)} and reference depth {list(g.shape)} differ in size")
    valid = np.isfinite(g) & (g > 0) & np.isfinite(d)
    if not valid.any():
        return float("nan")
    return float(np.mean(np.abs(d[valid] - g[valid]) / g[valid]))


def view_quality(rendered: dict[str, np.ndarray], rgb: np.ndarray, depth: np.ndarray | None) -> dict[str, float]:
    """Scores of one rendered view (``Engine.render_view``'s dict: rgb, depth) against its recording."""
    out = {"psnr": psnr(rendered["rgb"], rgb), "ssim": ssim(rendered["rgb"], rgb)}
    if depth is not None:
        out["depth_abs_rel"] = depth_abs_rel(rendered["depth"], depth)
    return out


def mean_view_quality(per_view: list[dict]) -> dict:
    """``{"psnr", "ssim", "depth_abs_rel" (where views have depth), "per_view": [...]}``: means over the views.

    The mean PSNR is the mean of the views' PSNRs (as nerfstudio and the NeRF papers report it). Values that are not
    finite (a view rendered exactly, inf dB; a view without valid depth, NaN) stay in ``per_view`` only."""
    out: dict = {}
    for key in ("psnr", "ssim", "depth_abs_rel"):
        values = [v[key] for v in per_view if key in v and np.isfinite(v[key])]
        if values:
            out[key] = float(np.mean(values))
    out["per_view"] = per_view
    return out


def format_view_quality(views: dict) -> str:
    """One line for the printed table: mean PSNR, SSIM and (when present) depth AbsRel over N views."""
    n = len(views.get("per_view", []))
    parts = [f"PSNR {views['psnr']:.2f} dB" if "psnr" in views else "PSNR -",
             f"SSIM {views['ssim']:.3f}" if "ssim" in views else "SSIM -"]
    if "depth_abs_rel" in views:
        parts.append(f"depth AbsRel {views['depth_abs_rel']:.3f}")
    return f"held-out image quality over {n} views: " + ", ".join(parts)
