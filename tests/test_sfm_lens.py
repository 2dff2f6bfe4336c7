"""Cameras with a lens in structure from motion: COLMAP's lens models as CameraInfo's (checked against OpenCV's own
projection), the decision whether an estimated lens is kept, SfM on small images keeping none, and models with a
distorted camera (a user's, or one written by ``opennerf poses``) read back with their frames undistorted."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image

import msg_adapters
from opennerf_core.scene import SceneConfig, generate_frames
from opennerf_core.sfm import SfmOptions
from opennerf_core.sfm.conventions import (
    COLMAP_PIXEL_OFFSET,
    c2w_to_cam_from_world,
    colmap_camera_distortion,
    colmap_camera_to_K,
)
from ros2_opennerf.sources.load import load_frames, posed_by_sfm

pycolmap = pytest.importorskip("pycolmap")

CAMERAS = {
    "SIMPLE_RADIAL": [60.0, 33.0, 25.0, -0.12],
    "RADIAL": [60.0, 33.0, 25.0, -0.12, 0.03],
    "OPENCV": [60.0, 62.0, 33.0, 25.0, -0.12, 0.03, 0.002, -0.001],
    "FULL_OPENCV": [60.0, 62.0, 33.0, 25.0, -0.12, 0.03, 0.002, -0.001, 0.01, 0.02, -0.01, 0.005],
    "OPENCV_FISHEYE": [60.0, 62.0, 33.0, 25.0, 0.05, -0.01, 0.002, -0.001],
}


@pytest.mark.parametrize("model", sorted(CAMERAS))
def test_each_colmap_lens_projects_as_opencv_does_with_its_camera_info_model(model):
    """A 3D point through COLMAP's camera (pycolmap) and through OpenCV with the converted K and D lands on the same
    pixel, once COLMAP's half-pixel offset is taken off (to 1e-6 px)."""
    camera = pycolmap.Camera(model=model, width=64, height=48, params=CAMERAS[model])
    K = colmap_camera_to_K(camera)
    ros_model, D = colmap_camera_distortion(camera)
    assert ros_model == {"OPENCV_FISHEYE": "equidistant", "FULL_OPENCV": "rational_polynomial"}.get(model, "plumb_bob")
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-0.4, 0.4, (50, 2)), rng.uniform(1.0, 2.0, 50)])
    colmap_uv = np.asarray(camera.img_from_cam(points)) - COLMAP_PIXEL_OFFSET
    zero = np.zeros(3)
    if ros_model == "equidistant":
        cv_uv = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), zero, zero, K, D)[0].reshape(-1, 2)
    else:
        cv_uv = cv2.projectPoints(points, zero, zero, K, D)[0].reshape(-1, 2)
    np.testing.assert_allclose(colmap_uv, cv_uv, atol=1e-6)
    # and msg_adapters' CameraModel takes the converted lens as it takes a CameraInfo's
    assert msg_adapters.CameraModel(K=K, width=64, height=48, distortion_model=ros_model, D=D).is_distorted


def test_pinhole_cameras_and_lenses_without_coefficients_have_no_distortion():
    for model, params in (("PINHOLE", [60.0, 62.0, 33.0, 25.0]), ("SIMPLE_PINHOLE", [60.0, 33.0, 25.0]),
                          ("SIMPLE_RADIAL", [60.0, 33.0, 25.0, 0.0])):
        assert colmap_camera_distortion(pycolmap.Camera(model=model, width=64, height=48, params=params)) is None


def _distorted_orbit(n: int, k: float):
    """``n`` demo frames 5 degrees apart at 200x150 as a lens with radial coefficient ``k`` would have seen them:
    each pinhole render distorted by OpenCV (the inverse of the undistortion the pipeline applies)."""
    frames = [f for f, _ in zip(generate_frames(SceneConfig(num_frames=72))[0], range(n), strict=False)]
    K = frames[0].K
    D = np.array([k, 0.0, 0.0, 0.0, 0.0])
    h, w = frames[0].rgb.shape[:2]
    # where each distorted pixel looks in the pinhole image: undistort the distorted pixel grid
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    grid = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
    pinhole = cv2.undistortPoints(grid, K, D, P=K, criteria=(3, 100, 1e-10)).reshape(h, w, 2).astype(np.float32)
    distorted = [cv2.remap(f.rgb, pinhole[..., 0], pinhole[..., 1], cv2.INTER_LINEAR) for f in frames]
    return frames, distorted, K, D


