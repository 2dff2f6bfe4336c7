"""msg_adapters on rclpy messages and on the same data decoded from an in-memory MCAP (mcap_ros2 + our schemas)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages
from mcap_ros2.writer import Writer
from scipy.spatial.transform import Rotation

import msg_adapters as ma
from msg_adapters.errors import UnsupportedEncodingError
from msg_adapters.schemas import ros2msg_schema

RNG = np.random.default_rng(42)


def via_mcap(type_name: str, *messages: dict):
    """Write dict messages to an in-memory MCAP and return them decoded (mcap_ros2's duck-typed objects)."""
    buf = io.BytesIO()
    with Writer(buf) as writer:
        schema = writer.register_msgdef(type_name, ros2msg_schema(type_name))
        for i, message in enumerate(messages):
            writer.write_message("/t", schema, message, log_time=i)
    buf.seek(0)
    decoded = [m.ros_msg for m in read_ros2_messages(buf)]
    return decoded[0] if len(decoded) == 1 else decoded


def random_image(encoding: str, h: int = 5, w: int = 7) -> np.ndarray:
    kind, channels = ma.images.ENCODINGS[encoding]
    shape = (h, w) if channels == 1 else (h, w, channels)
    if kind == "f4":
        return RNG.normal(size=shape).astype(np.float32)
    return RNG.integers(0, np.iinfo(np.dtype(kind)).max + 1, size=shape).astype(np.dtype(kind))


# --- raw images -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", list(ma.images.ENCODINGS))
def test_image_round_trip_rclpy_and_mcap(encoding):
    array = random_image(encoding)
    msg = ma.numpy_to_image(array, encoding, stamp_ns=1_500_000_123, frame_id="cam")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1, 500_000_123, "cam")
    np.testing.assert_array_equal(ma.image_to_numpy(msg), array)
    decoded = via_mcap("sensor_msgs/msg/Image", ma.numpy_to_image_dict(array, encoding, 1_500_000_123, "cam"))
    out = ma.image_to_numpy(decoded)
    assert out.dtype == array.dtype and out.shape == array.shape
    np.testing.assert_array_equal(out, array)
    assert ma.stamp_to_ns(decoded.header.stamp) == 1_500_000_123


@pytest.mark.parametrize("encoding", ["rgb8", "mono16", "32FC1"])
def test_step_padding_is_skipped(encoding):
    array = random_image(encoding)
    d = ma.numpy_to_image_dict(array, encoding)
    row = d["step"]
    rows = np.frombuffer(d["data"], np.uint8).reshape(array.shape[0], row)
    padded = np.concatenate([rows, np.full((rows.shape[0], 6), 0xAB, np.uint8)], axis=1)
    d.update(step=row + 6, data=padded.tobytes())
    np.testing.assert_array_equal(ma.image_to_numpy(via_mcap("sensor_msgs/msg/Image", d)), array)
    msg = ma.numpy_to_image(array, encoding)
    msg.step, msg.data = row + 6, padded.tobytes()
    np.testing.assert_array_equal(ma.image_to_numpy(msg), array)


@pytest.mark.parametrize(("encoding", "big"), [("mono16", ">u2"), ("16UC1", ">u2"), ("32FC1", ">f4")])
def test_big_endian(encoding, big):
    array = random_image(encoding)
    d = ma.numpy_to_image_dict(array, encoding)
    d.update(is_bigendian=1, data=array.astype(big).tobytes())
    out = ma.image_to_numpy(via_mcap("sensor_msgs/msg/Image", d))
    assert out.dtype.isnative
    np.testing.assert_array_equal(out, array)


