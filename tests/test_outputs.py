"""What a person looks at: PLY clouds, PNG heat maps and overlays, written atomically."""

import json
import os

import numpy as np
import pytest
from PIL import Image

from opennerf_core.outputs import (
    atomic_write_bytes,
    heatmap,
    overlay,
    read_ply,
    safe_name,
    write_json,
    write_ply,
    write_png,
)


@pytest.mark.parametrize("n", [0, 1, 257])
def test_ply_round_trip(tmp_path, n):
    rng = np.random.default_rng(n)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    rel = rng.normal(size=n).astype(np.float32)
    path = tmp_path / "sub" / "cloud.ply"
    write_ply(path, xyz, rgb, rel)
    back = read_ply(path)
    np.testing.assert_array_equal(back["xyz"], xyz)
    np.testing.assert_array_equal(back["rgb"], rgb)
    np.testing.assert_array_equal(back["relevancy"], rel)
    raw = path.read_bytes()
    header = raw[: raw.index(b"end_header\n")].decode("ascii")
    assert header.startswith("ply\nformat binary_little_endian 1.0\n")
    assert f"element vertex {n}\n" in header and "property float relevancy" in header
    assert len(raw) - len(header) - len("end_header\n") == n * (3 * 4 + 3 + 4)  # packed, no padding


def test_ply_accepts_float64_points(tmp_path):
    xyz = np.array([[1.0, 2.0, 3.0]])
    write_ply(tmp_path / "c.ply", xyz, np.array([[1, 2, 3]]), np.array([0.5]))
    back = read_ply(tmp_path / "c.ply")
    np.testing.assert_allclose(back["xyz"], xyz)
    assert back["relevancy"][0] == pytest.approx(0.5)


def test_atomic_write_replaces_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "out.bin"
    atomic_write_bytes(path, b"first")
    atomic_write_bytes(path, b"second")
    assert path.read_bytes() == b"second"
    assert os.listdir(tmp_path) == ["out.bin"]


def test_atomic_write_error_keeps_the_old_file_and_no_temp_file(tmp_path):
    path = tmp_path / "out.bin"
    atomic_write_bytes(path, b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")  # fails while writing the temporary file
    assert path.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["out.bin"]


def test_atomic_write_error_on_rename_leaves_no_temp_file(tmp_path, monkeypatch):
    def fail(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk on fire"):
        atomic_write_bytes(tmp_path / "x.bin", b"data")
    assert os.listdir(tmp_path) == []


def test_heatmap_shape_range_and_nan():
    v = np.linspace(0, 1, 20 * 30).reshape(20, 30)
    v[0, 0] = np.nan
    img = heatmap(v)
    assert img.shape == (20, 30, 3) and img.dtype == np.uint8
    assert img[0, 0].tolist() == [0, 0, 0]
    assert not np.array_equal(img[1, 0], img[-1, -1])  # low and high differ
    # Explicit limits: everything at or below vmin maps to the first colour.
    flat = heatmap(np.full((4, 4), -5.0), vmin=0.0, vmax=1.0)
    assert np.all(flat == flat[0, 0])
    assert heatmap(np.full((3, 3), np.nan)).sum() == 0  # all NaN: black, no warning


def test_overlay_blends_above_threshold_only():
    rgb = np.full((10, 12, 3), 100, np.uint8)
    v = np.zeros((10, 12))
    v[:, 6:] = 1.0
    out = overlay(rgb, v, threshold=0.5)
    assert out.shape == (10, 12, 3) and out.dtype == np.uint8
    assert np.array_equal(out[:, :6], rgb[:, :6])
    assert not np.array_equal(out[:, 6:], rgb[:, 6:])
    assert not np.array_equal(overlay(rgb, v)[:, :6], rgb[:, :6])  # no threshold: blended everywhere
    v_nan = v.copy()
    v_nan[:, 6] = np.nan
    assert np.array_equal(overlay(rgb, v_nan, threshold=0.5)[:, 6], rgb[:, 6])  # NaN is never above
    with pytest.raises(ValueError, match="differ in size"):
        overlay(rgb, np.zeros((5, 5)))


def test_png_and_json_round_trip(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (7, 9, 3)).astype(np.uint8)
    write_png(tmp_path / "a" / "img.png", img)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "a" / "img.png")), img)
    write_json(tmp_path / "m.json", {"queries": {"mug": {"auprc": 0.5}}})
    assert json.loads((tmp_path / "m.json").read_text()) == {"queries": {"mug": {"auprc": 0.5}}}


def test_safe_name():
    assert safe_name("Coffee cup!") == "coffee_cup"
    assert safe_name("  ") == "query"
    assert safe_name("../../etc/passwd") == "etc_passwd"
    assert len(safe_name("x" * 200)) == 60
