"""Pinhole geometry in the optical convention: rays, back-projection, projection, boxes, down-sampling, focus."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opennerf_core.geometry import (
    backproject_depth,
    image_rays,
    optical_axes_focus,
    pixel_rays,
    project_points,
    scale_intrinsics,
    scene_box_from_points,
)

pytestmark = pytest.mark.usefixtures("torch_one_thread")

K = np.array([[60.0, 0.0, 31.5], [0.0, 55.0, 23.5], [0.0, 0.0, 1.0]])
W, H = 64, 48


def pose(seed=0):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = np.random.default_rng(seed).normal(size=3)
    return T


def look_at(eye, target):
    z = (np.asarray(target, float) - eye) / np.linalg.norm(np.asarray(target, float) - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def test_pixel_rays_are_unit_and_pass_through_pixel_centres():
    T = pose(1)
    u = torch.tensor([0, 10, 63, 31])
    v = torch.tensor([0, 20, 47, 23])
    o, d, cos = pixel_rays(torch.tensor(K, dtype=torch.float64), torch.tensor(T), u, v)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(4, dtype=torch.float64))
    # A point along the ray at z-depth 2 projects back to the pixel centre.
    t = 2.0 / cos
    pts = (o + d * t[:, None]).numpy()
    uv, z, front = project_points(pts, K, T)
    np.testing.assert_allclose(uv, np.stack([u.numpy(), v.numpy()], 1), atol=1e-9)  # centres at integers
    np.testing.assert_allclose(z, 2.0, atol=1e-9)
    assert front.all()
    np.testing.assert_allclose(o.numpy(), np.tile(T[:3, 3], (4, 1)))
    # The optical convention: z forward, x right, y down; the principal point (cx, cy) is on the optical axis.
    _, d0, c0 = pixel_rays(torch.tensor(K), torch.tensor(np.eye(4)), torch.tensor([31.5]), torch.tensor([23.5]))
    np.testing.assert_allclose(d0.numpy()[0], [0, 0, 1], atol=1e-12)
    assert float(c0[0]) == pytest.approx(1.0)


def test_image_rays_are_row_major():
    o, d, cos = image_rays(K, np.eye(4), W, H)
    assert o.shape == (W * H, 3) and d.shape == (W * H, 3) and cos.shape == (W * H,)
    assert float(d[1, 0]) > float(d[0, 0])  # next along a row: x grows
    assert float(d[W, 1]) > float(d[0, 1])  # next row: y grows (down)


def test_backproject_then_project_returns_the_pixels():
    T = pose(2)
    depth = np.random.default_rng(0).uniform(0.5, 3.0, (H, W)).astype(np.float32)
    depth[0, 0] = 0.0
    depth[5, 7] = np.nan
    pts, pix = backproject_depth(depth, K, T)
    assert pts.shape == (H * W - 2, 3) and pix.shape == (H * W - 2, 2)
    uv, z, front = project_points(pts, K, T)
    np.testing.assert_allclose(uv, pix[:, ::-1], atol=1e-6)
    np.testing.assert_allclose(z, depth[pix[:, 0], pix[:, 1]], rtol=1e-6)
    assert front.all()
    pts2, pix2 = backproject_depth(depth, K, T, stride=4)
    assert np.all(pix2 % 4 == 0) and len(pts2) == (H // 4) * (W // 4) - 1


def test_project_points_behind_the_camera():
    _, z, front = project_points(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]), K, np.eye(4))
    assert front.tolist() == [False, True] and z[0] == pytest.approx(-1.0)


def test_scale_intrinsics_keeps_rays_of_corresponding_pixels():
    K2 = scale_intrinsics(K, 0.5, 0.5)
    # Centres at integers: the image's edges stay put, so cy' = (cy + 0.5) / 2 - 0.5.
    assert K2[0, 0] == pytest.approx(30.0) and K2[1, 2] == pytest.approx(11.5) and K2[0, 2] == pytest.approx(15.5)
    # The centre of half-resolution pixel (u, v) is the corner shared by full-resolution pixels 2u, 2u+1.
    _, d_half, _ = pixel_rays(torch.tensor(K2), torch.tensor(np.eye(4)), torch.tensor([3.0]), torch.tensor([4.0]))
    _, d_full, _ = pixel_rays(torch.tensor(K), torch.tensor(np.eye(4)), torch.tensor([6.5]), torch.tensor([8.5]))
    torch.testing.assert_close(d_half, d_full)


def test_skew_is_honoured_by_rays_projection_and_scaling():
    Ks = K.copy()
    Ks[0, 1] = 4.0
    T = pose(4)
    u, v = torch.tensor([3.0, 40.0, 60.0]), torch.tensor([2.0, 30.0, 45.0])
    o, d, cos = pixel_rays(torch.tensor(Ks), torch.tensor(T), u, v)
    uv, _, _ = project_points((o + d * (1.5 / cos)[:, None]).numpy(), Ks, T)
    np.testing.assert_allclose(uv, np.stack([u.numpy(), v.numpy()], 1), atol=1e-9)
    depth = np.full((H, W), 1.5, np.float32)
    pts, pix = backproject_depth(depth, Ks, T, stride=8)
    np.testing.assert_allclose(project_points(pts, Ks, T)[0], pix[:, ::-1], atol=1e-9)
    assert scale_intrinsics(Ks, 0.5, 0.25)[0, 1] == pytest.approx(2.0)


def test_scene_box_from_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, -2, 0], [1, 2, 1], (5000, 3))
    box = scene_box_from_points(pts, margin=0.1, trim=0.0)
    np.testing.assert_allclose(box, [[-1 - 0.4, -2 - 0.4, 0 - 0.4], [1 + 0.4, 2 + 0.4, 1 + 0.4]], atol=0.01)
    outliers = np.concatenate([pts, [[100.0, 0, 0]]])
    assert scene_box_from_points(outliers, margin=0.0, trim=0.5)[1, 0] < 2.0  # a stray point is trimmed
    with pytest.raises(ValueError, match="at least 4 points"):
        scene_box_from_points(pts[:3])


def test_optical_axes_focus():
    target = np.array([0.2, -0.1, 0.8])
    poses = np.stack([look_at(target + 1.5 * np.array([np.cos(a), np.sin(a), 0.5]), target)
                      for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)])
    np.testing.assert_allclose(optical_axes_focus(poses), target, atol=1e-9)
    # A camera driving straight ahead: the axes are parallel, there is no common focus.
    straight = np.stack([look_at(np.array([x, 0, 1.0]), np.array([x + 5, 0, 1.0])) for x in range(5)])
    assert optical_axes_focus(straight) is None
    assert optical_axes_focus(poses[:1]) is None
    # Cameras looking away from a point: it lies behind them.
    away = poses.copy()
    away[:, :3, 2] *= -1
    away[:, :3, 0] *= -1
    assert optical_axes_focus(away) is None
