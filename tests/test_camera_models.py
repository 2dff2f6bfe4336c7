"""Camera models through OpenCV: every distortion model against cv2.undistortPoints, rectification with a rotating R
and a new camera matrix P, the maps built once per calibration, and the frame a rectified camera produces."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import msg_adapters as ma
from opennerf_core.geometry import project_points
from ros2_opennerf.frames import FrameAssembler

W, H = 160, 120
K = np.array([[130.0, 0.0, 81.3], [0.0, 128.0, 58.6], [0.0, 0.0, 1.0]])
MODELS = {
    "plumb_bob": [-0.28, 0.09, 0.0012, -0.0009, -0.01],
    "rational_polynomial": [-0.2, 0.05, 0.0005, -0.0003, 0.0, 0.1, 0.02, 0.0],
    "equidistant": [0.04, -0.01, 0.003, -0.001],
}
R_TILT = Rotation.from_euler("xyz", [2.0, -3.0, 1.5], degrees=True).as_matrix()
P_NEW = np.array([[120.0, 0.0, 79.5, 0.0], [0.0, 120.0, 60.2, 0.0], [0.0, 0.0, 1.0, 0.0]])
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def camera(model: str, R=None, P=None) -> ma.CameraModel:
    return ma.CameraModel(K=K, width=W, height=H, distortion_model=model, D=MODELS[model], R=R, P=P)


def opencv_undistort(uv: np.ndarray, cam: ma.CameraModel) -> np.ndarray:
    """The reference: OpenCV's point undistortion with the camera's R and P (iterated to convergence)."""
    src = uv.reshape(-1, 1, 2).astype(np.float64)
    if cam.distortion_model == "equidistant":
        return cv2.fisheye.undistortPoints(src, cam.K, cam.D, R=cam.R, P=cam.new_K, criteria=CRITERIA).reshape(-1, 2)
    return cv2.undistortPoints(src, cam.K, cam.D, R=cam.R, P=cam.new_K, criteria=CRITERIA).reshape(-1, 2)


def blob_image(centres: np.ndarray, sigma: float = 1.2) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.zeros((H, W))
    for cu, cv in centres:
        img += np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma**2))
    return img


def centroid(img: np.ndarray, near: np.ndarray, radius: int = 5) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W]
    w = np.nan_to_num(img.astype(np.float64)) * ((np.abs(u - near[0]) <= radius) & (np.abs(v - near[1]) <= radius))
    return np.array([(w * u).sum(), (w * v).sum()]) / w.sum()


@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("rectified", [False, True], ids=["K", "R+P"])
def test_points_agree_with_cv2_undistort_points(model, rectified):
    cam = camera(model, R_TILT, P_NEW) if rectified else camera(model)
    rng = np.random.default_rng(len(model))
    raw = rng.uniform([5, 5], [W - 5, H - 5], (200, 2))
    np.testing.assert_allclose(ma.undistort_points(raw, cam), opencv_undistort(raw, cam), atol=1e-6)
    # distort_points (OpenCV's forward projection) is the inverse of cv2.undistortPoints.
    rect = opencv_undistort(raw, cam)
    np.testing.assert_allclose(ma.distort_points(rect, cam), raw, atol=1e-5)


@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("rectified", [False, True], ids=["K", "R+P"])
def test_rectified_image_puts_raw_points_where_cv2_undistort_points_does(model, rectified):
    cam = camera(model, R_TILT, P_NEW) if rectified else camera(model)
    rng = np.random.default_rng(7)
    raw = rng.uniform([20, 20], [W - 20, H - 20], (6, 2))
    expected = opencv_undistort(raw, cam)
    image = blob_image(raw)
    for img in (image.astype(np.float32), (image * 200).clip(0, 255).astype(np.uint8)):
        out, K_new = ma.undistort_image(img, cam)
        assert out.shape == img.shape and out.dtype == img.dtype
        np.testing.assert_array_equal(K_new, cam.new_K)
        for e in expected:
            assert np.linalg.norm(centroid(out, e) - e) < 0.15, (model, e, centroid(out, e))


def test_rectification_with_a_rotating_r_sees_points_along_the_rotated_axis():
    """A 3D point X in the raw camera frame appears in the rectified image at new_K (R X) (pinhole projection)."""
    cam = camera("plumb_bob", R_TILT, P_NEW)
    rng = np.random.default_rng(3)
    X = np.stack([rng.uniform(-0.35, 0.35, 8), rng.uniform(-0.25, 0.25, 8), rng.uniform(0.8, 2.0, 8)], 1)
    raw, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, cam.D)
    rect = (X @ R_TILT.T) @ cam.new_K.T
    rect = rect[:, :2] / rect[:, 2:]
    out, _ = ma.undistort_image(blob_image(raw.reshape(-1, 2)).astype(np.float32), cam)
    for e in rect:
        assert np.linalg.norm(centroid(out, e) - e) < 0.15
    # Depth: the nearest-neighbour remap re-measures z along the rectified axis.
    depth_raw = np.full((H, W), 2.0, np.float32)  # a fronto-parallel plane at z = 2 in the raw frame
    depth = ma.undistort_depth(depth_raw, cam)
    v, u = 60, 80
    ray_rect = np.linalg.inv(cam.new_K) @ [u, v, 1.0]
    assert depth[v, u] == pytest.approx(2.0 / (R_TILT.T @ ray_rect)[2], rel=1e-5)
    plain = camera("plumb_bob")  # R = identity: z is unchanged, only resampled
    np.testing.assert_array_equal(ma.undistort_depth(depth_raw, plain),
                                  ma.undistort_image(depth_raw, plain, interpolation="nearest")[0])


def test_maps_are_built_once_per_calibration():
    a, b = camera("rational_polynomial"), camera("rational_polynomial")
    assert ma.rectification_maps(a) is ma.rectification_maps(b)
    assert ma.rectification_maps(camera("equidistant")) is not ma.rectification_maps(a)


def test_nearest_keeps_ids_and_a_float_border_is_nan():
    cam = camera("plumb_bob", R_TILT, P_NEW)
    ids = np.random.default_rng(0).integers(1, 9, (H, W)).astype(np.uint16)
    out, _ = ma.undistort_image(ids, cam, interpolation="nearest")
    assert set(np.unique(out)) <= set(np.unique(ids)) | {0}
    # A pixel maps to the raw pixel whose centre is nearest the map's coordinate.
    maps = ma.rectification_maps(cam)
    v, u = 40, 70
    assert out[v, u] == ids[int(np.rint(maps.map_y[v, u])), int(np.rint(maps.map_x[v, u]))]
    mask = ma.undistort_image(ids > 4, cam, interpolation="nearest")[0]
    assert mask.dtype == np.bool_ and mask[v, u] == (out[v, u] > 4)
    wide = ma.CameraModel(K=K, width=W, height=H, D=MODELS["plumb_bob"], P=np.array(
        [[60.0, 0, 79.5, 0], [0, 60.0, 59.5, 0], [0, 0, 1, 0]]))  # zoomed out: the corners see nothing
    depth, _ = ma.undistort_image(np.ones((H, W), np.float32), wide, interpolation="nearest")
    assert np.isnan(depth[0, 0]) and depth[H // 2, W // 2] == 1.0
    with pytest.raises(ValueError, match="dtype int32 cannot be rectified"):
        ma.undistort_image(ids.astype(np.int32), cam, interpolation="nearest")


def test_a_camera_needing_no_rectification_passes_images_through():
    cam = ma.CameraModel(K=K, width=W, height=H, D=np.zeros(5), R=np.zeros((3, 3)), P=np.zeros((3, 4)))
    assert not cam.needs_rectification and np.array_equal(cam.new_K, K) and np.array_equal(cam.R, np.eye(3))
    img = np.zeros((H, W, 3), np.uint8)
    assert ma.undistort_image(img, cam)[0] is img
    # A P that differs from K is a new camera matrix even with zero D: the image is resampled to it.
    assert ma.CameraModel(K=K, width=W, height=H, P=P_NEW).needs_rectification


def test_frame_of_a_rectified_camera_projects_world_points_where_they_appear():
    """End to end through FrameAssembler: the frame's K and pose (rotated by R) find a world point's blob."""
    cam = camera("rational_polynomial", R_TILT, P_NEW)
    c2w_raw = np.eye(4)
    c2w_raw[:3, :3] = Rotation.from_euler("xyz", [10, 20, -5], degrees=True).as_matrix()
    c2w_raw[:3, 3] = [0.3, -0.2, 1.0]
    z = np.array([1.0, 1.3, 1.6, 1.9, 1.2, 1.5])
    X_cam = np.stack([np.tile([-0.25, 0.0, 0.25], 2) * z, np.repeat([-0.15, 0.15], 3) * z, z], 1)  # blobs apart
    world = X_cam @ c2w_raw[:3, :3].T + c2w_raw[:3, 3]
    raw, _ = cv2.projectPoints(X_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, cam.D)
    rgb = np.repeat((blob_image(raw.reshape(-1, 2)) * 250).clip(0, 255).astype(np.uint8)[..., None], 3, axis=2)
    assembler = FrameAssembler()
    assembler.add_camera_info(1000, cam)
    assembler.add_pose(1000, c2w_raw)
    assembler.add_image(1000, rgb, "camera_optical_frame")
    frames = list(assembler.flush())
    assert len(frames) == 1
    frame = frames[0]
    np.testing.assert_array_equal(frame.K, cam.new_K)
    uv, _, front = project_points(world, frame.K, frame.pose_c2w)
    assert front.all()
    for e in uv:
        assert np.linalg.norm(centroid(frame.rgb[..., 0], e) - e) < 0.2
