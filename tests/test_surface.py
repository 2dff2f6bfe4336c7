"""The surface cloud (voxel averaging, equal to a direct computation) and z-buffered splatting."""

import numpy as np
import pytest

from opennerf_core.surface import SurfaceCloud, project_to_pixels, splat_index, splat_points, voxel_groups


def direct_voxel_average(points, colors, voxel):
    """Reference: group by floor(p / voxel), mean of points and colours per group (dict of key -> (p, c))."""
    groups = {}
    for p, c in zip(points, colors):
        key = tuple(np.floor(p / voxel).astype(int))
        groups.setdefault(key, []).append((p, c.astype(float)))
    return {k: (np.mean([p for p, _ in v], axis=0), np.mean([c for _, c in v], axis=0)) for k, v in groups.items()}


def as_dict(points, colors, voxel):
    return {tuple(np.floor(p / voxel).astype(int)): (p, c) for p, c in zip(points, colors)}


def test_voxel_averaging_equals_a_direct_computation_over_several_adds():
    rng = np.random.default_rng(0)
    voxel = 0.1
    batches = [(rng.random((n, 3)) * 0.5, rng.integers(0, 256, (n, 3)).astype(np.uint8)) for n in (300, 1, 200)]
    cloud = SurfaceCloud()
    for pts, cols in batches:
        cloud.add(pts, cols, voxel)
    all_pts = np.concatenate([b[0] for b in batches])
    all_cols = np.concatenate([b[1] for b in batches])
    ref = direct_voxel_average(all_pts, all_cols, voxel)
    pts, cols = cloud.arrays()
    assert pts.dtype == np.float32 and cols.dtype == np.uint8
    assert len(cloud) == len(ref) == len(pts)
    # Keep float64 copies for the comparison (arrays() rounds to float32 / uint8).
    got = as_dict(cloud._points, cloud._colors, voxel)
    assert set(got) == set(ref)
    for key, (p, c) in ref.items():
        np.testing.assert_allclose(got[key][0], p, atol=1e-12)
        np.testing.assert_allclose(got[key][1], c, atol=1e-9)
    np.testing.assert_array_equal(cols, np.round(cloud._colors).astype(np.uint8))


def test_incremental_adds_equal_a_direct_computation_and_keep_the_voxels_sorted():
    # Many small adds that hit voxels of earlier ones and new voxels between them, then crops and evictions, then
    # points beyond the packed range (the cloud regroups whole from then on): always the direct voxel average.
    rng = np.random.default_rng(1)
    voxel = 0.05
    cloud = SurfaceCloud()
    seen_p, seen_c = [], []
    for i in range(40):
        n = int(rng.integers(1, 400))
        pts = rng.random((n, 3)) * (0.3 + 0.02 * i) - 0.1
        cols = rng.integers(0, 256, (n, 3)).astype(np.uint8)
        cloud.add(pts, cols, voxel)
        seen_p.append(pts)
        seen_c.append(cols)
        keys = cloud._keys
        assert keys is not None and np.all(np.diff(keys) > 0)
    ref = direct_voxel_average(np.concatenate(seen_p), np.concatenate(seen_c), voxel)
    got = as_dict(cloud._points, cloud._colors, voxel)
    assert set(got) == set(ref)
    for key, (p, c) in ref.items():
        np.testing.assert_allclose(got[key][0], p, atol=1e-12)
        np.testing.assert_allclose(got[key][1], c, atol=1e-9)
    cloud.drop_blocks(np.array([[0, 0, 0]]), 0.2)  # a subset keeps its keys, still sorted
    assert len(cloud._keys) == len(cloud) and np.all(np.diff(cloud._keys) > 0)
    before = len(cloud)
    cloud.add(cloud._points[:5] + 1e-4, np.zeros((5, 3), np.uint8), voxel)  # the same voxels: nothing new
    assert len(cloud) == before
    far = np.array([[1e5, 0.0, 0.0], [1e5 + 0.01, 0.0, 0.0]])  # 2e6 voxels out: beyond 21 bits per axis
    cloud.add(far, np.zeros((2, 3), np.uint8), voxel)
    assert len(cloud) == before + 1 and cloud._keys is None
    cloud.add(far, np.full((2, 3), 100, np.uint8), voxel)
    np.testing.assert_allclose(cloud._points[-1], [1e5 + 0.005, 0.0, 0.0])
    np.testing.assert_allclose(cloud._colors[-1], [50.0] * 3)