def test_image_to_rgb_from_every_colour_encoding():
    rgb = random_image("rgb8")
    alpha = RNG.integers(0, 256, size=rgb.shape[:2] + (1,), dtype=np.uint8)
    cases = {
        "rgb8": rgb,
        "bgr8": rgb[:, :, ::-1],
        "rgba8": np.concatenate([rgb, alpha], axis=2),
        "bgra8": np.concatenate([rgb[:, :, ::-1], alpha], axis=2),
    }
    for encoding, array in cases.items():
        np.testing.assert_array_equal(ma.image_to_rgb(ma.numpy_to_image(array, encoding)), rgb, err_msg=encoding)
        decoded = via_mcap("sensor_msgs/msg/Image", ma.numpy_to_image_dict(array, encoding))
        np.testing.assert_array_equal(ma.image_to_rgb(decoded), rgb, err_msg=encoding)
    gray = random_image("mono8")
    np.testing.assert_array_equal(ma.image_to_rgb(ma.numpy_to_image(gray, "mono8")), np.stack([gray] * 3, axis=2))
    gray16 = random_image("mono16")
    expected = np.stack([(gray16 >> 8).astype(np.uint8)] * 3, axis=2)
    np.testing.assert_array_equal(ma.image_to_rgb(ma.numpy_to_image(gray16, "mono16")), expected)


def test_unsupported_encoding_names_it_and_the_supported_ones():
    d = ma.numpy_to_image_dict(random_image("rgb8"), "rgb8")
    d["encoding"] = "yuv422"
    with pytest.raises(UnsupportedEncodingError, match=r"'yuv422'.*supported: rgb8, bgr8") as info:
        ma.image_to_numpy(via_mcap("sensor_msgs/msg/Image", d))
    assert isinstance(info.value, ValueError) and info.value.encoding == "yuv422"
    with pytest.raises(UnsupportedEncodingError, match="'32FC1'.*mono16"):
        ma.image_to_rgb(ma.numpy_to_image(random_image("32FC1"), "32FC1"))
    with pytest.raises(UnsupportedEncodingError, match="'8UC3'"):
        ma.numpy_to_image(random_image("rgb8"), "8UC3")


def test_size_mismatches_name_the_field():
    d = ma.numpy_to_image_dict(random_image("rgb8"), "rgb8")
    with pytest.raises(ValueError, match="step"):
        ma.image_to_numpy(via_mcap("sensor_msgs/msg/Image", {**d, "step": d["step"] - 1}))
    with pytest.raises(ValueError, match="data"):
        ma.image_to_numpy(via_mcap("sensor_msgs/msg/Image", {**d, "data": d["data"][:-3]}))
    with pytest.raises(ValueError, match="data"):
        ma.image_to_numpy(via_mcap("sensor_msgs/msg/Image", {**d, "height": d["height"] + 1}))
    with pytest.raises(ValueError, match=r"expected shape \[H, W, 3\]"):
        ma.numpy_to_image(random_image("mono8"), "rgb8")
    with pytest.raises(ValueError, match="expected dtype uint16"):
        ma.numpy_to_image(random_image("mono8"), "mono16")


# --- compressed images -----------------------------------------------------------------------------------------


def smooth_rgb(h: int = 32, w: int = 48) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return np.stack([u * 5, v * 7, (u + v) * 3], axis=2).clip(0, 255).astype(np.uint8)


def test_png_is_lossless_rclpy_and_mcap():
    rgb = random_image("rgb8", 9, 11)
    np.testing.assert_array_equal(ma.compressed_to_numpy(ma.numpy_to_compressed(rgb, "png")), rgb)
    decoded = via_mcap("sensor_msgs/msg/CompressedImage", ma.numpy_to_compressed_dict(rgb, "png", 7, "cam"))
    np.testing.assert_array_equal(ma.image_to_rgb(decoded), rgb)
    assert decoded.header.frame_id == "cam" and ma.stamp_to_ns(decoded.header.stamp) == 7
    gray16 = random_image("mono16")
    np.testing.assert_array_equal(ma.compressed_to_numpy(ma.numpy_to_compressed(gray16, "png")), gray16)


