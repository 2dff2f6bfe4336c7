"""Dense depth from pairs of posed views without a depth camera: OpenCV's rectification and semi-global matching.

Triangulated feature points (``triangulation``) give a few hundred depths per view, on corners; the field's density
is free everywhere else, and without a depth prior it forms floaters in front of objects and holes behind their
outlines. Two views with known poses and intrinsics are a calibrated stereo pair: ``cv2.stereoRectify`` turns them
into one whose epipolar lines are image rows, ``cv2.StereoSGBM`` matches every textured pixel along them (its own
left-right check on), and the disparity gives depth. Each view is matched against two partners, on either side where
it can be, and keeps only the depths both agree on: a mismatch on a repeated texture or an occlusion seldom agrees
with another baseline. The result is a per-view depth target with a weight, like :func:`sparse_depth_maps`'s.

Images are expected undistorted (the frame sources undistort them), in the project's pixel convention (pixel centres
at integers, as in ``K``, which is OpenCV's too).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StereoOptions:
    """How views are paired and matched."""

    min_baseline_ratio: float = 0.04
    """Smallest baseline of a pair over the view's median depth: below it disparities are too small to measure."""
    max_baseline_ratio: float = 0.35
    """Largest baseline over median depth: above it the views differ too much to match."""
    target_baseline_ratio: float = 0.12
    """The baseline ratio a partner is chosen nearest to."""
    max_axis_angle_deg: float = 30.0
    """Largest angle between the two views' optical axes."""
    min_sideways: float = 0.6
    """Smallest sine of the angle between the baseline and the view's optical axis: a camera moving along its axis
    has its epipole inside the image, and rectification cannot make the epipolar lines rows."""
    max_disparities: int = 128
    """The widest disparity search (pixels; a multiple of 16): the depth range is cut to fit it."""
    block_size: int = 5
    """SGBM's matching window (odd)."""
    uniqueness_ratio: int = 10
    """SGBM: how much the best match must beat the second best, per cent."""
    min_texture: float = 4.0
    """Smallest standard deviation of the grey level (0-255) over the matching window: a flat patch (a white wall,
    the sky) matches at any disparity, and two partners can agree on a wrong one."""
    agreement: float = 0.03
    """Two partners' depths agree when they differ by at most this fraction of their mean."""
    weight: float = 0.5
    """Weight of a stereo depth target where two partners agree (a sensor's depth weighs 1). A view with one
    partner gets none: on real frames (3DMatch, poses of a reconstruction) a lone wide pair matched garbage."""
    edge_radius: int = 3
    """Depths within this many pixels of a depth jump are dropped: block matching fattens a foreground object over
    the background beside it (on the demo, most depths more than 5 % off lay there)."""
    edge_jump: float = 0.12
    """A depth jump: neighbours within ``edge_radius`` whose depths differ by more than this fraction."""
    unknown_radius: int = 2
    """Depths within this many pixels of an unmatched pixel are dropped too: the outline of an object against a
    flat background is a jump with no depth on its far side (on the demo, 3 % of the depths lay on the sky beside
    outlines without this, 0.4 % with it: bench/bench_stereo.py)."""


def choose_partners(poses_c2w: np.ndarray, median_depths: Sequence[float], options: StereoOptions,
                    count: int = 2) -> list[list[int]]:
    """Up to ``count`` partner views per view (indices into ``poses_c2w`` [N, 4, 4]): a baseline nearest
    ``target_baseline_ratio`` of the view's median depth within the bounds, sideways to its optical axis, axes at
    most ``max_axis_angle_deg`` apart; the second partner on the other side of the view where there is one."""
    poses = np.asarray(poses_c2w, dtype=np.float64)
    centres, axes, rights = poses[:, :3, 3], poses[:, :3, 2], poses[:, :3, 0]
    cos_max = np.cos(np.radians(options.max_axis_angle_deg))
    out: list[list[int]] = []
    for a in range(len(poses)):
        z = float(median_depths[a])
        if not np.isfinite(z) or z <= 0:
            out.append([])
            continue
        base = centres - centres[a]  # [N, 3]
        length = np.linalg.norm(base, axis=1)
        ratio = length / z
        with np.errstate(invalid="ignore", divide="ignore"):
            along = np.abs(base @ axes[a]) / length
        sideways = np.sqrt(np.clip(1.0 - along**2, 0.0, 1.0))
        ok = ((ratio >= options.min_baseline_ratio) & (ratio <= options.max_baseline_ratio)
              & (axes @ axes[a] >= cos_max) & (sideways >= options.min_sideways))
        ok[a] = False
        candidates = np.flatnonzero(ok)
        if len(candidates) == 0:
            out.append([])
            continue
        order = candidates[np.argsort(np.abs(np.log(ratio[candidates] / options.target_baseline_ratio)))]
        chosen = [int(order[0])]
        side = np.sign(base[order[0]] @ rights[a])
        others = [int(b) for b in order[1:] if np.sign(base[b] @ rights[a]) != side]
        rest = [int(b) for b in order[1:] if int(b) not in others]
        chosen += (others + rest)[: count - 1]
        out.append(chosen)
    return out


