"""Property-based tests (hypothesis) of everything a message or a request can throw at the node: every adapter
(Image, CompressedImage, CameraInfo, poses, TF, PointCloud2), the node's edge checks over them, the labels parser
and the Query request fields. Thousands of generated inputs each, small payloads; the only exceptions allowed are
the documented named ones (ValueError subclasses: UnsupportedEncodingError, CameraModelError, LabelsError,
InputRejected, QueryRejected)."""

from __future__ import annotations

import json
import math
import traceback
from types import SimpleNamespace as NS

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import msg_adapters
from msg_adapters.images import ENCODINGS
from opennerf_core.types import LabelsError, SceneLabels
from ros2_opennerf.node import edge
from ros2_opennerf.node.services import QueryRejected, parse_request

MANY = settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
"""Generated inputs per property: the issue asks for thousands each (about 2 minutes for the module on 2 cores)."""
LEVELS = ("object", "part", "background")
OWN_PACKAGES = ("msg_adapters", "ros2_opennerf", "opennerf_core")
"""Where a documented error is raised."""

u32 = st.integers(0, 2**32 - 1)
small = st.integers(0, 12)
dims = st.one_of(small, small, u32)
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
finite = st.floats(-1e6, 1e6)
text = st.text(max_size=40)
frame_ids = st.one_of(st.just(""), st.just("world"), st.just("/world"), st.just("camera_optical_frame"), text)
encodings = st.one_of(st.sampled_from(sorted(ENCODINGS) + ["yuv422", "8UC3", "32SC1", "bayer_rggb8", ""]), text)


def stamps():
    return st.builds(lambda s, n: NS(sec=s, nanosec=n), st.integers(-(2**31), 2**31 - 1), u32)


def headers():
    return st.builds(lambda s, f: NS(stamp=s, frame_id=f), stamps(), frame_ids)


@st.composite
def images(draw):
    h, w = draw(dims), draw(dims)
    enc = draw(encodings)
    step = draw(st.one_of(st.just(w * 3), st.just(w * 2), st.just(w * 4), st.just(w), dims))
    exact = step * h if step * h <= 4096 else draw(st.integers(0, 64))
    size = draw(st.one_of(st.just(exact), st.integers(0, 256)))
    data = draw(st.binary(min_size=min(size, 4096), max_size=min(size, 4096)))
    return NS(header=draw(headers()), height=h, width=w, encoding=enc, is_bigendian=draw(st.integers(0, 255)),
              step=step, data=data)


def expect_named(call, *args):
    """``call(*args)``, or None when it refuses the input with a documented error: a ValueError (all of the adapters'
    and the edge's are) raised by this project's own code, with a message. One that a library raised inside
    (numpy's "cannot reshape", say) is an input the code failed to check, and fails the test."""
    try:
        return call(*args)
    except ValueError as exc:
        where = traceback.extract_tb(exc.__traceback__)[-1].filename
        assert str(exc) and any(f"/{pkg}/" in where for pkg in OWN_PACKAGES), (
            f"{type(exc).__name__} raised in {where}, not by the project's checks: {exc}")
        return None


@MANY
@given(msg=images())
def test_image_adapters_and_edge(msg):
    for adapter in (msg_adapters.image_to_numpy, msg_adapters.image_to_rgb):
        out = expect_named(adapter, msg)
        if out is not None:
            assert out.shape[:2] == (msg.height, msg.width)
    sample = expect_named(edge.image_sample, msg, 64 * 64)
    if sample is not None:
        stamp, rgb, _ = sample
        assert rgb.dtype == np.uint8 and rgb.shape == (msg.height, msg.width, 3) and stamp > 0
    for sample in (expect_named(edge.depth_sample, msg, 64 * 64), expect_named(edge.ids_sample, "objects", msg, 4096)):
        if sample is not None:
            assert sample[1].shape == (msg.height, msg.width)


def _encoded() -> list[bytes]:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
    out = [cv2.imencode(ext, img)[1].tobytes() for ext in (".png", ".jpg")]
    out.append(cv2.imencode(".png", img[:, :, 0])[1].tobytes())
    out.append(cv2.imencode(".png", (img[:, :, 0].astype(np.uint16) * 200))[1].tobytes())
    # A tiny PNG whose header claims 60000 x 60000 pixels (a decompression bomb without the payload).
    big = bytearray(out[0])
    big[16:24] = (60000).to_bytes(4, "big") * 2
    out.append(bytes(big))
    return out


ENCODED = _encoded()