def test_jpeg_is_close_and_accepts_image_transport_format():
    rgb = smooth_rgb()
    msg = ma.numpy_to_compressed(rgb, "jpeg", quality=95)
    assert bytes(msg.data[:2]) == b"\xff\xd8"
    for decoded in (msg, via_mcap("sensor_msgs/msg/CompressedImage", ma.numpy_to_compressed_dict(rgb, "jpeg"))):
        out = ma.image_to_rgb(decoded)
        assert out.shape == rgb.shape and out.dtype == np.uint8
        assert np.abs(out.astype(int) - rgb).mean() < 3.0
    d = ma.numpy_to_compressed_dict(rgb, "jpeg")
    d["format"] = "rgb8; jpeg compressed bgr8"
    assert ma.image_to_rgb(via_mcap("sensor_msgs/msg/CompressedImage", d)).shape == rgb.shape
    gray = smooth_rgb()[:, :, 0]
    out = ma.image_to_rgb(ma.numpy_to_compressed(gray, "jpeg"))
    assert out.shape == gray.shape + (3,) and np.abs(out[:, :, 1].astype(int) - gray).mean() < 3.0


def test_opencv_decoding_matches_pillow_for_other_png_modes():
    """RGBA, palette, grey + alpha and 16-bit colour PNGs (written by Pillow) decode as Pillow reads them."""
    from PIL import Image

    rgba = RNG.integers(0, 256, size=(9, 11, 4), dtype=np.uint8)
    images = {
        "RGBA": Image.fromarray(rgba, "RGBA"),
        "P": Image.fromarray(rgba[..., :3]).quantize(16),
        "LA": Image.fromarray(rgba[..., :2], "LA"),
    }
    for mode, img in images.items():
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        msg = via_mcap("sensor_msgs/msg/CompressedImage", {"header": ma.header_dict(), "format": "png",
                                                          "data": buf.getvalue()})
        np.testing.assert_array_equal(ma.compressed_to_numpy(msg), np.asarray(img.convert("RGB")), err_msg=mode)
    import cv2  # Pillow cannot write 16-bit colour; OpenCV can (BGR order in the file's writer)

    rgb16 = RNG.integers(0, 65536, size=(5, 6, 3)).astype(np.uint16)
    ok, png16 = cv2.imencode(".png", rgb16[..., ::-1])
    msg = via_mcap("sensor_msgs/msg/CompressedImage", {"header": ma.header_dict(), "format": "png",
                                                      "data": png16.tobytes()})
    np.testing.assert_array_equal(ma.compressed_to_numpy(msg), (rgb16 >> 8).astype(np.uint8))


def test_compressed_errors():
    d = ma.numpy_to_compressed_dict(smooth_rgb(), "png")
    with pytest.raises(UnsupportedEncodingError, match="'tiff'.*jpeg, png"):
        ma.compressed_to_numpy(via_mcap("sensor_msgs/msg/CompressedImage", {**d, "format": "tiff"}))
    with pytest.raises(UnsupportedEncodingError, match="compressedDepth"):
        ma.compressed_to_numpy(via_mcap("sensor_msgs/msg/CompressedImage", {**d, "format": "16UC1; compressedDepth"}))
    with pytest.raises(ValueError, match="cannot decode as png"):
        ma.compressed_to_numpy(via_mcap("sensor_msgs/msg/CompressedImage", {**d, "data": b"not a png"}))
    with pytest.raises(ValueError, match="expected"):
        ma.numpy_to_compressed(np.zeros((4, 4, 3), np.float32), "jpeg")


# --- camera info and undistortion ------------------------------------------------------------------------------

K = np.array([[120.0, 0.0, 63.5], [0.0, 118.0, 47.0], [0.0, 0.0, 1.0]])
D = np.array([-0.25, 0.08, 0.001, -0.0015, 0.01])


