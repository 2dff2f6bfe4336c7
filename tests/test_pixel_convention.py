"""One pixel convention everywhere, ROS/OpenCV's: a pixel's centre is at integer coordinates (u = column, v = row),
as in CameraInfo's K. Known 3D points go through every path (projection, rays, back-projection, splatting, the scene
renderer, resizing) and land at their pixel to 0.05 px."""

import numpy as np
import pytest
import torch

from opennerf_core.geometry import backproject_depth, image_rays, pixel_rays, project_points, scale_intrinsics
from opennerf_core.imaging import resize_frame, resize_image
from opennerf_core.scene import Scene, camera_rays, look_at, render_view
from opennerf_core.scene.model import Primitive
from opennerf_core.scene.shapes import Sphere
from opennerf_core.scene.textures import Solid
from opennerf_core.surface import project_to_pixels, splat_points
from opennerf_core.types import Frame, SceneLabels

pytestmark = pytest.mark.usefixtures("torch_one_thread")

W, H = 160, 120
K = np.array([[200.0, 0.0, 79.3], [0.0, 205.0, 61.7], [0.0, 0.0, 1.0]])
C2W = look_at(np.array([0.4, -1.2, 0.9]), np.array([0.0, 0.1, 0.3]))
PIXELS = np.array([[0, 0], [17, 33], [80, 60], [159, 119], [42, 101]], dtype=np.float64)  # (u, v) centres
DEPTHS = np.array([0.7, 1.3, 2.0, 0.9, 3.1])


def world_point(uv: np.ndarray, z: np.ndarray, K: np.ndarray = K, c2w: np.ndarray = C2W) -> np.ndarray:
    """World points seen at image points ``uv`` [N, 2] (centres at integers) at z-depths ``z`` [N]."""
    rays = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(K).T
    return (rays * z[:, None]) @ c2w[:3, :3].T + c2w[:3, 3]


def test_projection_and_rays_find_known_points_at_their_pixel_centres():
    X = world_point(PIXELS, DEPTHS)
    uv, z, front = project_points(X, K, C2W)
    assert front.all()
    np.testing.assert_allclose(uv, PIXELS, atol=0.05)
    np.testing.assert_allclose(z, DEPTHS, rtol=1e-9)
    # Rays through the integer pixel coordinates pass through the points (projected back: the same pixel).
    o, d, cos = pixel_rays(torch.tensor(K), torch.tensor(C2W), torch.tensor(PIXELS[:, 0]), torch.tensor(PIXELS[:, 1]))
    along = (o + d * torch.tensor(DEPTHS / cos.numpy())[:, None]).numpy()
    np.testing.assert_allclose(along, X, atol=1e-9)
    # image_rays is row-major over the same centres.
    _, dirs, _ = image_rays(K, C2W, W, H)
    flat = (PIXELS[:, 1] * W + PIXELS[:, 0]).astype(int)
    np.testing.assert_allclose(dirs[flat].numpy(), d.numpy(), atol=1e-6)
    # The principal point is on the optical axis.
    _, axis, _ = pixel_rays(torch.tensor(K), torch.tensor(np.eye(4)), torch.tensor([79.3], dtype=torch.float64),
                           torch.tensor([61.7], dtype=torch.float64))
    np.testing.assert_allclose(axis.numpy()[0], [0.0, 0.0, 1.0], atol=1e-12)


def test_depth_back_projection_puts_each_pixel_at_its_centre():
    depth = np.zeros((H, W), np.float32)
    rows, cols = PIXELS[:, 1].astype(int), PIXELS[:, 0].astype(int)
    depth[rows, cols] = DEPTHS
    pts, pix = backproject_depth(depth, K, C2W)
    order = np.lexsort((cols, rows))
    np.testing.assert_array_equal(pix, np.stack([rows, cols], axis=1)[order])
    np.testing.assert_allclose(pts, world_point(PIXELS, DEPTHS.astype(np.float32).astype(np.float64))[order],
                               atol=1e-6)