@st.composite
def compressed(draw):
    base = draw(st.sampled_from(ENCODED))
    mode = draw(st.sampled_from(["as is", "cut", "flip", "random"]))
    data = bytearray(base)
    if mode == "cut":
        data = data[: draw(st.integers(0, len(data)))]
    elif mode == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= draw(st.integers(1, 255))
    elif mode == "random":
        data = bytearray(draw(st.binary(max_size=200)))
    fmt = draw(st.one_of(st.sampled_from(["png", "jpeg", "jpg", "rgb8; jpeg compressed bgr8", "16UC1; compressedDepth",
                                          "bmp", ""]), text))
    return NS(header=draw(headers()), format=fmt, data=bytes(data))


@MANY
@given(msg=compressed())
def test_compressed_image_adapters_and_edge(msg):
    out = expect_named(msg_adapters.compressed_to_numpy, msg)
    if out is not None:
        assert out.ndim in (2, 3)
    sample = expect_named(edge.image_sample, msg, 64 * 64)
    if sample is not None:
        assert sample[1].ndim == 3 and sample[1].shape[0] * sample[1].shape[1] <= 64 * 64


@st.composite
def camera_infos(draw):
    def values(n):
        return draw(st.one_of(st.lists(floats, min_size=n, max_size=n), st.lists(finite, min_size=0, max_size=14)))

    k = draw(st.one_of(st.builds(lambda fx, fy, cx, cy: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                                 floats, floats, finite, finite), st.just(values(9))))
    model = draw(st.one_of(st.sampled_from(["plumb_bob", "rational_polynomial", "equidistant", "", "fisheye"]), text))
    d = draw(st.one_of(st.just([]), st.lists(st.one_of(finite, floats), max_size=14)))
    return NS(header=draw(headers()), height=draw(dims), width=draw(dims), distortion_model=model, d=d, k=k,
              r=draw(st.one_of(st.just([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]), st.just(values(9)))),
              p=draw(st.one_of(st.just(k[:3] + [0.0] + k[3:6] + [0.0] + k[6:9] + [0.0] if len(k) == 9 else k),
                               st.just(values(12)))),
              binning_x=draw(small), binning_y=draw(small),
              roi=NS(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


@MANY
@given(msg=camera_infos())
def test_camera_info_adapter_and_edge(msg):
    model = expect_named(msg_adapters.camera_info_to_intrinsics, msg)
    if model is not None:
        K = np.asarray(model.K)
        assert np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0
    sample = expect_named(edge.camera_info_sample, msg, 4096 * 4096)
    if sample is not None:
        assert sample[1].width > 0 and sample[1].height > 0


def points():
    return st.builds(lambda x, y, z: NS(x=x, y=y, z=z), floats, floats, floats)


def quaternions():
    unit = st.builds(lambda a: NS(x=0.0, y=0.0, z=math.sin(a / 2), w=math.cos(a / 2)), st.floats(-7, 7))
    return st.one_of(unit, st.builds(lambda x, y, z, w: NS(x=x, y=y, z=z, w=w), floats, floats, floats, floats))


def poses():
    return st.builds(lambda p, q: NS(position=p, orientation=q), points(), quaternions())


@MANY
@given(header=headers(), pose=poses(), child=frame_ids)
def test_pose_adapters_and_edge(header, pose, child):
    for T in (expect_named(msg_adapters.pose_to_matrix, pose),):
        if T is not None:
            assert T.shape == (4, 4)
    stamped = NS(header=header, pose=pose)
    odometry = NS(header=header, child_frame_id=child, pose=NS(pose=pose, covariance=[0.0] * 36))
    sample = expect_named(edge.pose_sample, stamped, "world")
    if sample is not None:
        assert np.all(np.isfinite(sample[1])) and sample[0] >= 0
    sample = expect_named(edge.odometry_sample, odometry, "world")
    if sample is not None:
        camera = edge.OdometryCamera(None)
        camera.camera_frame = "camera_optical_frame"
        T = expect_named(camera.camera_pose, sample[1], sample[2])
        assert T is None or np.all(np.isfinite(T))


@MANY
@given(transforms=st.lists(st.builds(
    lambda h, child, t, q: NS(header=h, child_frame_id=child, transform=NS(translation=t, rotation=q)),
    headers(), frame_ids, points(), quaternions()), max_size=5), static=st.booleans())
def test_tf_adapter_and_edge(transforms, static):
    msg = NS(transforms=transforms)
    edges = expect_named(msg_adapters.tf_message_to_transforms, msg, static)
    if edges is not None:
        assert len(edges) == len(transforms)
    edges = expect_named(edge.tf_edges, msg, static)
    if edges is not None:
        assert all(np.all(np.isfinite(e.matrix)) and e.parent and e.child for e in edges)


@st.composite
def clouds(draw):
    names = st.one_of(st.sampled_from(["x", "y", "z", "rgb", "rgba", "relevancy", "intensity"]), text)
    fields = draw(st.lists(st.builds(lambda n, o, d, c: NS(name=n, offset=o, datatype=d, count=c), names,
                                     st.integers(0, 40), st.integers(0, 9), st.integers(0, 3)), max_size=6))
    point_step = draw(st.one_of(st.integers(0, 48), u32))
    width, height = draw(dims), draw(dims)
    row_step = draw(st.one_of(st.just(width * point_step), u32, small))
    size = draw(st.one_of(st.just(min(row_step * height, 2048)), st.integers(0, 256)))
    return NS(header=draw(headers()), height=height, width=width, fields=fields, is_bigendian=draw(st.booleans()),
              point_step=point_step, row_step=row_step, data=draw(st.binary(min_size=size, max_size=size)),
              is_dense=True)


@MANY
@given(msg=clouds())
def test_pointcloud2_adapter(msg):
    arrays = expect_named(msg_adapters.pointcloud2_to_arrays, msg)
    if arrays is not None:
        assert arrays["xyz"].shape == (msg.width * msg.height, 3)


def test_pointcloud2_coordinates_with_several_values_per_point_are_a_named_error():
    # Found by the fuzz test above: a y field of count 2 made the coordinates' stack fail inside numpy.
    fields = [NS(name=n, offset=0, datatype=1, count=c) for n, c in (("x", 0), ("y", 2), ("z", 0))]
    msg = NS(header=NS(stamp=NS(sec=0, nanosec=0), frame_id=""), height=1, width=1, fields=fields,
             is_bigendian=False, point_step=2, row_step=2, data=b"\x00\x00", is_dense=True)
    with pytest.raises(ValueError, match="field 'y': count 2, expected 1"):
        msg_adapters.pointcloud2_to_arrays(msg)


def test_pointcloud2_round_trip_is_exact():
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 255, (50, 3), dtype=np.uint8)
    rel = rng.random(50).astype(np.float32)
    back = msg_adapters.pointcloud2_to_arrays(msg_adapters.pointcloud2_from_arrays(xyz, rgb, rel, "world", 1))
    np.testing.assert_array_equal(back["xyz"], xyz)
    np.testing.assert_array_equal(back["rgb"], rgb)
    np.testing.assert_array_equal(back["relevancy"], rel)


# --- labels -------------------------------------------------------------------------------------------------------

json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), floats, text),
                           lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                   st.dictionaries(text, inner, max_size=4)), max_leaves=12)