def test_camera_info_round_trip_rclpy_and_mcap():
    msg = ma.intrinsics_to_camera_info(K, 128, 96, D, frame_id="cam", stamp_ns=5)
    d = ma.intrinsics_to_camera_info_dict(K, 128, 96, D, frame_id="cam", stamp_ns=5)
    for m in (msg, via_mcap("sensor_msgs/msg/CameraInfo", d)):
        model = ma.camera_info_to_intrinsics(m)
        np.testing.assert_array_equal(model.K, K)
        np.testing.assert_array_equal(model.D, D)
        assert (model.width, model.height, model.distortion_model) == (128, 96, "plumb_bob")
        np.testing.assert_array_equal(np.asarray(m.p).reshape(3, 4)[:, :3], K)
    with pytest.raises(ValueError, match="CameraInfo k"):
        ma.camera_info_to_intrinsics(via_mcap("sensor_msgs/msg/CameraInfo", {**d, "k": [0.0] * 9}))


def test_distort_points_matches_opencv_formula_and_inverts():
    model = ma.CameraModel(K=K, width=128, height=96, distortion_model="plumb_bob", D=D)
    uv = np.array([[10.0, 12.0], [100.0, 80.0], [63.5, 47.0], [120.0, 5.0]])
    k1, k2, p1, p2, k3 = D
    x, y = (uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    expected = np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)
    np.testing.assert_allclose(ma.distort_points(uv, model), expected, atol=1e-12)
    np.testing.assert_allclose(ma.undistort_points(expected, model), uv, atol=1e-6)
    rational = ma.CameraModel(K=K, width=128, height=96, distortion_model="rational_polynomial", D=[*D, 0.01, 0.002, 0])
    np.testing.assert_allclose(ma.undistort_points(ma.distort_points(uv, rational), rational), uv, atol=1e-6)


def _blob_image(centres: np.ndarray, h: int, w: int, sigma: float = 1.5) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w))
    for cu, cv in centres:
        img += np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma**2))
    return img


def test_undistorted_image_puts_distorted_points_back():
    model = ma.CameraModel(K=K, width=128, height=96, distortion_model="plumb_bob", D=D)
    ideal = np.array([[20.0, 15.0], [105.0, 20.0], [30.0, 80.0], [100.0, 75.0], [64.0, 48.0]])
    raw = _blob_image(ma.distort_points(ideal, model), 96, 128)
    for img in (raw.astype(np.float32), (raw * 200).clip(0, 255).astype(np.uint8)):
        out, K_new = ma.undistort_image(img, model)
        np.testing.assert_array_equal(K_new, K)
        assert out.shape == img.shape and out.dtype == img.dtype
        v, u = np.mgrid[0:96, 0:128]
        for cu, cv in ideal:
            window = (np.abs(u - cu) <= 5) & (np.abs(v - cv) <= 5)
            weights = out.astype(np.float64) * window
            centroid = np.array([(weights * u).sum(), (weights * v).sum()]) / weights.sum()
            assert np.linalg.norm(centroid - [cu, cv]) < 0.5, (cu, cv, centroid)


def test_undistort_nearest_keeps_values_and_zero_d_is_identity():
    model = ma.CameraModel(K=K, width=128, height=96, D=D)
    ids = RNG.integers(0, 6, size=(96, 128)).astype(np.uint16)
    out, _ = ma.undistort_image(ids, model, interpolation="nearest")
    assert set(np.unique(out)) <= set(np.unique(ids))
    rgb = RNG.integers(0, 256, size=(96, 128, 3), dtype=np.uint8)
    out, K_new = ma.undistort_image(rgb, ma.CameraModel(K=K, width=128, height=96, D=np.zeros(5)))
    assert out is rgb
    with pytest.raises(ValueError, match="does not match"):
        ma.undistort_image(rgb[:10], model)