def test_drop_oldest_keeps_the_most_recently_stamped_points():
    cloud = SurfaceCloud()
    for stamp, x in enumerate((0.05, 0.15, 0.25, 0.35)):
        cloud.add(np.array([[x, 0.05, 0.05]]), np.zeros((1, 3), np.uint8), 0.1, stamp=stamp)
    cloud.add(np.array([[0.06, 0.05, 0.05]]), np.zeros((1, 3), np.uint8), 0.1, stamp=9)  # the first voxel again
    assert cloud.drop_oldest(2) == 2
    np.testing.assert_allclose(cloud._points[:, 0], [0.055, 0.35])  # voxel order kept
    assert cloud._stamps.tolist() == [9, 3] and np.all(np.diff(cloud._keys) > 0)
    assert cloud.drop_oldest(5) == 0


def test_a_set_cloud_is_regrouped_by_the_next_add():
    cloud = SurfaceCloud()
    cloud.add(np.array([[0.5, 0.5, 0.5]]), np.zeros((1, 3), np.uint8), 0.1)
    cloud.set(np.full((4, 3), 0.01), np.full((4, 3), 8))  # e.g. a checkpoint's points: no voxel keys
    cloud.add(np.array([[0.05, 0.05, 0.05]]), np.full((1, 3), 18, np.uint8), 0.1)
    assert len(cloud) == 1
    np.testing.assert_allclose(cloud._points[0], [0.018] * 3)
    np.testing.assert_allclose(cloud._colors[0], [10.0] * 3)
    assert cloud._keys is not None and cloud._keys.size == 1


def test_the_first_voxel_size_is_kept():
    cloud = SurfaceCloud()
    cloud.add(np.array([[0.01, 0.01, 0.01]]), np.zeros((1, 3), np.uint8), 0.1)
    cloud.add(np.array([[0.05, 0.05, 0.05]]), np.full((1, 3), 200, np.uint8), 0.01)  # same 0.1 voxel
    assert len(cloud) == 1
    pts, cols = cloud.arrays()
    np.testing.assert_allclose(pts[0], [0.03, 0.03, 0.03], atol=1e-7)
    assert cols[0].tolist() == [100, 100, 100]


def test_empty_add_crop_and_set():
    cloud = SurfaceCloud()
    cloud.add(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), 0.1)
    assert len(cloud) == 0 and cloud.arrays()[0].shape == (0, 3)
    cloud.add(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.2, 0.3]]), np.zeros((3, 3), np.uint8), 0.05)
    cloud.crop(np.array([[-0.1, -0.1, -0.1], [0.6, 0.6, 0.6]]))
    assert len(cloud) == 2
    cloud.set(np.ones((4, 3)), np.full((4, 3), 7))
    pts, cols = cloud.arrays()
    assert pts.shape == (4, 3) and np.all(cols == 7)


K = np.array([[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]])
EYE = np.eye(4)  # camera at the origin looking along +z


def project_to(u, v, z):
    """A world point (camera = world here) that projects to pixel centre (u, v) at depth z."""
    return np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])  # centres at integers


def test_splat_keeps_the_nearest_point():
    pts = np.stack([project_to(10, 8, 3.0), project_to(10, 8, 1.0), project_to(10, 8, 2.0)])
    vals = np.array([3.0, 1.0, 2.0])
    cols = np.array([[3, 3, 3], [1, 1, 1], [2, 2, 2]], np.uint8)
    img, rgb = splat_points(pts, vals, cols, K, EYE, 40, 30, radius=0)
    assert img.shape == (30, 40) and rgb.shape == (30, 40, 3)
    assert img[8, 10] == 1.0 and rgb[8, 10].tolist() == [1, 1, 1]
    assert np.isnan(img).sum() == 40 * 30 - 1
    # Order of the inputs does not matter.
    img2, _ = splat_points(pts[::-1], vals[::-1], cols[::-1], K, EYE, 40, 30, radius=0)
    assert img2[8, 10] == 1.0


def test_splat_footprint_and_centre_priority():
    far = project_to(10, 8, 2.0)
    near_neighbour = project_to(11, 8, 1.999)  # within 0.1 % of the depth, one pixel right
    img, _ = splat_points(np.stack([far, near_neighbour]), np.array([5.0, 7.0]), np.zeros((2, 3), np.uint8), K, EYE,
                          40, 30, radius=1)
    # Each point covers its 3x3 footprint; where both land, a point's centre pixel beats the other's rim.
    assert img[8, 10] == 5.0 and img[8, 11] == 7.0
    assert img[7, 9] == 5.0 and img[9, 12] == 7.0
    assert np.isfinite(img).sum() == 3 * 4