def _observed_model(k: float, noise_px: float = 0.3, seed: int = 0):
    """A reconstruction of 8 cameras of a 640x480 SIMPLE_RADIAL lens with coefficient ``k`` around 400 points: each
    point observed in every view where it projects into the image, with Gaussian noise of ``noise_px``; cameras,
    poses and points start at the truth."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    model = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, camera_id=1,
                             params=[400.0, 320.0, 240.0, k])
    model.add_camera_with_trivial_rig(camera)
    points = rng.uniform([-1.5, -1.0, -0.5], [1.5, 1.0, 0.5], (400, 3))
    tracks = [[] for _ in points]
    for i in range(8):
        angle = np.radians(-20 + 40 * i / 7)
        center = np.array([3.0 * np.sin(angle), 0.3 * (i % 2), -3.0 * np.cos(angle)])
        R_wc = Rotation.from_rotvec([0.0, -angle, 0.0]).as_matrix()  # looks at the origin
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R_wc, center
        cam_points = (points - center) @ R_wc
        uv = np.asarray(camera.img_from_cam(cam_points)) + rng.normal(0, noise_px, (len(points), 2))
        seen = (cam_points[:, 2] > 0.1) & (uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480)
        keypoints = uv[seen]
        model.add_image_with_trivial_frame(pycolmap.Image(name=f"v{i}.png", keypoints=keypoints, camera_id=1,
                                                          image_id=i + 1), c2w_to_cam_from_world(c2w))
        for j, point in enumerate(np.flatnonzero(seen)):
            tracks[point].append(pycolmap.TrackElement(i + 1, j))
    for xyz, elements in zip(points, tracks, strict=True):
        if len(elements) >= 2:
            model.add_point3D(xyz, pycolmap.Track(elements))
    return model


def test_a_lens_is_kept_only_where_the_images_show_it():
    """The decision of :mod:`opennerf_core.sfm.lens`: observations of a wide 640x480 lens with k = -0.2 are far
    better explained with the lens than by the best pinhole (kept); of a pinhole camera, not (the coefficient is
    dropped and the pinhole model, bundle-adjusted, is used)."""
    from opennerf_core.sfm.lens import choose_lens, has_lens_coefficients

    model = _observed_model(-0.2)
    chosen, choice = choose_lens(model, 0.9)
    assert choice.kept and chosen is model, choice
    assert choice.lens_error_px < 0.45 and choice.lens_error_px < 0.75 * choice.pinhole_error_px, choice  # noise 0.3

    model = _observed_model(0.0)
    for camera in model.cameras.values():  # the mapper's estimate: a small spurious coefficient
        camera.params = [400.0, 320.0, 240.0, 0.01]
    pycolmap.bundle_adjustment(model)
    chosen, choice = choose_lens(model, 0.9)
    assert not choice.kept and not has_lens_coefficients(chosen), choice
    assert chosen.compute_mean_reprojection_error() < 0.5
    assert "not kept" in choice.line()


def test_sfm_on_small_images_keeps_no_lens_it_cannot_see(tmp_path):
    """24 demo frames at 200x150 seen through a lens of k1 = -0.1, in an image folder (no intrinsics): at this size
    the estimated camera's lens fits no better than a pinhole, so SfM keeps the pinhole and the frames are used as
    they are (no guessed undistortion)."""
    frames, distorted, K, D = _distorted_orbit(24, -0.1)
    folder = tmp_path / "images"
    folder.mkdir()
    for i, rgb in enumerate(distorted):
        Image.fromarray(rgb).save(folder / f"{i:03d}.png")
    loaded = load_frames(tmp_path)
    posed = posed_by_sfm(loaded, SfmOptions(num_threads=1, matching="sequential"), workdir=tmp_path / "work",
                         model_dir=tmp_path / "model", progress=False)
    assert len(posed.frames) == 24
    lens = posed.sfm.lens
    assert lens is not None and not lens.kept and lens.lens_error_px > 0.9 * lens.pinhole_error_px, lens
    assert posed.sfm.distortion == [None] * 24
    np.testing.assert_array_equal(posed.frames[3].rgb, distorted[3])
    assert abs(posed.frames[0].K[0, 0] - K[0, 0]) / K[0, 0] < 0.05


def test_a_colmap_model_with_a_distorted_camera_is_read_undistorted(tmp_path):
    """A COLMAP model (e.g. from COLMAP's GUI) whose camera is OPENCV: its frames come back undistorted by OpenCV
    with that lens and the camera's pinhole K."""
    frames, distorted, K, D = _distorted_orbit(3, -0.1)
    root = tmp_path / "scene"
    (root / "images").mkdir(parents=True)
    model = pycolmap.Reconstruction()
    params = [K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET, D[0], 0.0, 0.0, 0.0]
    model.add_camera_with_trivial_rig(pycolmap.Camera(model="OPENCV", width=200, height=150, camera_id=1,
                                                      params=params))
    for i, (f, rgb) in enumerate(zip(frames, distorted, strict=True)):
        Image.fromarray(rgb).save(root / "images" / f"f{i}.png")
        model.add_image_with_trivial_frame(pycolmap.Image(name=f"f{i}.png", camera_id=1, image_id=i + 1),
                                           c2w_to_cam_from_world(f.pose_c2w))
    (root / "sparse" / "0").mkdir(parents=True)
    model.write(root / "sparse" / "0")
    loaded = load_frames(root)
    assert len(loaded.frames) == 3
    # the files are not the images the frames hold: structure from motion (--poses colmap) must read the frames
    assert loaded.image_paths is None
    np.testing.assert_allclose(loaded.frames[0].K, K, atol=1e-9)
    expected = cv2.remap(distorted[1], *cv2.initUndistortRectifyMap(K, D, np.eye(3), K, (200, 150), cv2.CV_32FC1),
                         cv2.INTER_LINEAR)
    # image_proc's fixed-point bilinear remap (1/32 px) against OpenCV's float map: a grey level or two, a few more
    # on the sharpest edges
    diff = np.abs(loaded.frames[1].rgb.astype(int) - expected.astype(int))
    assert diff.mean() < 0.5 and np.percentile(diff, 99) <= 2 and diff.max() <= 8, (diff.mean(), diff.max())