def test_bad_calibrations_are_named_errors():
    d = ma.intrinsics_to_camera_info_dict(K, 128, 96, D)
    with pytest.raises(ma.UnsupportedDistortionModelError, match="'fov' is not supported; supported: plumb_bob, "
                                                                 "rational_polynomial, equidistant"):
        ma.camera_info_to_intrinsics(via_mcap("sensor_msgs/msg/CameraInfo", {**d, "distortion_model": "fov"}))
    # An all-zero D names no distortion: any model name is fine then (uncalibrated simulators publish "").
    assert not ma.camera_info_to_intrinsics(
        via_mcap("sensor_msgs/msg/CameraInfo", {**d, "distortion_model": "", "d": []})).needs_rectification
    bad = {
        "d": {"d": [float("nan"), 0, 0, 0, 0]},  # today's black image
        "d ": {"d": [0.1, float("inf"), 0, 0, 0]},
        "k": {"k": [120.0, 0, 63.5, 0, -118.0, 47.0, 0, 0, 1]},
        "p": {"p": [float("nan")] + [0.0] * 11},
    }
    for field, change in bad.items():
        with pytest.raises(ma.InvalidCalibrationError, match=f"CameraInfo {field.strip()}:"):
            ma.camera_info_to_intrinsics(via_mcap("sensor_msgs/msg/CameraInfo", {**d, **change}))
    with pytest.raises(ma.InvalidCalibrationError, match="'equidistant' has 4 coefficients, got 5"):
        ma.CameraModel(K=K, width=128, height=96, distortion_model="equidistant", D=D)
    with pytest.raises(ma.InvalidCalibrationError, match="'rational_polynomial' has 8 coefficients, got 5"):
        ma.CameraModel(K=K, width=128, height=96, distortion_model="rational_polynomial", D=D)
    with pytest.raises(ma.InvalidCalibrationError, match="CameraInfo r: expected a rotation"):
        ma.CameraModel(K=K, width=128, height=96, D=D, R=np.diag([1.0, 1.0, -1.0]))
    assert issubclass(ma.CameraModelError, ValueError)


# --- poses -----------------------------------------------------------------------------------------------------


def _pose_dict(q, t):
    return {"position": dict(zip("xyz", t)), "orientation": dict(zip("xyzw", q))}


def test_pose_conversions_against_scipy():
    from geometry_msgs.msg import PoseStamped

    for _ in range(5):
        q = Rotation.random(random_state=RNG.integers(1 << 31)).as_quat()
        t = RNG.normal(size=3).tolist()
        expected = np.eye(4)
        expected[:3, :3], expected[:3, 3] = Rotation.from_quat(q).as_matrix(), t
        scaled = (q * 3.0).tolist()  # not unit: must be normalised
        decoded = via_mcap(
            "geometry_msgs/msg/PoseStamped", {"header": ma.header_dict(9, "map"), "pose": _pose_dict(scaled, t)}
        )
        np.testing.assert_allclose(ma.pose_stamped_to_matrix(decoded), expected, atol=1e-12)
        msg = PoseStamped()
        msg.pose = ma.matrix_to_pose(expected)
        np.testing.assert_allclose(ma.pose_stamped_to_matrix(msg), expected, atol=1e-12)
        pose = via_mcap("geometry_msgs/msg/Pose", ma.matrix_to_pose_dict(expected))
        np.testing.assert_allclose(ma.pose_to_matrix(pose), expected, atol=1e-12)