def test_splatting_rounds_to_the_nearest_pixel_centre():
    offsets = np.array([[0.45, -0.45], [-0.45, 0.45], [0.0, 0.0], [-0.3, -0.3], [0.2, 0.4]])
    X = world_point(PIXELS + offsets, DEPTHS)
    u, v, _, front = project_to_pixels(X, K, C2W)
    assert front.all()
    np.testing.assert_array_equal(np.stack([u, v], axis=1), PIXELS.astype(int))
    # Just past the border between two pixels: the next pixel.
    u2, v2, _, _ = project_to_pixels(world_point(PIXELS[1:3] + 0.55, DEPTHS[1:3]), K, C2W)
    np.testing.assert_array_equal(np.stack([u2, v2], axis=1), PIXELS[1:3].astype(int) + 1)
    img, _ = splat_points(X, np.arange(1.0, 6.0), np.zeros((5, 3), np.uint8), K, C2W, W, H, radius=0)
    for (pu, pv), value in zip(PIXELS.astype(int), np.arange(1.0, 6.0)):
        assert img[pv, pu] == value


def sphere_scene(centre: np.ndarray, radius: float) -> Scene:
    prim = Primitive(Sphere(radius), np.eye(3), np.asarray(centre, np.float64), 1, 0, Solid((0.8, 0.2, 0.2)))
    return Scene(seed=0, primitives=[prim], labels=SceneLabels(objects={1: "ball"}))


def test_the_scene_renderer_shares_the_convention():
    # Its rays: the direction rendered at pixel (u, v) points at the known point seen there.
    origin, dirs = camera_rays(K, C2W, W, H)
    X = world_point(PIXELS, DEPTHS)
    flat = (PIXELS[:, 1] * W + PIXELS[:, 0]).astype(int)
    to_point = (X - origin) / np.linalg.norm(X - origin, axis=1, keepdims=True)
    angle = np.arccos(np.clip((dirs[flat] * to_point).sum(axis=1), -1.0, 1.0))
    assert np.all(angle * K[0, 0] < 0.05)  # the angle in pixels (focal length x radians)
    # Its images: a sphere on the optical axis is a disc centred on the principal point (cx, cy), not half a pixel
    # off it; its depth at the centre pixel is the sphere's front.
    cam_centre = np.array([0.0, 0.0, 1.5])
    view = render_view(sphere_scene(C2W[:3, :3] @ cam_centre + C2W[:3, 3], 0.25), K, C2W, W, H)
    v, u = np.mgrid[0:H, 0:W]
    disc = view.objects == 1
    assert 3000 < disc.sum() < 4500
    centroid = np.array([u[disc].mean(), v[disc].mean()])
    # A binary silhouette's centroid aliases by a few hundredths of a pixel (the old convention was 0.5 px off).
    np.testing.assert_allclose(centroid, K[:2, 2], atol=0.1)
    assert view.depth[62, 79] == pytest.approx(1.5 - 0.25, abs=2e-3)


def blob(centre: np.ndarray, width: int, height: int, sigma: float) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * sigma**2))


def moment(img: np.ndarray) -> np.ndarray:
    v, u = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    w = img.astype(np.float64)
    return np.array([(w * u).sum(), (w * v).sum()]) / w.sum()


@pytest.mark.parametrize("size", [(160, 120), (161, 121)])
def test_downscaling_by_two_keeps_a_point_in_place(size):
    """A point's image in a frame downscaled by 2 (cv2 area resize, K through scale_intrinsics) is where the
    downscaled K projects it."""
    width, height = size
    Kw = K.copy()
    X = world_point(np.array([[63.37, 52.81]]), np.array([1.2]), Kw)
    uv, _, _ = project_points(X, Kw, C2W)
    image = blob(uv[0], width, height, sigma=3.0)
    rgb = np.repeat((image * 255).round().astype(np.uint8)[..., None], 3, axis=2)
    ids = (image > 0.5).astype(np.uint16)
    frame = Frame(index=0, stamp_ns=0, rgb=rgb, K=Kw, pose_c2w=C2W, gt_objects=ids)
    small = resize_frame(frame, 80)
    assert small.width == 80
    K2 = scale_intrinsics(Kw, small.width / width, small.height / height)
    np.testing.assert_array_equal(small.K, K2)
    uv2, _, _ = project_points(X, K2, C2W)
    np.testing.assert_allclose(moment(small.rgb[..., 0]), uv2[0], atol=0.05)
    # The same on the float image (no uint8 rounding), and the nearest-resampled ids stay centred within a pixel.
    np.testing.assert_allclose(moment(resize_image(image.astype(np.float32), small.width, small.height)), uv2[0],
                               atol=0.02)
    np.testing.assert_allclose(moment(small.gt_objects), uv2[0], atol=0.5)
