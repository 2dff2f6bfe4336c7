"""Held-out image quality: PSNR, SSIM and depth AbsRel against hand-computed references, and ``replay --eval``
writing them under "views" of metrics.json (with depth; without it, no depth error)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from opennerf_core.image_quality import depth_abs_rel, format_view_quality, mean_view_quality, psnr, ssim
from ros2_opennerf import cli

pytestmark = pytest.mark.usefixtures("torch_one_thread")

C1, C2 = 0.01**2, 0.03**2
"""SSIM's stabilisers for colours in [0, 1] (K1 = 0.01, K2 = 0.03)."""


def test_psnr_of_a_known_error():
    reference = np.full((4, 5, 3), 100, np.uint8)
    rendered = reference.copy()
    rendered[0, 0, 0] = 110  # one value off by 10 of 60 values: MSE = (10/255)^2 / 60
    mse = (10 / 255) ** 2 / 60
    assert psnr(rendered, reference) == pytest.approx(10 * np.log10(1 / mse), abs=1e-9)
    # Floats in [0, 1] are the same colours.
    assert psnr(rendered / 255.0, reference / 255.0) == pytest.approx(10 * np.log10(1 / mse), abs=1e-9)
    assert psnr(reference, reference) == float("inf")


def test_ssim_of_constant_images_is_the_luminance_term():
    # No variance: SSIM = (2 a b + C1) / (a^2 + b^2 + C1) in every window.
    a, b = 0.2, 0.6
    x = np.full((12, 12, 3), a)
    y = np.full((12, 12, 3), b)
    assert ssim(x, y) == pytest.approx((2 * a * b + C1) / (a * a + b * b + C1), rel=1e-9)
    assert ssim(x, x) == pytest.approx(1.0)


def test_ssim_of_one_window_by_hand():
    # An 11x11 image is exactly one 11x11 Gaussian window (sigma 1.5, 5 pixels either side): the reported SSIM is
    # the formula with Gaussian-weighted means, variances and covariance over the whole image, per channel.
    rng = np.random.default_rng(3)
    x = rng.random((11, 11, 3))
    y = np.clip(0.7 * x + 0.2 * rng.random((11, 11, 3)), 0, 1)
    g = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5**2))
    w = np.outer(g, g)
    w /= w.sum()
    expected = []
    for c in range(3):
        xc, yc = x[..., c], y[..., c]
        mx, my = (w * xc).sum(), (w * yc).sum()
        vx, vy = (w * xc * xc).sum() - mx * mx, (w * yc * yc).sum() - my * my
        cxy = (w * xc * yc).sum() - mx * my
        expected.append(((2 * mx * my + C1) * (2 * cxy + C2)) / ((mx * mx + my * my + C1) * (vx + vy + C2)))
    assert ssim(x, y) == pytest.approx(float(np.mean(expected)), rel=1e-6)
    assert ssim(x, y) < 0.99


def test_depth_abs_rel_skips_invalid_reference_pixels():
    reference = np.array([[1.0, 2.0], [0.0, np.nan]])
    rendered = np.array([[1.5, 1.0], [7.0, 3.0]])
    assert depth_abs_rel(rendered, reference) == pytest.approx((0.5 / 1.0 + 1.0 / 2.0) / 2)
    assert np.isnan(depth_abs_rel(rendered, np.zeros((2, 2))))


def test_bad_inputs_name_what_was_expected():
    with pytest.raises(ValueError, match=r"differ in size"):
        psnr(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\[H, W, 3\] colour image"):
        ssim(np.zeros((8, 8)), np.zeros((8, 8)))
    with pytest.raises(ValueError, match="at least 7x7"):
        ssim(np.zeros((5, 8, 3)), np.zeros((5, 8, 3)))
    with pytest.raises(ValueError, match="uint8 .* or float"):
        psnr(np.zeros((4, 4, 3), np.int32), np.zeros((4, 4, 3), np.int32))
    with pytest.raises(ValueError, match="reference depth"):
        depth_abs_rel(np.zeros((2, 2)), np.zeros((2, 3)))


def test_means_over_views_keep_the_per_view_scores():
    views = [{"index": 0, "psnr": 20.0, "ssim": 0.5, "depth_abs_rel": 0.1},
             {"index": 8, "psnr": 30.0, "ssim": 0.7, "depth_abs_rel": float("nan")}]
    summary = mean_view_quality(views)
    assert summary["psnr"] == pytest.approx(25.0) and summary["ssim"] == pytest.approx(0.6)
    assert summary["depth_abs_rel"] == pytest.approx(0.1)  # the view without valid depth is left out
    assert summary["per_view"] == views
    assert "PSNR 25.00 dB, SSIM 0.600, depth AbsRel 0.100" in format_view_quality(summary)
    assert "depth" not in mean_view_quality([{"psnr": 1.0, "ssim": 0.1}])


def _replay(capsys, bag, out, *extra):
    rc = cli.main(["replay", str(bag), "--iters", "3", "--eval", "--quiet", "--out", str(out), *extra])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-2000:]
    return captured.out, json.loads((out / "metrics.json").read_text())


@pytest.mark.parametrize("depth", [True, False], ids=["with-depth", "without-depth"])
def test_replay_eval_writes_view_quality(tmp_path, capsys, depth):
    bag = tmp_path / "scene.mcap"
    args = ["make-scene", str(bag), "--frames", "17", "--size", "48x36", "--quiet"]
    assert cli.main(args if depth else [*args, "--no-depth"]) == 0
    capsys.readouterr()
    stdout, metrics = _replay(capsys, bag, tmp_path / "out")
    views = metrics["views"]
    per_view = views["per_view"]
    assert [v["index"] for v in per_view] == [0, 8, 16]  # every 8th frame is held out
    for v in per_view:
        assert 0 < v["psnr"] < 60 and -1 <= v["ssim"] <= 1
        assert ("depth_abs_rel" in v) == depth
        # The rendered colour written beside the metrics is what was scored.
        assert (tmp_path / "out" / "images" / f"view{v['index']:04d}_rgb_rendered.png").is_file()
    assert views["psnr"] == pytest.approx(np.mean([v["psnr"] for v in per_view]))
    assert views["ssim"] == pytest.approx(np.mean([v["ssim"] for v in per_view]))
    if depth:
        assert views["depth_abs_rel"] == pytest.approx(np.mean([v["depth_abs_rel"] for v in per_view]))
        assert 0 < views["depth_abs_rel"] < 1
    else:
        assert "depth_abs_rel" not in views
    line = next(s for s in stdout.splitlines() if s.startswith("held-out image quality over 3 views"))
    assert f"PSNR {views['psnr']:.2f} dB" in line and ("depth AbsRel" in line) == depth