def test_transform_odometry_and_tf_message():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    T[:3, 3] = [1, 2, 3]
    ts = ma.matrix_to_transform_stamped_dict(T, "odom", "base", 2_000_000_001)
    np.testing.assert_allclose(ma.transform_to_matrix(via_mcap("geometry_msgs/msg/TransformStamped", ts)), T)
    np.testing.assert_allclose(ma.transform_to_matrix(ma.matrix_to_transform_stamped(T, "odom", "base")), T)
    np.testing.assert_allclose(ma.transform_to_matrix(via_mcap("geometry_msgs/msg/Transform", ts["transform"])), T)
    odom = {"header": ma.header_dict(0, "odom"), "child_frame_id": "base", "pose": {"pose": ma.matrix_to_pose_dict(T)}}
    np.testing.assert_allclose(ma.odometry_to_matrix(via_mcap("nav_msgs/msg/Odometry", odom)), T, atol=1e-12)
    other = ma.matrix_to_transform_stamped_dict(np.eye(4), "/base", "camera", 5)
    tf = via_mcap("tf2_msgs/msg/TFMessage", {"transforms": [ts, other]})
    edges = ma.tf_message_to_transforms(tf, static=True)
    assert [(e.parent, e.child, e.stamp_ns, e.static) for e in edges] == [
        ("odom", "base", 2_000_000_001, True),
        ("base", "camera", 5, True),
    ]
    np.testing.assert_allclose(edges[0].matrix, T, atol=1e-12)


def test_bad_quaternions_raise():
    for q in ([0.0, 0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match="NaN or zero-norm"):
            ma.pose_to_matrix(via_mcap("geometry_msgs/msg/Pose", _pose_dict(q, [0, 0, 0])))
    bad = ma.matrix_to_transform_stamped_dict(np.eye(4), "a", "b")
    bad["transform"]["rotation"]["w"] = 0.0
    with pytest.raises(ValueError, match=r"transforms\[0\] \('a' -> 'b'\)"):
        ma.tf_message_to_transforms(via_mcap("tf2_msgs/msg/TFMessage", {"transforms": [bad]}))


def test_stamps():
    for ns in (0, 1, 999_999_999, 1_700_000_000_123_456_789):
        d = ma.ns_to_stamp_dict(ns)
        assert 0 <= d["nanosec"] < 1_000_000_000
        assert ma.stamp_to_ns(via_mcap("std_msgs/msg/Header", {"stamp": d, "frame_id": ""}).stamp) == ns


# --- point clouds ----------------------------------------------------------------------------------------------


def _cloud(n: int = 50):
    xyz = RNG.normal(size=(n, 3)).astype(np.float32)
    rgb = RNG.integers(0, 256, size=(n, 3), dtype=np.uint8)
    relevancy = RNG.random(n).astype(np.float32)
    return xyz, rgb, relevancy


def test_pointcloud2_round_trip_rclpy_and_mcap():
    xyz, rgb, relevancy = _cloud()
    msg = ma.pointcloud2_from_arrays(xyz, rgb, relevancy, frame_id="map", stamp_ns=11)
    d = ma.pointcloud2_from_arrays_dict(xyz, rgb, relevancy, frame_id="map", stamp_ns=11)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "rgb", "relevancy"] and msg.point_step == 20
    for m in (msg, via_mcap("sensor_msgs/msg/PointCloud2", d)):
        out = ma.pointcloud2_to_arrays(m)
        np.testing.assert_array_equal(out["xyz"], xyz)
        np.testing.assert_array_equal(out["rgb"], rgb)
        np.testing.assert_array_equal(out["relevancy"], relevancy)
    # PCL packing: the float's bits are 0x00RRGGBB.
    bits = np.frombuffer(bytes(msg.data), np.uint32).reshape(-1, 5)[:, 3]
    expected = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
    np.testing.assert_array_equal(bits, expected)
    only_xyz = ma.pointcloud2_to_arrays(via_mcap("sensor_msgs/msg/PointCloud2", ma.pointcloud2_from_arrays_dict(xyz)))
    assert only_xyz["rgb"] is None and only_xyz["relevancy"] is None
    np.testing.assert_array_equal(only_xyz["xyz"], xyz)