def test_splat_ignores_points_behind_or_outside():
    behind = np.array([[0.0, 0.0, -1.0]])
    outside = project_to(100, 8, 1.0)[None]
    img, rgb = splat_points(np.concatenate([behind, outside]), np.ones(2), np.full((2, 3), 9, np.uint8), K, EYE,
                            40, 30)
    assert np.all(np.isnan(img)) and rgb.sum() == 0


def test_splat_with_a_moved_camera():
    c2w = np.eye(4)
    c2w[:3, 3] = [1.0, -2.0, 0.5]
    p = project_to(5, 25, 1.5) + c2w[:3, 3]
    img, _ = splat_points(p[None], np.array([0.25]), np.zeros((1, 3), np.uint8), K, c2w, 40, 30, radius=0)
    assert img[25, 5] == pytest.approx(0.25)


def test_a_clearly_nearer_footprint_occludes_a_farther_centre():
    far = project_to(10, 8, 2.0)
    near = project_to(11, 8, 1.5)
    img, _ = splat_points(np.stack([far, near]), np.array([5.0, 7.0]), np.zeros((2, 3), np.uint8), K, EYE, 40, 30)
    assert img[8, 10] == 7.0


def footprint_splat_reference(points, K, c2w, width, height, radius):
    """Reference: every point writes each pixel of its footprint, depth scaled by 1 + 1e-3 * (|du| + |dv|); each pixel
    keeps the smallest -> (depth [H, W] with inf where none). The projection is the one splat_index uses."""
    us, vs, z, front = project_to_pixels(points, K, c2w)
    best = np.full((height, width), np.inf)
    for u, v, d, ok in zip(us.astype(int), vs.astype(int), z, front):
        if not ok:
            continue
        for dv in range(-radius, radius + 1):
            for du in range(-radius, radius + 1):
                x, y = u + du, v + dv
                if 0 <= x < width and 0 <= y < height:
                    best[y, x] = min(best[y, x], d * np.float32(1 + 1e-3 * (abs(du) + abs(dv))))
    return best


@pytest.mark.parametrize("radius", [0, 1, 2])
def test_splat_index_equals_splatting_every_footprint_pixel(radius):
    rng = np.random.default_rng(radius)
    # Points in and around the view, some behind the camera, many per pixel so occlusion decides.
    pts = np.stack([rng.uniform(-1.5, 1.5, 3000), rng.uniform(-1.2, 1.2, 3000), rng.uniform(-0.5, 3.0, 3000)], 1)
    c2w = np.eye(4)
    c2w[:3, 3] = [0.1, -0.05, -0.2]
    pix, owner = splat_index(pts, K, c2w, 40, 30, radius)
    ref = footprint_splat_reference(pts, K, c2w, 40, 30, radius)
    assert np.array_equal(np.sort(pix), np.flatnonzero(np.isfinite(ref)))
    # The owner of each pixel is a point whose footprint reaches it at the smallest scaled depth.
    us, vs, z, _ = project_to_pixels(pts, K, c2w)
    u, v = us[owner].astype(int), vs[owner].astype(int)
    du, dv = pix % 40 - u, pix // 40 - v
    assert np.abs(du).max() <= radius and np.abs(dv).max() <= radius
    scaled = z[owner] * (1 + 1e-3 * (np.abs(du) + np.abs(dv))).astype(np.float32)
    np.testing.assert_allclose(scaled, ref.ravel()[pix], rtol=1e-6)


def test_a_point_seen_through_a_gap_of_a_nearer_surface_is_left_out():
    # A wall of points 1 m away every 3 pixels (gaps the 3x3 footprint does not close), a point 2 m away behind it.
    fx = K[0, 0]
    us, vs = np.meshgrid(np.arange(0, 40, 4), np.arange(0, 30, 4))
    wall = np.stack([(us.ravel() - K[0, 2]) / fx, (vs.ravel() - K[1, 2]) / K[1, 1], np.ones(us.size)], 1)
    hidden = np.array([[(18 - K[0, 2]) / fx * 2.0, (14 - K[1, 2]) / K[1, 1] * 2.0, 2.0]])
    pts = np.concatenate([wall, hidden])
    pix, owner = splat_index(pts, K, np.eye(4), 40, 30, 1)
    assert len(pts) - 1 in owner  # plain splatting shows it through the gap
    pix, owner = splat_index(pts, K, np.eye(4), 40, 30, 1, occlusion_radius=3)
    assert len(pts) - 1 not in owner and set(owner) == set(range(len(pts) - 1))
    # Alone, it is seen.
    assert np.array_equal(splat_index(hidden, K, np.eye(4), 40, 30, 1, occlusion_radius=3)[1], [0] * 9)