ids = st.one_of(st.integers(-3, 70000).map(str), text)


@st.composite
def label_documents(draw):
    doc = {}
    if draw(st.booleans()):
        doc["objects"] = draw(st.one_of(st.dictionaries(ids, st.one_of(text, json_values), max_size=5), json_values))
    if draw(st.booleans()):
        part = st.one_of(st.fixed_dictionaries({"name": st.one_of(text, json_values),
                                                "object": st.one_of(st.integers(-2, 70000), json_values)}),
                         json_values)
        doc["parts"] = draw(st.one_of(st.dictionaries(ids, part, max_size=5), json_values))
    if draw(st.booleans()):
        doc["aliases"] = draw(st.one_of(st.dictionaries(ids, st.lists(text, max_size=3), max_size=3), json_values))
    if draw(st.booleans()):
        doc[draw(text)] = draw(json_values)
    return doc


@MANY
@given(doc=st.one_of(label_documents(), json_values))
def test_labels_parser_accepts_the_contract_and_names_everything_else(doc):
    text_in = json.dumps(doc)
    try:
        labels = SceneLabels.from_json(text_in)
    except LabelsError as exc:
        assert str(exc).startswith("/opennerf/gt/labels")
        return
    assert all(1 <= k <= 65535 and isinstance(v, str) and v.strip() for k, v in labels.objects.items())
    assert all(1 <= k <= 65535 and 1 <= o <= 65535 and n.strip() for k, (n, o) in labels.parts.items())
    assert not set(labels.objects) & set(labels.parts)
    assert SceneLabels.from_json(labels.to_json()) == labels  # what it accepts, it writes back the same


@MANY
@given(raw=st.one_of(text, st.binary(max_size=80).map(lambda b: b.decode("latin-1")),
                     st.integers(1, 3000).map(lambda n: "[" * n), st.integers(1, 3000).map(lambda n: '{"a":' * n)))
def test_labels_edge_on_arbitrary_text(raw):
    try:
        edge.labels_sample(raw)
    except edge.InputRejected as exc:
        assert exc.reason == "labels"