def _grey(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def pair_depth(rgb_a: np.ndarray, K_a: np.ndarray, pose_a: np.ndarray, rgb_b: np.ndarray, K_b: np.ndarray,
               pose_b: np.ndarray, z_range: tuple[float, float], options: StereoOptions) -> np.ndarray:
    """[H, W] float32 z-depth of view a's pixels matched in view b (NaN where unmatched, rejected by SGBM's
    left-right check, on a flat patch, or at either end of the disparity search). Both images [H, W, 3] uint8 of
    one size, ``K`` [3, 3], poses camera-to-world [4, 4];
    ``z_range`` (near, far) bounds the disparity search."""
    import cv2

    H, W = rgb_a.shape[:2]
    if rgb_b.shape[:2] != (H, W):
        raise ValueError(f"pair_depth: images of sizes {rgb_a.shape[:2]} and {rgb_b.shape[:2]}; expected one size")
    b_from_a = np.linalg.inv(np.asarray(pose_b, np.float64)) @ np.asarray(pose_a, np.float64)
    zero = np.zeros(5)
    K_a, K_b = np.asarray(K_a, np.float64), np.asarray(K_b, np.float64)
    R1, R2, *_ = cv2.stereoRectify(K_a, zero, K_b, zero, (W, H), b_from_a[:3, :3], b_from_a[:3, 3].reshape(3, 1))
    # The rectifying rotations are OpenCV's; the projection is chosen here, one for both views: the smaller focal
    # length, centred on the mean of the two optical axes (stereoRectify's own keeps every pixel or only the common
    # ones, which for two views turned apart zooms far out or far in).
    f = float(min(K_a[0, 0], K_a[1, 1], K_b[0, 0], K_b[1, 1]))
    axis = R1[:, 2] + R2[:, 2]
    cx, cy = (W - 1) / 2 - f * axis[0] / axis[2], (H - 1) / 2 - f * axis[1] / axis[2]
    P = np.array([[f, 0.0, cx, 0.0], [0.0, f, cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    centre_b = R1 @ (-b_from_a[:3, :3].T @ b_from_a[:3, 3])  # b's centre in a's rectified frame
    vertical = abs(centre_b[1]) > abs(centre_b[0])
    offset = -f * float(centre_b[1] if vertical else centre_b[0])  # < 0 when b lies right of (below) a
    baseline = abs(offset) / f
    maps = [cv2.initUndistortRectifyMap(K, zero, R, P, (W, H), cv2.CV_32FC1) for K, R in ((K_a, R1), (K_b, R2))]
    A, B = (cv2.remap(_grey(im), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            for im, (mx, my) in zip((rgb_a, rgb_b), maps))
    inside = cv2.remap(np.full((H, W), 255, np.uint8), *maps[0], cv2.INTER_NEAREST, borderValue=0) > 0

    def textured(img: np.ndarray) -> np.ndarray:
        # The grey level's standard deviation over the matching window.
        g = img.astype(np.float32)
        mean = cv2.blur(g, (bs, bs))
        return np.sqrt(np.maximum(cv2.blur(g * g, (bs, bs)) - mean * mean, 0.0)) >= options.min_texture

    def to_rows(img: np.ndarray) -> np.ndarray:
        # SGBM matches along rows with the reference (a) as the left view: transpose a vertical pair, mirror a
        # pair whose b lies on a's left.
        img = img.T if vertical else img
        return np.ascontiguousarray(img[:, ::-1] if offset > 0 else img)

    near, far = z_range
    bs = options.block_size
    d_min = max(0, int(np.floor(f * baseline / far)))
    d_max = int(np.ceil(f * baseline / max(near, 1e-6)))
    span = int(np.clip(16 * np.ceil((d_max - d_min + 1) / 16), 16, options.max_disparities))
    sgbm = cv2.StereoSGBM_create(minDisparity=d_min, numDisparities=span, blockSize=bs, P1=8 * bs * bs,
                                 P2=32 * bs * bs, disp12MaxDiff=1, uniquenessRatio=options.uniqueness_ratio,
                                 speckleWindowSize=50, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    # SGBM leaves the first minDisparity + numDisparities columns unmatched: pad them, so every column is searched.
    pad = d_min + span
    left, right = (cv2.copyMakeBorder(to_rows(im), 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0) for im in (A, B))
    disparity = sgbm.compute(left, right)[:, pad:].astype(np.float32) / 16.0
    disparity = disparity[:, ::-1] if offset > 0 else disparity
    disparity = disparity.T if vertical else disparity
    # A disparity at either end of the search is content outside its range: beyond the far bound (a sky, a
    # featureless distance) or nearer than the range cut to max_disparities. A flat patch matches anywhere.
    disparity[~((disparity > max(d_min, 0.5)) & (disparity < d_min + span - 1) & inside & textured(A))] = np.nan
    # Each of a's pixels looks up its rectified position (nearest: a disparity is not interpolated across an
    # outline): z in the rectified frame is f * baseline / disparity, and a's z is that over the ray's z there.
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K_a).T @ R1.T  # [H, W, 3] rectified frame
    x = (f * rays[..., 0] / rays[..., 2] + cx).astype(np.float32)
    y = (f * rays[..., 1] / rays[..., 2] + cy).astype(np.float32)
    d = cv2.remap(disparity, x, y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (f * baseline / d / rays[..., 2]).astype(np.float32)
    depth[~((rays[..., 2] > 0) & (depth > 0.5 * near) & (depth < 2.0 * far))] = np.nan
    return depth


def drop_depth_edges(depth: np.ndarray, radius: int, jump: float, unknown_radius: int = 0) -> np.ndarray:
    """``depth`` [H, W] (NaN where unknown) with NaN wherever the depths within ``radius`` pixels span more than
    ``jump`` of the pixel's own, and within ``unknown_radius`` pixels of an unknown one."""
    import cv2

    known = np.isfinite(depth)
    out = depth.copy()
    if radius > 0:
        kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
        high = cv2.dilate(np.where(known, depth, 0.0).astype(np.float32), kernel)
        low = cv2.erode(np.where(known, depth, np.inf).astype(np.float32), kernel)
        with np.errstate(invalid="ignore"):
            out[~(high - low <= jump * depth)] = np.nan
    if unknown_radius > 0:  # beside an unmatched patch lies a jump unseen (an outline against a flat background)
        k = np.ones((2 * unknown_radius + 1, 2 * unknown_radius + 1), np.uint8)
        out[cv2.erode(known.astype(np.uint8), k) == 0] = np.nan
    return out


def stereo_depth_maps(images: Sequence[np.ndarray], Ks: np.ndarray, poses_c2w: np.ndarray,
                      z_ranges: Sequence[tuple[float, float] | None],
                      options: StereoOptions | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """One ``(depth [H, W] float32, weight [H, W] float32)`` per view (input order): the depths two partners agree
    on (weight ``options.weight``); NaN and 0 elsewhere, and everywhere in a view with fewer than two partners.
    ``z_ranges`` per view (near, far), e.g. from its triangulated points; None skips a view."""
    options = options or StereoOptions()
    poses = np.asarray(poses_c2w, dtype=np.float64)
    Ks = np.asarray(Ks, dtype=np.float64)
    if len(images) != len(poses) or len(Ks) != len(poses) or len(z_ranges) != len(poses):
        raise ValueError(f"stereo_depth_maps: {len(images)} images, {len(Ks)} K, {len(poses)} poses, "
                         f"{len(z_ranges)} depth ranges; expected one of each per view")
    medians = [np.sqrt(r[0] * r[1]) if r is not None else np.nan for r in z_ranges]
    partners = choose_partners(poses, medians, options)
    out = []
    for a, chosen in enumerate(partners):
        H, W = images[a].shape[:2]
        depth, weight = np.full((H, W), np.nan, np.float32), np.zeros((H, W), np.float32)
        if z_ranges[a] is not None and len(chosen) >= 2:
            maps = [pair_depth(images[a], Ks[a], poses[a], images[b], Ks[b], poses[b], z_ranges[a], options)
                    for b in chosen if images[b].shape[:2] == (H, W)]
            maps = [drop_depth_edges(m, options.edge_radius, options.edge_jump, options.unknown_radius) for m in maps]
            if len(maps) >= 2:
                d1, d2 = maps[0], maps[1]
                with np.errstate(invalid="ignore"):
                    agree = np.abs(d1 - d2) <= options.agreement * 0.5 * (d1 + d2)
                depth[agree] = 0.5 * (d1[agree] + d2[agree])
                weight[agree] = options.weight
        out.append((depth, weight))
    return out


def depth_range(depth: np.ndarray, margin: float = 1.25, min_points: int = 8) -> tuple[float, float] | None:
    """(near, far) of a view's sparse depth [H, W] (NaN where none): its 2nd and 98th percentiles widened by
    ``margin``; None with fewer than ``min_points`` depths."""
    z = depth[np.isfinite(depth) & (depth > 0)]
    if len(z) < min_points:
        return None
    near, far = np.percentile(z, [2, 98])
    return float(near / margin), float(far * margin)


def with_stereo_depth(sparse: Sequence[tuple[np.ndarray, np.ndarray]], images: Sequence[np.ndarray], Ks: np.ndarray,
                      poses_c2w: np.ndarray, options: StereoOptions | None = None
                      ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each view's sparse ``(depth, weight)`` (:func:`sparse_depth_maps`) filled in with stereo depth where it has
    none, its search range from the view's own sparse depth: the triangulated points keep their pixels."""
    ranges = [depth_range(d) for d, _ in sparse]
    dense = stereo_depth_maps(images, Ks, poses_c2w, ranges, options)
    out = []
    for (d_sparse, w_sparse), (d_dense, w_dense) in zip(sparse, dense):
        keep = np.isfinite(d_sparse)
        out.append((np.where(keep, d_sparse, d_dense).astype(np.float32),
                    np.where(keep, w_sparse, w_dense).astype(np.float32)))
    return out
