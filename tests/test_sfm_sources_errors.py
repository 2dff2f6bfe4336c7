"""`opennerf poses` / `opennerf replay` sources beyond the happy paths of test_sfm_pycolmap.py: a COLMAP model written
with pycolmap from known cameras and read back through the commands' loader, the one warning that names the frames
structure from motion dropped, too few registered frames, and each malformed input (transforms.json, COLMAP model,
--sfm-max-size) as one named CLI error (exit status 2, no traceback)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from opennerf_core.scenes import SceneConfig, generate_frames
from opennerf_core.sfm import read_tum
from opennerf_core.sfm.conventions import K_to_colmap_params, c2w_to_cam_from_world
from ros2_opennerf.cli import main
from ros2_opennerf.sources import read_colmap_folder
from ros2_opennerf.sources.load import load_frames

pycolmap = pytest.importorskip("pycolmap")

SIMPLE_CAMERA = (60.0, 33.0, 25.0)
"""The second camera of the written model: SIMPLE_PINHOLE f, cx, cy in COLMAP's pixels (centres at +0.5)."""


@pytest.fixture(scope="module")
def small_frames():
    """4 frames of the demo orbit at 64x48: their poses and K are what the written model holds."""
    config = SceneConfig(num_frames=72, width=64, height=48)
    return [f for f, _ in zip(generate_frames(config)[0], range(4), strict=False)]


@pytest.fixture(scope="module")
def sfm_frames():
    """10 frames 5 degrees apart at 200x150, enough for structure from motion at their own size."""
    return [f for f, _ in zip(generate_frames(SceneConfig(num_frames=72))[0], range(10), strict=False)]


def _write_model(root, frames, text=False, unregistered=()):
    """root/images/f<i>.png and root/sparse/0: frames 0..2 on a PINHOLE camera made from their K, frame 3 on a
    SIMPLE_PINHOLE camera written in COLMAP's numbers (:data:`SIMPLE_CAMERA`); frames in ``unregistered`` have no
    pose. Returns root."""
    (root / "images").mkdir(parents=True)
    model = pycolmap.Reconstruction()
    h, w = frames[0].rgb.shape[:2]
    model.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=w, height=h, camera_id=1,
                                                      params=K_to_colmap_params(frames[0].K)))
    model.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=w, height=h, camera_id=2,
                                                      params=list(SIMPLE_CAMERA)))
    for i, f in enumerate(frames):
        Image.fromarray(f.rgb).save(root / "images" / f"f{i}.png")
        image = pycolmap.Image(name=f"f{i}.png", camera_id=1 if i < 3 else 2, image_id=i + 1)
        model.add_image_with_trivial_frame(image, c2w_to_cam_from_world(f.pose_c2w))
    for i in unregistered:
        model.deregister_frame(model.image(i + 1).frame_id)
    (root / "sparse" / "0").mkdir(parents=True)
    (model.write_text if text else model.write)(root / "sparse" / "0")
    return root


def _cli_error(capsys, argv, *expected) -> str:
    """Run the CLI, expecting a CliError: exit status 2 and one error line holding each of ``expected``."""
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if ": error:" in line]
    assert len(lines) == 1 and lines[0].startswith(f"opennerf {argv[0]}: error: "), err
    for text in expected:
        assert text in lines[0], (text, lines[0])
    return lines[0]


@pytest.mark.parametrize("text", [False, True], ids=["binary", "text"])
def test_a_colmap_model_folder_gives_back_the_poses_and_intrinsics_it_was_written_with(small_frames, tmp_path,
                                                                                       text):
    root = _write_model(tmp_path / "scene", small_frames, text=text, unregistered=(1,))
    Image.fromarray(small_frames[0].rgb).save(root / "images" / "extra.png")  # not in the model: not a frame
    loaded = load_frames(root)  # what `opennerf poses` and `opennerf replay` read a source with
    assert loaded.kind == "colmap" and loaded.poses_from == "the COLMAP model" and loaded.has_poses
    assert loaded.names == ["f0.png", "f2.png", "f3.png"]  # the registered images, sorted by name
    assert [f.stamp_ns for f in loaded.frames] == [0, 1_000_000_000, 2_000_000_000]
    for frame, i in zip(loaded.frames, (0, 2, 3), strict=True):
        np.testing.assert_array_equal(frame.rgb, small_frames[i].rgb)
        np.testing.assert_allclose(frame.pose_c2w, small_frames[i].pose_c2w, atol=1e-9)
    np.testing.assert_allclose(loaded.frames[0].K, small_frames[0].K, atol=1e-9)
    # COLMAP's principal point is half a pixel further than the project's (pixel centres at +0.5).
    f, cx, cy = SIMPLE_CAMERA
    np.testing.assert_allclose(loaded.frames[2].K, [[f, 0, cx - 0.5], [0, f, cy - 0.5], [0, 0, 1]], atol=1e-9)


