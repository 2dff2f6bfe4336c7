"""The node's visualisation messages (ros2_opennerf.visualization) through rclpy on localhost: the map cloud
(transient local), the answer's MarkerArray whose box is the answer's box, the empty query's clearing MarkerArray
and the relevancy view's CameraInfo; the map throttle."""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers_ros import Spinner, isolate_ros, wait_for
from tests.helpers_viewer import found_and_missing, small_engine

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def answers(small_scene):
    engine = small_engine(small_scene)
    (found_text,), missing_text = found_and_missing(engine)
    found, missing = engine.query(found_text), engine.query(missing_text)
    return engine, found, missing


@pytest.fixture(scope="module")
def ros():
    isolate_ros(86)
    import rclpy

    rclpy.init()
    spinner = Spinner(4)
    pub = spinner.add(rclpy.create_node("opennerf_vis_pub"))
    sub = spinner.add(rclpy.create_node("opennerf_vis_sub"))
    yield pub, sub
    spinner.shutdown()
    pub.destroy_node()
    sub.destroy_node()
    rclpy.try_shutdown()


def latched():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def round_trip(ros, msg_type, topic, message, late_join: bool = True):
    """Publish ``message`` latched, then subscribe (a late joiner, as RViz) and return what arrives."""
    pub_node, sub_node = ros
    pub = pub_node.create_publisher(msg_type, topic, latched())
    got = []
    if late_join:
        pub.publish(message)
    sub_node.create_subscription(msg_type, topic, got.append, latched())
    if not late_join:
        wait_for(lambda: pub.get_subscription_count() > 0, 20, what=f"a subscriber on {topic}")
        pub.publish(message)
    return wait_for(lambda: got[-1] if got else None, 20, what=f"a message on {topic}")


def test_map_cloud_round_trips_for_a_late_joiner(ros, answers):
    from sensor_msgs.msg import PointCloud2

    from msg_adapters import pointcloud2_to_arrays
    from ros2_opennerf.visualization import map_cloud_message

    snap = answers[0].snapshot()
    msg = round_trip(ros, PointCloud2, "/opennerf/map_cloud", map_cloud_message(snap.points, snap.colors, "world"))
    arrays = pointcloud2_to_arrays(msg)
    assert msg.header.frame_id == "world"
    np.testing.assert_allclose(arrays["xyz"], snap.points, atol=1e-6)
    np.testing.assert_array_equal(arrays["rgb"], snap.colors)


def test_the_marker_arrays_box_is_the_answers_box(ros, answers):
    from visualization_msgs.msg import Marker, MarkerArray

    from msg_adapters import pose_to_matrix
    from ros2_opennerf.visualization import answer_markers, box_edges

    _, result, _ = answers
    msg = round_trip(ros, MarkerArray, "/opennerf/markers", answer_markers(result, "world", 123, ns="answer"))
    delete, cube, outline, label = msg.markers
    assert delete.action == Marker.DELETEALL
    assert (cube.type, cube.ns, cube.header.frame_id) == (Marker.CUBE, "answer", "world")
    T = pose_to_matrix(cube.pose)
    np.testing.assert_allclose(T[:3, 3], result.box.center, atol=1e-6)
    np.testing.assert_allclose(T[:3, :3], result.box.rotation, atol=1e-6)
    np.testing.assert_allclose([cube.scale.x, cube.scale.y, cube.scale.z], result.box.size, atol=1e-6)
    assert outline.type == Marker.LINE_LIST and len(outline.points) == 24
    ends = np.array([[p.x, p.y, p.z] for p in outline.points]).reshape(12, 2, 3)
    np.testing.assert_allclose(ends, box_edges(result.box.center, result.box.rotation, result.box.size), atol=1e-6)
    assert label.type == Marker.TEXT_VIEW_FACING and label.text == f"{result.text}: found (score {result.score:.2f})"
    assert label.pose.position.z > result.box.center[2]


def test_not_found_gives_only_a_label_and_an_empty_query_clears(ros, answers):
    from visualization_msgs.msg import Marker, MarkerArray

    from ros2_opennerf.visualization import answer_markers, clear_markers

    _, _, missing = answers
    pub_node, sub_node = ros
    pub = pub_node.create_publisher(MarkerArray, "/opennerf/markers2", latched())
    got = []
    sub_node.create_subscription(MarkerArray, "/opennerf/markers2", got.append, latched())
    wait_for(lambda: pub.get_subscription_count() > 0, 20, what="the subscriber")
    pub.publish(answer_markers(missing, "world"))
    wait_for(lambda: len(got) == 1, 20, what="the answer")
    assert [m.action for m in got[0].markers] == [Marker.DELETEALL, Marker.ADD]
    assert got[0].markers[1].type == Marker.TEXT_VIEW_FACING and "not found" in got[0].markers[1].text
    pub.publish(clear_markers("world"))
    wait_for(lambda: len(got) == 2, 20, what="the clearing array")
    assert [m.action for m in got[1].markers] == [Marker.DELETEALL]


def test_relevancy_camera_info_round_trips(ros):
    from sensor_msgs.msg import CameraInfo

    from ros2_opennerf.visualization import relevancy_camera_info

    K = np.array([[100.0, 0, 63.5], [0, 101.0, 47.5], [0, 0, 1]])
    msg = round_trip(ros, CameraInfo, "/opennerf/relevancy/camera_info",
                     relevancy_camera_info(K, 128, 96, "camera_optical_frame", 5_000_000_001))
    assert (msg.width, msg.height, msg.header.frame_id) == (128, 96, "camera_optical_frame")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (5, 1)
    np.testing.assert_allclose(np.reshape(msg.k, (3, 3)), K)