@pytest.mark.parametrize("order", ["<", ">"])
def test_pointcloud2_reordered_padded_fields(order):
    """relevancy first, rgb as uint32, x last, 4 pad bytes per point and 8 per row, 2 rows (organised)."""
    from sensor_msgs.msg import PointCloud2, PointField

    xyz, rgb, relevancy = _cloud(6)
    dtype = np.dtype(
        {
            "names": ["relevancy", "rgb", "z", "y", "x"],
            "formats": [order + "f4", order + "u4", order + "f4", order + "f4", order + "f4"],
            "offsets": [0, 4, 8, 12, 16],
            "itemsize": 24,
        }
    )
    points = np.zeros(6, dtype)
    points["relevancy"], points["z"], points["y"], points["x"] = relevancy, xyz[:, 2], xyz[:, 1], xyz[:, 0]
    points["rgb"] = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
    rows = np.frombuffer(points.tobytes(), np.uint8).reshape(2, 3 * 24)
    data = np.concatenate([rows, np.full((2, 8), 0xEE, np.uint8)], axis=1).tobytes()
    fields = [
        {"name": n, "offset": o, "datatype": 6 if n == "rgb" else 7, "count": 1}
        for n, o in zip(dtype.names, [0, 4, 8, 12, 16])
    ]
    d = {
        "header": ma.header_dict(0, "map"), "height": 2, "width": 3, "fields": fields,
        "is_bigendian": order == ">", "point_step": 24, "row_step": 3 * 24 + 8, "data": data, "is_dense": True,
    }  # fmt: skip
    msg = PointCloud2(height=2, width=3, is_bigendian=order == ">", point_step=24, row_step=80, is_dense=True)
    msg.fields = [PointField(**f) for f in fields]
    msg.data = data
    for m in (msg, via_mcap("sensor_msgs/msg/PointCloud2", d)):
        out = ma.pointcloud2_to_arrays(m)
        np.testing.assert_array_equal(out["xyz"], xyz)
        np.testing.assert_array_equal(out["rgb"], rgb)
        np.testing.assert_array_equal(out["relevancy"], relevancy)
    with pytest.raises(ValueError, match="missing x"):
        ma.pointcloud2_to_arrays(via_mcap("sensor_msgs/msg/PointCloud2", {**d, "fields": fields[:4]}))
    with pytest.raises(ValueError, match="exceeds point_step"):
        ma.pointcloud2_to_arrays(via_mcap("sensor_msgs/msg/PointCloud2", {**d, "point_step": 16}))
    with pytest.raises(ValueError, match="data"):
        ma.pointcloud2_to_arrays(via_mcap("sensor_msgs/msg/PointCloud2", {**d, "data": data[:-10]}))


# --- messages decoded by rosbags (the .db3 path) -----------------------------------------------------------------


def test_rosbags_decoded_messages_work_too():
    from rclpy.serialization import serialize_message
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_KILTED)
    image = random_image("bgr8")
    decoded = store.deserialize_cdr(serialize_message(ma.numpy_to_image(image, "bgr8")), "sensor_msgs/msg/Image")
    np.testing.assert_array_equal(ma.image_to_rgb(decoded), image[:, :, ::-1])
    xyz, rgb, relevancy = _cloud(7)
    cloud = ma.pointcloud2_from_arrays(xyz, rgb, relevancy)
    out = ma.pointcloud2_to_arrays(store.deserialize_cdr(serialize_message(cloud), "sensor_msgs/msg/PointCloud2"))
    np.testing.assert_array_equal(out["rgb"], rgb)
    info = store.deserialize_cdr(
        serialize_message(ma.intrinsics_to_camera_info(K, 128, 96, D)), "sensor_msgs/msg/CameraInfo"
    )
    np.testing.assert_array_equal(ma.camera_info_to_intrinsics(info).D, D)


def test_msg_adapters_is_a_leaf_library():
    """Importing every msg_adapters module pulls in no opennerf_core or ros2_opennerf module."""
    import subprocess
    import sys

    code = (
        "import importlib, pkgutil, sys, msg_adapters\n"
        "for info in pkgutil.walk_packages(msg_adapters.__path__, 'msg_adapters.'):\n"
        "    importlib.import_module(info.name)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('opennerf_core', 'ros2_opennerf')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
