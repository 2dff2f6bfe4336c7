"""opennerf_interfaces: the Query.srv definition, both package manifests, and a real rclpy round trip."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SRV = REPO / "opennerf_interfaces" / "srv" / "Query.srv"
DOMAIN_ID = 21  # this file's ROS domain (range 21-25)

REQUEST_FIELDS = [
    ("text", "string"),
    ("negatives", "string[]"),
    ("level", "string"),
    ("threshold", "float32"),
    ("render_image", "bool"),
    ("camera", "sensor_msgs/CameraInfo"),
    ("view_pose", "geometry_msgs/Pose"),
    ("max_points", "uint32"),
]
RESPONSE_FIELDS = [
    ("success", "bool"),
    ("message", "string"),
    ("cloud", "sensor_msgs/PointCloud2"),
    ("relevancy", "sensor_msgs/Image"),
    ("overlay", "sensor_msgs/Image"),
    ("max_relevancy", "float32"),
    ("level_used", "string"),
    ("centroid", "geometry_msgs/Point"),
    ("box_pose", "geometry_msgs/Pose"),
    ("box_size", "geometry_msgs/Vector3"),
    ("num_points", "uint32"),
    ("found", "bool"),
    ("score", "float32"),
    ("candidate_centroids", "geometry_msgs/Point[]"),
    ("candidate_scores", "float32[]"),
]


def parse_query_srv():
    from rosidl_adapter.parser import parse_service_string

    return parse_service_string("opennerf_interfaces", "Query", SRV.read_text())


def test_query_srv_fields_names_and_types():
    spec = parse_query_srv()
    assert [(f.name, str(f.type)) for f in spec.request.fields] == REQUEST_FIELDS
    assert [(f.name, str(f.type)) for f in spec.response.fields] == RESPONSE_FIELDS


def test_query_srv_every_field_is_commented():
    spec = parse_query_srv()
    for field in spec.request.fields + spec.response.fields:
        assert field.annotations.get("comment"), f"Query.srv field {field.name!r} has no comment"


def test_query_srv_converts_to_idl(tmp_path):
    # The same conversion rosidl_generate_interfaces runs first: a bad .srv fails here, without CMake.
    from rosidl_adapter.srv import convert_srv_to_idl

    pkg_dir = tmp_path / "opennerf_interfaces"
    (pkg_dir / "srv").mkdir(parents=True)
    (pkg_dir / "srv" / "Query.srv").write_text(SRV.read_text())
    idl = convert_srv_to_idl(pkg_dir, "opennerf_interfaces", Path("srv/Query.srv"), tmp_path / "out")
    text = idl.read_text()
    assert "module opennerf_interfaces" in text
    assert "sensor_msgs::msg::PointCloud2 cloud;" in text
    assert "sequence<string> negatives;" in text


def test_interfaces_package_xml():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / "opennerf_interfaces" / "package.xml"))
    assert pkg.name == "opennerf_interfaces"
    assert pkg.package_format == 3
    assert pkg.get_build_type() == "ament_cmake"
    assert [g.name for g in pkg.member_of_groups] == ["rosidl_interface_packages"]
    depends = {d.name for d in pkg.build_depends} & {d.name for d in pkg.exec_depends}
    assert {"sensor_msgs", "geometry_msgs"} <= depends
    assert {"ament_cmake", "rosidl_default_generators"} <= {d.name for d in pkg.buildtool_depends}
    assert "rosidl_default_runtime" in {d.name for d in pkg.exec_depends}


def test_ros2_opennerf_package_xml():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / "package.xml"))
    assert pkg.name == "ros2_opennerf"
    assert pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    expected = {"rclpy", "sensor_msgs", "std_msgs", "geometry_msgs", "std_srvs", "nav_msgs", "opennerf_interfaces"}
    assert expected <= {d.name for d in pkg.exec_depends}
    assert "python3-pytest" in {d.name for d in pkg.test_depends}


def import_query():
    """The built service type. Skips only when opennerf_interfaces is not built into this environment (and never
    under CI, where scripts/test.sh always builds it); a built but broken package fails."""
    # The source folder opennerf_interfaces/ at the repo root is importable as a namespace package (no origin);
    # the built one is a regular package in site-packages.
    spec = importlib.util.find_spec("opennerf_interfaces")
    if spec is None or spec.origin is None:
        message = "opennerf_interfaces is not built into this environment: run scripts/build_interfaces.sh"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    from opennerf_interfaces.srv import Query

    return Query


def test_built_query_matches_srv():
    Query = import_query()
    # The generated python names fields as the .srv does; compare with the parsed definition.
    spec = parse_query_srv()
    assert list(Query.Request.get_fields_and_field_types()) == [f.name for f in spec.request.fields]
    assert list(Query.Response.get_fields_and_field_types()) == [f.name for f in spec.response.fields]
    assert Query.Request.get_fields_and_field_types()["negatives"] == "sequence<string>"
    assert Query.Response.get_fields_and_field_types()["cloud"] == "sensor_msgs/PointCloud2"


def make_response(Query, request):
    """A response with a 3-point cloud (x, y, z, relevancy float32) and a 2x3 32FC1 + rgb8 image pair."""
    from sensor_msgs.msg import Image, PointCloud2, PointField

    points = np.array([[0.0, 1.0, 2.0, 0.9], [1.5, -1.0, 0.25, 0.7], [3.0, 3.0, 3.0, 0.55]], dtype="<f4")  # [N, 4]
    cloud = PointCloud2()
    cloud.header.frame_id = "map"
    cloud.height, cloud.width = 1, len(points)
    cloud.fields = [
        PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
        for i, name in enumerate(("x", "y", "z", "relevancy"))
    ]
    cloud.is_bigendian = False
    cloud.point_step, cloud.row_step = 16, 16 * len(points)
    cloud.data = points.tobytes()
    cloud.is_dense = True

    relevancy = np.array([[0.0, 0.25, 0.5], [0.75, 1.0, 0.125]], dtype="<f4")  # [H, W]
    rel_msg = Image(height=2, width=3, encoding="32FC1", is_bigendian=0, step=12, data=relevancy.tobytes())
    overlay = (np.arange(2 * 3 * 3, dtype=np.uint8) * 10).reshape(2, 3, 3)  # [H, W, 3]
    ovl_msg = Image(height=2, width=3, encoding="rgb8", is_bigendian=0, step=9, data=overlay.tobytes())

    response = Query.Response()
    response.success = True
    response.message = f"matched {request.text!r} against {list(request.negatives)}"
    response.cloud, response.relevancy, response.overlay = cloud, rel_msg, ovl_msg
    response.max_relevancy = float(points[:, 3].max())
    response.level_used = "part" if request.level == "auto" else request.level
    response.centroid.x, response.centroid.y, response.centroid.z = (float(v) for v in points[:, :3].mean(axis=0))
    response.box_size.x, response.box_size.y, response.box_size.z = (float(v) for v in np.ptp(points[:, :3], axis=0))
    response.box_pose.orientation.w = 1.0
    response.num_points = len(points)
    return response, points, relevancy, overlay


@pytest.fixture
def ros_context(monkeypatch):
    import rclpy

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOCALHOST_ONLY", "1")
    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN_ID))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    try:
        yield context
    finally:
        rclpy.shutdown(context=context)


def test_query_service_round_trip(ros_context):
    Query = import_query()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    received = []

    def handle(request, response):
        received.append(request)
        built, *_ = make_response(Query, request)
        return built

    server_node = rclpy.create_node("test_query_server", context=ros_context)
    client_node = rclpy.create_node("test_query_client", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(server_node)
    executor.add_node(client_node)
    try:
        server_node.create_service(Query, "/test_interfaces/query", handle)
        client = client_node.create_client(Query, "/test_interfaces/query")
        assert client.wait_for_service(timeout_sec=20.0), "the Query service did not appear within 20 s"

        request = Query.Request(text="red mug", negatives=["object", "stuff"], level="auto", threshold=0.5)
        request.render_image = True
        request.camera.width, request.camera.height = 3, 2
        request.camera.k = [2.0, 0.0, 1.5, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0]
        request.view_pose.position.z = -1.5
        request.max_points = 7
        future = client.call_async(request)
        executor.spin_until_future_complete(future, timeout_sec=30.0)
        assert future.done(), "no Query response within 30 s"
        response = future.result()
    finally:
        executor.shutdown()
        client_node.destroy_node()
        server_node.destroy_node()

    # The server saw the request as sent.
    (got,) = received
    assert (got.text, list(got.negatives), got.level, got.render_image, got.max_points) == (
        "red mug", ["object", "stuff"], "auto", True, 7)
    assert got.threshold == pytest.approx(0.5)
    assert (got.camera.width, got.camera.height) == (3, 2)
    np.testing.assert_array_equal(np.asarray(got.camera.k), [2.0, 0.0, 1.5, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0])
    assert got.view_pose.position.z == -1.5

    # The client got the response back bit for bit.
    _, points, relevancy, overlay = make_response(Query, got)
    assert response.success and response.level_used == "part" and response.num_points == 3
    assert response.message == "matched 'red mug' against ['object', 'stuff']"
    assert [f.name for f in response.cloud.fields] == ["x", "y", "z", "relevancy"]
    assert (response.cloud.width, response.cloud.point_step, response.cloud.header.frame_id) == (3, 16, "map")
    cloud = np.frombuffer(bytes(response.cloud.data), dtype="<f4").reshape(-1, 4)
    np.testing.assert_array_equal(cloud, points)
    assert response.relevancy.encoding == "32FC1"
    np.testing.assert_array_equal(np.frombuffer(bytes(response.relevancy.data), dtype="<f4").reshape(2, 3), relevancy)
    assert response.overlay.encoding == "rgb8"
    np.testing.assert_array_equal(np.frombuffer(bytes(response.overlay.data), dtype=np.uint8).reshape(2, 3, 3), overlay)
    assert response.max_relevancy == pytest.approx(0.9)
    np.testing.assert_allclose([response.centroid.x, response.centroid.y, response.centroid.z], [1.5, 1.0, 1.75])
    np.testing.assert_allclose([response.box_size.x, response.box_size.y, response.box_size.z], [3.0, 4.0, 2.75])