@pytest.mark.parametrize("span", [50, 1 << 20, 1 << 40])  # packed keys; at the 21-bit edge; the fallback
def test_voxel_groups_equal_a_row_unique(span):
    rng = np.random.default_rng(span % 97)
    keys = rng.integers(-span, span, (2000, 3), dtype=np.int64)
    keys = np.concatenate([keys, keys[:500]])  # repeated voxels
    expected = np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)
    np.testing.assert_array_equal(voxel_groups(keys), expected)


def test_project_to_pixels_agrees_with_the_float64_projection():
    from opennerf_core.geometry import project_points

    rng = np.random.default_rng(3)
    pts = np.stack([rng.uniform(-2, 2, 5000), rng.uniform(-2, 2, 5000), rng.uniform(-1, 4, 5000)], 1)
    c2w = np.eye(4)
    c2w[:3, 3] = [0.3, -0.1, -0.5]
    u, v, z, front = project_to_pixels(pts, K, c2w)
    uv, z64, front64 = project_points(pts, K, c2w)
    assert np.array_equal(front, front64)
    np.testing.assert_allclose(z, z64, rtol=1e-5, atol=1e-5)
    # The pixel whose centre (at integer coordinates) is nearest, except within float32 rounding of a pixel border
    # (borders at half-integers). Far off the image, at depths under a few cm, float32 rounding moves the pixel: any
    # such pixel is dropped.
    margin = 1e-3 + 1e-6 * np.abs(uv)
    clear = (front64 & (z64 > 0.05) & np.all(np.abs(uv + 0.5 - np.round(uv + 0.5)) > margin, axis=1)
             & np.all(np.abs(uv) < 1e4, axis=1))
    assert clear.sum() > 3000
    np.testing.assert_array_equal(u[clear], np.floor(uv[clear, 0] + 0.5))
    np.testing.assert_array_equal(v[clear], np.floor(uv[clear, 1] + 0.5))


def test_remove_takes_out_exactly_what_an_add_merged():
    # Two batches share voxels; taking the second out leaves the direct average of the first, and the voxels only
    # the second had go. A voxel dropped in between is skipped.
    rng = np.random.default_rng(2)
    voxel = 0.1
    a = (rng.random((400, 3)) * 0.5, rng.integers(0, 256, (400, 3)).astype(np.uint8))
    b = (rng.random((300, 3)) * 0.7, rng.integers(0, 256, (300, 3)).astype(np.uint8))
    cloud = SurfaceCloud()
    cloud.add(*a, voxel)
    cloud.add(*b, voxel)
    version = cloud.version
    gone = cloud.remove(*b)
    assert cloud.version == version + 1
    ref = direct_voxel_average(*a, voxel)
    assert gone == len(direct_voxel_average(*b, voxel).keys() - ref.keys())
    got = as_dict(cloud._points, cloud._colors, voxel)
    assert set(got) == set(ref) and np.all(np.diff(cloud._keys) > 0)
    for key, (p, c) in ref.items():
        np.testing.assert_allclose(got[key][0], p, atol=1e-9)
        np.testing.assert_allclose(got[key][1], c, atol=1e-7)
    cloud.add(*b, voxel)
    cloud.drop_blocks(np.array([[0, 0, 0]]), 0.2)
    cloud.remove(*b)
    kept = {k: v for k, v in ref.items() if tuple(np.floor(np.array(k) * voxel / 0.2 + 1e-9).astype(int)) != (0, 0, 0)}
    got = as_dict(cloud._points, cloud._colors, voxel)
    assert set(got) == set(kept)
    for key, (p, _) in kept.items():
        np.testing.assert_allclose(got[key][0], p, atol=1e-9)
    assert cloud.remove(np.zeros((0, 3)), np.zeros((0, 3), np.uint8)) == 0
    assert SurfaceCloud().remove(*a) == 0  # nothing added yet