def test_map_throttle_publishes_changes_at_most_once_a_period():
    from ros2_opennerf.visualization import MapCloudThrottle

    throttle = MapCloudThrottle(min_period_s=1.0)
    assert throttle.due(1, now=0.0)
    throttle.mark(1, now=0.0)
    assert not throttle.due(1, now=5.0)  # unchanged
    assert not throttle.due(2, now=0.5)  # changed, too soon
    assert throttle.due(2, now=1.0)


def test_to_message_names_an_unknown_field():
    from ros2_opennerf.visualization import to_message

    with pytest.raises(ValueError, match="no field 'colour'"):
        to_message("visualization_msgs/msg/Marker", {"colour": 1})


def test_node_visualization_publishes_map_answer_and_clear(ros, answers):
    """NodeVisualization (what the node wires in) on an rclpy node: the map once per change, the answer's markers
    and the relevancy view's camera_info with the image's header, and the clearing array."""
    from sensor_msgs.msg import CameraInfo, PointCloud2
    from visualization_msgs.msg import Marker, MarkerArray

    import msg_adapters
    from opennerf_interfaces.srv import Query
    from ros2_opennerf.visualization import NodeVisualization

    engine, _, _ = answers
    pub_node, sub_node = ros
    vis = NodeVisualization(pub_node, engine, "world", period_s=3600.0)  # refreshed by hand below
    vis.timer.cancel()
    got: dict[str, list] = {"map": [], "markers": [], "info": []}
    ns = pub_node.get_fully_qualified_name()
    sub_node.create_subscription(PointCloud2, f"{ns}/map_cloud", got["map"].append, latched())
    sub_node.create_subscription(MarkerArray, f"{ns}/markers", got["markers"].append, latched())
    sub_node.create_subscription(CameraInfo, f"{ns}/relevancy/camera_info", got["info"].append, latched())
    wait_for(lambda: vis.markers_pub.get_subscription_count() and vis.map_pub.get_subscription_count()
             and vis.camera_info_pub.get_subscription_count(), 20, what="the subscribers")
    assert vis.refresh_map() and not vis.refresh_map()  # unchanged map: published once
    wait_for(lambda: got["map"], 20, what="~/map_cloud")
    assert got["map"][0].width == len(engine.cloud)

    result = answers[1]  # with the latest view's relevancy image
    response = Query.Response()
    response.relevancy = msg_adapters.numpy_to_image(result.image.astype(np.float32), "32FC1", 42_000_000_007,
                                                     "world")
    vis.publish_answer(Query.Request(text=result.text), result, response)
    wait_for(lambda: got["markers"] and got["info"], 20, what="the answer's markers and camera_info")
    cube = got["markers"][-1].markers[1]
    np.testing.assert_allclose([cube.scale.x, cube.scale.y, cube.scale.z], result.box.size, atol=1e-6)
    info = got["info"][-1]
    h, w = result.image.shape
    assert (info.width, info.height) == (w, h)
    assert (info.header.stamp.sec, info.header.stamp.nanosec, info.header.frame_id) == (42, 7, "world")
    np.testing.assert_allclose(np.reshape(info.k, (3, 3)), engine.snapshot().latest_view[0])
    vis.clear()
    wait_for(lambda: len(got["markers"]) == 2, 20, what="the clearing array")
    assert [m.action for m in got["markers"][-1].markers] == [Marker.DELETEALL]


def test_rviz_and_foxglove_configs_name_only_topics_that_exist():
    """config/opennerf.rviz and config/opennerf.foxglove.json show the node's result topics (or results.mcap's):
    every topic they name is one the node publishes or replay's results bag has, and the map, the answer's cloud
    and box and the overlay are all there."""
    import json
    from pathlib import Path

    import yaml

    from ros2_opennerf.results_bag import FIXED_TOPICS

    config = Path(__file__).resolve().parents[1] / "config"
    node_topics = {f"/opennerf/{t}" for t in ("map_cloud", "markers", "relevancy/camera_info", "segmented_cloud",
                                              "relevancy", "overlay", "status")}
    bag_topics = {topic for topic, _ in FIXED_TOPICS.values()}

    rviz = yaml.safe_load((config / "opennerf.rviz").read_text())
    rviz_topics = {d["Topic"]["Value"] for d in rviz["Visualization Manager"]["Displays"] if "Topic" in d}
    assert rviz_topics == {"/opennerf/map_cloud", "/opennerf/segmented_cloud", "/opennerf/markers",
                           "/opennerf/overlay"}
    durability = {d["Topic"]["Value"]: d["Topic"]["Durability Policy"]
                  for d in rviz["Visualization Manager"]["Displays"] if "Topic" in d}
    assert set(durability.values()) == {"Transient Local"}  # the node's result topics are latched
    assert rviz["Visualization Manager"]["Global Options"]["Fixed Frame"] == "world"

    fox = json.loads((config / "opennerf.foxglove.json").read_text())
    panels = fox["configById"]
    fox_topics = set(panels["3D!opennerf"]["topics"])
    for panel in panels.values():
        mode = panel.get("imageMode") or {}
        fox_topics |= {mode[k] for k in ("imageTopic", "calibrationTopic") if k in mode}
        if "topicPath" in panel:
            fox_topics.add(panel["topicPath"].split(".")[0])
    assert fox_topics <= node_topics | bag_topics, fox_topics - node_topics - bag_topics
    assert {"/opennerf/map_cloud", "/opennerf/segmented_cloud", "/opennerf/markers", "/opennerf/overlay"} <= fox_topics

    def panel_ids(node):
        return [node] if isinstance(node, str) else panel_ids(node["first"]) + panel_ids(node["second"])

    assert sorted(panel_ids(fox["layout"])) == sorted(panels)  # every configured panel is on screen