def test_frames_that_cannot_register_are_named_once_in_one_warning(sfm_frames, tmp_path, capsys):
    images = tmp_path / "scene" / "images"
    images.mkdir(parents=True)
    for i, f in enumerate(sfm_frames):
        Image.fromarray(f.rgb).save(images / f"img_{i:03d}.png")
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (150, 200, 3), dtype=np.uint8)).save(images / "img_010.png")  # noise
    Image.fromarray(np.zeros((150, 200, 3), np.uint8)).save(images / "img_011.png")  # blank: no features
    out = tmp_path / "out"
    # Native size (no upsampling) and one thread: a repeatable run of a few seconds.
    code = main(["poses", str(tmp_path / "scene"), "--out", str(out), "--quiet", "--sfm-min-size", "0",
                 "--sfm-threads", "1"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    dropped = json.loads((out / "poses.json").read_text())["dropped"]
    assert {10, 11} <= set(dropped) and len(dropped) <= 3, dropped
    names = ", ".join(f"img_{i:03d}.png" for i in dropped)
    warnings = [line for line in captured.err.splitlines() if "warning" in line]
    assert warnings == [f"opennerf poses: warning: {len(dropped)} of 12 images did not register in the SfM model "
                        f"and are dropped: {names}"]
    assert f"registered {12 - len(dropped)} of 12 frames" in captured.out
    stamps, _ = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(stamps, [i for i in range(12) if i not in dropped])
    # The written model reads back as a source: the registered images only, each with a pose.
    model = read_colmap_folder(out / "colmap", image_dir=images)
    assert model.names == [f"img_{i:03d}.png" for i in range(12) if i not in dropped] and model.has_poses


def test_unrelated_images_that_register_no_model_are_one_named_error(tmp_path, capsys):
    noise = tmp_path / "noise"
    noise.mkdir()
    rng = np.random.default_rng(1)
    for i in range(5):
        Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(noise / f"{i}.png")
    expected = (str(noise), "structure from motion found no model in 5 images", "images need overlap and texture")
    _cli_error(capsys, ["poses", str(noise), "--out", str(tmp_path / "o1"), "--quiet", "--sfm-threads", "1"],
               *expected)
    assert not (tmp_path / "o1" / "trajectory.tum").exists() and not (tmp_path / "o1" / "poses.json").exists()
    _cli_error(capsys, ["replay", str(noise), "--poses", "colmap", "--out", str(tmp_path / "o2"), "--quiet",
                        "--sfm-threads", "1"], *expected)
    assert not (tmp_path / "o2" / "trajectory.tum").exists()


def _transforms(root, frames_json, raw=None):
    root.mkdir()
    _write_png(root / "a.png")
    data = {"fl_x": 40.0, "w": 32, "h": 24, "frames": frames_json}
    (root / "transforms.json").write_text(raw if raw is not None else json.dumps(data))
    return root


def _write_png(path):
    Image.fromarray(np.full((24, 32, 3), 90, np.uint8)).save(path)


EYE = np.eye(4).tolist()
TRANSFORMS_CASES = {
    "bad_json": (dict(frames_json=None, raw='{"frames": [{"file_path": "a.png",'), "cannot read transforms.json"),
    "no_transform_matrix": (dict(frames_json=[{"file_path": "a.png", "transform_matrix": EYE}, {"file_path": "a.png"}]),
                            "frames[1] needs 'file_path' and 'transform_matrix'"),
    "missing_image": (dict(frames_json=[{"file_path": "images/gone.png", "transform_matrix": EYE}]),
                      "frame images/gone.png: image"),
    "bad_matrix": (dict(frames_json=[{"file_path": "a.png", "transform_matrix": [[1, 0], [0, 1]]}]),
                   "transform_matrix: expected a finite 4x4"),
}


@pytest.mark.parametrize("case", sorted(TRANSFORMS_CASES))
def test_a_malformed_transforms_json_is_a_named_cli_error(tmp_path, capsys, case):
    kwargs, expected = TRANSFORMS_CASES[case]
    root = _transforms(tmp_path / "scene", **kwargs)
    for command in ("poses", "replay"):
        line = _cli_error(capsys, [command, str(root), "--out", str(tmp_path / command), "--quiet"],
                          str(root / "transforms.json"), expected)
    if case == "missing_image":
        assert "gone.png not found" in line


def _truncate_cameras_bin(model_dir):
    data = (model_dir / "cameras.bin").read_bytes()
    (model_dir / "cameras.bin").write_bytes(data[:-8])  # the last camera loses its last parameter


def _garbage_images_txt(model_dir):
    (model_dir / "images.txt").write_text("# an images.txt\nthis is not a COLMAP model\n")


def _zero_focal_length(model_dir):
    cameras = (model_dir / "cameras.txt").read_text().splitlines()
    fields = cameras[-1].split()  # the SIMPLE_PINHOLE camera: id model w h f cx cy
    (model_dir / "cameras.txt").write_text("\n".join([*cameras[:-1], " ".join([*fields[:4], "0", *fields[5:]])]))


def _unsupported_camera(model_dir):
    model = pycolmap.Reconstruction(model_dir)
    camera = model.camera(2)
    camera.model = "FOV"
    camera.params = [60.0, 60.0, 33.0, 25.0, 0.1]
    model.write(model_dir)


MODEL_CASES = {
    "truncated_cameras_bin": (False, _truncate_cameras_bin, "cameras.bin is 104 bytes, the 2 camera(s) it lists take "
                              "112: truncated or corrupt"),
    "garbage_images_txt": (True, _garbage_images_txt, "cannot read the COLMAP model"),
    "zero_focal_length": (True, _zero_focal_length, "COLMAP camera 2: focal lengths 0, 0 and size 64x48; expected "
                          "positive values"),
    "unsupported_camera": (False, _unsupported_camera, "COLMAP camera 2: model FOV; expected one of SIMPLE_PINHOLE, "
                           "PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV, OPENCV_FISHEYE"),
}


@pytest.mark.parametrize("case", sorted(MODEL_CASES))
def test_a_corrupt_colmap_model_is_a_named_cli_error(small_frames, tmp_path, capsys, case):
    text, damage, expected = MODEL_CASES[case]
    root = _write_model(tmp_path / "scene", small_frames, text=text)
    damage(root / "sparse" / "0")
    model_dir = str(root / "sparse" / "0")
    for command in ("poses", "replay"):
        _cli_error(capsys, [command, str(root), "--out", str(tmp_path / command), "--quiet"], model_dir, expected)
    # The same model given to --poses colmap:DIR for a folder of its images.
    _cli_error(capsys, ["replay", str(root / "images"), "--poses", f"colmap:{root}", "--out", str(tmp_path / "r2"),
                        "--quiet"], str(root / "images"), model_dir, expected)


def test_a_colmap_model_without_its_images_is_a_named_cli_error(small_frames, tmp_path, capsys):
    root = _write_model(tmp_path / "scene", small_frames)
    (root / "images" / "f2.png").unlink()
    for command in ("poses", "replay"):
        _cli_error(capsys, [command, str(root), "--out", str(tmp_path / command), "--quiet"], str(root),
                   f"image f2.png of the model is not in {root / 'images'}")
    shutil.rmtree(root / "images")
    for command in ("poses", "replay"):
        _cli_error(capsys, [command, str(root), "--out", str(tmp_path / command), "--quiet"], str(root),
                   "no images/ folder beside the COLMAP model")


@pytest.mark.parametrize("size", ["0", "-5", "63"])
def test_an_invalid_sfm_max_size_is_a_named_cli_error(small_frames, tmp_path, capsys, size):
    root = _write_model(tmp_path / "scene", small_frames)
    expected = f"--sfm-max-size: sfm_max_size must be at least 64 pixels, got {size}"
    _cli_error(capsys, ["poses", str(root), "--out", str(tmp_path / "o1"), "--sfm-max-size", size], expected)
    _cli_error(capsys, ["replay", str(root), "--poses", "colmap", "--out", str(tmp_path / "o2"), "--quiet",
                        "--sfm-max-size", size], expected)
    assert not (tmp_path / "o1").exists()  # refused before anything was read or written