def test_labels_named_errors():
    for text_in, needle in (('{"parts": []}', '"parts" is a list'), ("[1, 2]", "expected an object"),
                            ('{"objects": {"0": "x"}}', "outside 1..65535"), ('{"objects": {"1": ""}}', "non-empty"),
                            ('{"objects": {"1": "a"}, "parts": {"1": {"name": "b", "object": 1}}}', "both"),
                            ('{"parts": {"2": {"name": "b"}}}', "part 2"), ("nope", "not valid JSON")):
        with pytest.raises(LabelsError, match="/opennerf/gt/labels") as info:
            SceneLabels.from_json(text_in)
        assert needle in str(info.value), (text_in, str(info.value))


# --- query requests -----------------------------------------------------------------------------------------------

@st.composite
def requests(draw):
    k = draw(st.one_of(st.lists(floats, min_size=9, max_size=9),
                       st.builds(lambda f: [f, 0.0, 64.0, 0.0, f, 48.0, 0.0, 0.0, 1.0], finite)))
    camera = NS(width=draw(st.one_of(st.just(0), dims)), height=draw(dims), k=k)
    return NS(text=draw(st.one_of(text, st.text(min_size=490, max_size=520))),
              level=draw(st.one_of(st.sampled_from(["", "auto", "object", "part", "background", " part "]), text)),
              threshold=draw(st.floats(width=32)), negatives=draw(st.lists(text, max_size=4)),
              render_image=draw(st.booleans()), camera=camera, view_pose=draw(poses()), max_points=draw(u32))


@MANY
@given(req=requests())
def test_query_request_fields_are_checked_with_named_errors(req):
    try:
        q = parse_request(req, LEVELS)
    except QueryRejected:
        return
    assert 0 < len(q.text) <= 500 and q.level in ("auto", *LEVELS) and math.isfinite(q.threshold)
    assert q.threshold >= 0 and all(q.negatives)
    if q.view is not None:
        K, c2w, w, h = q.view
        assert w * h <= 4096 * 4096 and K[0, 0] > 0 and np.all(np.isfinite(c2w))


def test_query_request_fields_through_a_real_message():
    """The same checks on an rclpy Query.Request (the generated strategy mirrors its field types)."""
    from opennerf_interfaces.srv import Query

    req = Query.Request(text="  mug ", level="part", threshold=0.3, negatives=["thing"], max_points=7)
    q = parse_request(req, LEVELS)
    assert (q.text, q.level, q.negatives, q.max_points, q.view) == ("mug", "part", ["thing"], 7, None)
    req.camera.width, req.camera.height = 64, 48
    with pytest.raises(QueryRejected, match="camera.k"):
        parse_request(req, LEVELS)


def test_odometry_child_frame_is_mapped_by_the_extrinsic_or_refused():
    from ros2_opennerf.node import parse_extrinsic

    T_child = np.eye(4)
    T_child[:3, 3] = [1.0, 2.0, 0.0]
    # The camera 10 cm above the child frame, rotated 90 degrees about z.
    camera = edge.OdometryCamera(parse_extrinsic("0 0 0.1 0 0 0.7071068 0.7071068"))
    T = camera.camera_pose(T_child, "base_link")
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 0.1], atol=1e-9)
    np.testing.assert_allclose(T[:3, 0], [0.0, 1.0, 0.0], atol=1e-6)
    unmapped = edge.OdometryCamera(None)
    with pytest.raises(edge.InputRejected, match="no image yet"):
        unmapped.camera_pose(T_child, "base_link")
    unmapped.camera_frame = "camera_optical_frame"
    with pytest.raises(edge.InputRejected, match="camera_frame_extrinsic"):
        unmapped.camera_pose(T_child, "base_link")
    np.testing.assert_array_equal(unmapped.camera_pose(T_child, "camera_optical_frame"), T_child)
    np.testing.assert_array_equal(unmapped.camera_pose(T_child, ""), T_child)
    # /tf_static joining the child frame to the camera's.
    E = parse_extrinsic("0.2 0 0 0 0 0 1")
    unmapped.static_tf.add("base_link", "camera_optical_frame", 0, E, static=True)
    np.testing.assert_allclose(unmapped.camera_pose(T_child, "base_link")[:3, 3], [1.2, 2.0, 0.0], atol=1e-9)
    for bad in ("1 2 3", "0 0 0 0 0 0 0", "a b c d e f g", "0 0 nan 0 0 0 1"):
        with pytest.raises(ValueError, match="camera_frame_extrinsic"):
            parse_extrinsic(bad)
