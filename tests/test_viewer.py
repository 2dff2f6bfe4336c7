"""The viewer without a browser: what `opennerf view` puts in its scene for answers, removal, errors, the CLI's
errors, and the live source against a node on localhost (the browser itself: test_viewer_browser.py)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import run_cli

from tests.helpers_viewer import found_and_missing, small_checkpoint_engine

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def app(small_scene, tmp_path_factory):
    from ros2_opennerf.viewer.app import ViewerApp
    from ros2_opennerf.viewer.sources import CheckpointSource

    engine, _ = small_checkpoint_engine(small_scene, tmp_path_factory.mktemp("viewer"))
    viewer = ViewerApp(CheckpointSource(engine), port=0)
    viewer.found_texts, viewer.missing_text = found_and_missing(engine, count=2)
    yield viewer
    viewer.close()


def test_the_map_and_the_held_out_views_are_drawn(app):
    snap = app.source.engine.snapshot()
    assert app.map_points == len(snap.points) > 100
    np.testing.assert_array_equal(app._map_handle.colors, snap.colors)
    assert app.num_views == 2  # the checkpoint's held-out views


def test_an_answer_highlights_its_points_by_relevancy_with_its_box_and_label(app):
    from ros2_opennerf.visualization import box_edges

    engine = app.source.engine
    text = app.found_texts[0]
    shown = app.ask(text, "auto", 0.0)
    expected = engine.query(text, render_image=False)
    points, segments, label = shown.handles
    np.testing.assert_allclose(points.points, expected.points, atol=1e-6)
    # Brightest where the relevancy is highest, in the query's own colour.
    order = np.argsort(expected.relevancy)
    brightness = points.colors.astype(int).sum(axis=1)
    assert brightness[order[-1]] > brightness[order[0]]
    assert tuple(points.colors[order[-1]]) == shown.color
    np.testing.assert_allclose(segments.points, box_edges(expected.box.center, expected.box.rotation,
                                                          np.maximum(expected.box.size, 1e-4)), atol=1e-5)
    assert label.text.startswith(f"{text}: found")
    assert "found" in app.status.content and "points" in app.status.content


def test_queries_stack_in_their_own_colours_and_are_removed_again(app):
    app._jobs.put(("clear",))
    first = app.ask(app.found_texts[0], "auto", 0.0)
    second = app.ask(app.found_texts[1], "auto", 0.0)
    assert first.color != second.color
    assert set(app.shown) >= {first.answer_id, second.answer_id}
    app._remove(first.answer_id)
    assert first.answer_id not in app.shown and second.answer_id in app.shown
    names = {h.name for h in second.handles}
    assert f"/answers/{second.answer_id}/points" in names


def test_not_found_shows_its_score_and_no_points_or_box(app):
    text = app.missing_text
    expected = app.source.engine.query(text, render_image=False)
    assert not expected.found
    shown = app.ask(text, "auto", 0.0)
    assert [h.name for h in shown.handles] == [f"/answers/{shown.answer_id}/label"]
    assert shown.handles[0].text == f"{text}: not found (score {expected.score:.2f})"
    assert "not found" in app.status.content


def test_a_refused_query_is_shown_and_draws_nothing(app):
    before = set(app.shown)
    assert app.ask("   ") is None
    assert "empty" in app.status.content
    assert app.ask(app.found_texts[0], level="nonsense") is None
    assert "level" in app.status.content and "nonsense" in app.status.content
    assert set(app.shown) == before


def test_the_worker_answers_submitted_queries(app):
    app.answered.clear()
    app.submit("bowl", "auto", 0.0)
    assert app.answered.wait(30)
    assert any(s.answer.text == "bowl" for s in app.shown.values())


def test_view_command_errors_are_one_line(tmp_path):
    proc = run_cli("view")
    assert proc.returncode == 2 and "expected a CHECKPOINT or --live" in proc.stderr
    proc = run_cli("view", str(tmp_path / "missing.pt"))
    assert proc.returncode == 2 and "missing.pt" in proc.stderr and "Traceback" not in proc.stderr


def test_the_live_source_asks_the_service_and_follows_the_map_cloud():
    """LiveSource against a stand-in of the node's two interfaces (the node itself: test_visualization.py)."""
    from tests.helpers_ros import Spinner, isolate_ros, wait_for

    isolate_ros(85)
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    import msg_adapters
    from opennerf_interfaces.srv import Query
    from ros2_opennerf.viewer.sources import LiveSource
    from ros2_opennerf.visualization import map_cloud_message

    rclpy.init()
    try:
        node = rclpy.create_node("opennerf")
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        pub = node.create_publisher(PointCloud2, "~/map_cloud", latched)
        rng = np.random.default_rng(0)
        segment = rng.uniform(0, 1, (40, 3)).astype(np.float32)

        def answer(request, response):
            response.success = True
            response.found = True
            response.score = 0.75
            response.level_used = "object"
            response.cloud = msg_adapters.pointcloud2_from_arrays(segment, np.zeros((40, 3), np.uint8),
                                                                  np.linspace(0, 1, 40, dtype=np.float32), "world")
            response.num_points = 40
            response.box_pose.orientation.w = 1.0
            response.box_pose.position.x = 0.5
            response.box_size.x = response.box_size.y = response.box_size.z = 1.0
            return response

        node.create_service(Query, "~/query", answer)
        spinner = Spinner(2)
        spinner.add(node)
        pub.publish(map_cloud_message(rng.uniform(0, 1, (500, 3)), np.full((500, 3), 7, np.uint8), "world"))
        source = LiveSource("/opennerf", timeout_s=20)
        try:
            state = wait_for(lambda: source.map_state() if len(source.map_state().points) == 500 else None, 20,
                             what="the latched map cloud")
            assert state.version == 1 and (state.colors == 7).all()
            got = source.query("mug")
            assert got.found and got.score == pytest.approx(0.75)
            np.testing.assert_allclose(got.points, segment)
            np.testing.assert_allclose(got.box.center, [0.5, 0, 0])
            pub.publish(map_cloud_message(rng.uniform(0, 1, (800, 3)), np.full((800, 3), 9, np.uint8), "world"))
            wait_for(lambda: len(source.map_state().points) == 800, 20, what="the grown map")
            assert source.map_state().version == 2
        finally:
            source.close()
            spinner.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_live_viewer_follows_the_node(small_scene, tmp_path):
    """`opennerf view --live` against the real node (loaded from a checkpoint): the map comes from ~/map_cloud, an
    answer from ~/query is drawn, and the node's ~/markers carry that answer's box; an empty query clears them."""
    from tests.helpers_ros import Spinner, call, isolate_ros, wait_for
    from tests.helpers_viewer import small_engine

    isolate_ros(87)
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from visualization_msgs.msg import Marker, MarkerArray

    from msg_adapters import pose_to_matrix
    from opennerf_interfaces.srv import Query
    from ros2_opennerf.node import OpenNerfNode
    from ros2_opennerf.viewer.app import ViewerApp
    from ros2_opennerf.viewer.sources import LiveSource

    path = tmp_path / "checkpoint.safetensors"
    small_engine(small_scene, fast_text=False).save_checkpoint(str(path))
    rclpy.init()
    spinner = Spinner(6)
    try:
        node = spinner.add(OpenNerfNode(parameter_overrides=[
            Parameter("load_checkpoint", value=str(path)), Parameter("max_train_steps", value=0),
            Parameter("torch_threads", value=1), Parameter("worker_nice", value=0)]))
        harness = spinner.add(rclpy.create_node("harness"))
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        markers = []
        harness.create_subscription(MarkerArray, "/opennerf/markers", markers.append, latched)
        app = ViewerApp(LiveSource("/opennerf", timeout_s=60), port=0)
        try:
            wait_for(lambda: app.map_points == len(node.engine.cloud) > 0, 30, what="the map from ~/map_cloud")
            shown = app.ask("table", "auto", 0.0)
            expected = node.engine.query("table", render_image=False)
            assert shown is not None and shown.answer.found == expected.found
            np.testing.assert_allclose(shown.answer.points, expected.points, atol=1e-6)
            if expected.found:
                np.testing.assert_allclose(shown.answer.box.center, expected.box.center, atol=1e-5)
                cube = wait_for(lambda: markers and markers[-1].markers[1], 20, what="the answer's markers")
                np.testing.assert_allclose(pose_to_matrix(cube.pose)[:3, 3], expected.box.center, atol=1e-5)
            n = len(markers)
            client = harness.create_client(Query, "/opennerf/query")
            assert not call(client, Query.Request(text="  ")).success  # refused, and it clears the markers
            wait_for(lambda: len(markers) > n, 20, what="the clearing array")
            assert [m.action for m in markers[-1].markers] == [Marker.DELETEALL]
        finally:
            app.close()
            node.shutdown()
    finally:
        spinner.shutdown()
        rclpy.try_shutdown()
