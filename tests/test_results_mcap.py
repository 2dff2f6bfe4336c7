"""Replay's results as a rosbag2 MCAP (ros2_opennerf.results_bag), read back by an independent reader (rosbags,
which decodes every message with the bag's own ros2msg schemas): every topic with its type and schema, the map,
each query's cloud and box, the views with their camera_info, TF and overlays; and `opennerf replay` writing it."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from msg_adapters import pointcloud2_to_arrays, pose_to_matrix, transform_to_matrix
from msg_adapters.schemas import ros2msg_schema
from opennerf_core.outputs import safe_name
from ros2_opennerf import cli
from ros2_opennerf.results_bag import VIEW_FRAME, write_results_mcap
from ros2_opennerf.visualization import BOX_MARKER_ID, MARKER_CUBE, MARKER_TEXT_VIEW_FACING
from tests.helpers_viewer import found_and_missing, small_engine

pytestmark = pytest.mark.usefixtures("torch_one_thread")



def read_bag(path) -> tuple[dict, dict]:
    """(topic -> (type, schema text), topic -> [(log time, decoded message)]) through rosbags."""
    topics, messages = {}, {}
    with AnyReader([path]) as reader:
        for conn in reader.connections:
            topics[conn.topic] = (conn.msgtype, conn.msgdef.data)
        for conn, stamp, raw in reader.messages():
            messages.setdefault(conn.topic, []).append((stamp, reader.deserialize(raw, conn.msgtype)))
    return topics, messages


@pytest.fixture(scope="module")
def written(small_scene, tmp_path_factory):
    engine = small_engine(small_scene)
    found, missing = found_and_missing(engine, count=2)
    queries = [*found, missing]  # two the tiny field finds and one it does not
    path = tmp_path_factory.mktemp("results") / "results.mcap"
    summary = write_results_mcap(path, engine, queries, frame_id="world", start_ns=10**18)
    return engine, queries, summary, *read_bag(path)


def test_every_topic_is_listed_with_its_type_and_full_schema(written):
    _, queries, summary, topics, messages = written
    expected = {"/opennerf/map_cloud": "sensor_msgs/msg/PointCloud2",
                "/opennerf/markers": "visualization_msgs/msg/MarkerArray",
                "/opennerf/views/image": "sensor_msgs/msg/Image",
                "/opennerf/views/camera_info": "sensor_msgs/msg/CameraInfo",
                "/tf": "tf2_msgs/msg/TFMessage"}
    for q in (safe_name(t) for t in queries):
        expected[f"/opennerf/queries/{q}/cloud"] = "sensor_msgs/msg/PointCloud2"
        expected[f"/opennerf/queries/{q}/overlay"] = "sensor_msgs/msg/Image"
    print("results.mcap topics (rosbags):", *(f"{t}  {ty}  {len(messages[t])}" for t, (ty, _) in
                                              sorted(topics.items())), sep="\n  ")
    assert {t: ty for t, (ty, _) in topics.items()} == expected
    for topic, (type_name, schema) in topics.items():
        assert schema == ros2msg_schema(type_name), topic
        assert messages[topic], f"{topic}: no message"
    assert summary.message_counts == {t: len(m) for t, m in messages.items()}


def test_map_and_answers_match_the_engine(written):
    engine, queries, _, _, messages = written
    snap = engine.snapshot()
    ((t0, cloud),) = messages["/opennerf/map_cloud"]
    arrays = pointcloud2_to_arrays(cloud)
    np.testing.assert_allclose(arrays["xyz"], snap.points, atol=1e-6)
    np.testing.assert_array_equal(arrays["rgb"], snap.colors)
    assert cloud.header.frame_id == "world"
    ((_, markers),) = messages["/opennerf/markers"]
    by_ns: dict[str, list] = {}
    for m in markers.markers:
        by_ns.setdefault(m.ns, []).append(m)
    assert set(by_ns) == {safe_name(t) for t in queries}
    for text in queries:
        result = engine.query(text, render_image=False)
        ((_, segment),) = messages[f"/opennerf/queries/{safe_name(text)}/cloud"]
        got = pointcloud2_to_arrays(segment)
        np.testing.assert_allclose(got["xyz"], result.points, atol=1e-6)
        np.testing.assert_allclose(got["relevancy"], result.relevancy, atol=1e-6)
        ours = by_ns[safe_name(text)]
        label = next(m for m in ours if m.type == MARKER_TEXT_VIEW_FACING)
        if not result.found:
            assert [m.type for m in ours] == [MARKER_TEXT_VIEW_FACING] and "not found" in label.text
            continue
        cube = next(m for m in ours if m.id == BOX_MARKER_ID)
        assert cube.type == MARKER_CUBE and f"{text}: found" in label.text
        T = pose_to_matrix(cube.pose)
        np.testing.assert_allclose(T[:3, 3], result.box.center, atol=1e-6)
        np.testing.assert_allclose(T[:3, :3], result.box.rotation, atol=1e-6)
        np.testing.assert_allclose([cube.scale.x, cube.scale.y, cube.scale.z], result.box.size, atol=1e-6)


def test_views_come_with_camera_info_tf_and_one_overlay_per_query(written):
    engine, queries, summary, _, messages = written
    views = engine.extra_views
    assert summary.num_views == len(views) == 2
    stamps = [t for t, _ in messages["/opennerf/views/image"]]
    assert len(stamps) == 2 and stamps[0] > messages["/opennerf/map_cloud"][0][0]
    for vi, view in enumerate(views):
        t, tf = messages["/tf"][vi]
        (transform,) = tf.transforms
        assert (transform.header.frame_id, transform.child_frame_id) == ("world", VIEW_FRAME)
        np.testing.assert_allclose(transform_to_matrix(transform.transform), view["c2w"], atol=1e-6)
        _, info = messages["/opennerf/views/camera_info"][vi]
        assert (info.width, info.height, info.header.frame_id) == (view["width"], view["height"], VIEW_FRAME)
        np.testing.assert_allclose(np.reshape(info.k, (3, 3)), view["K"])
        _, image = messages["/opennerf/views/image"][vi]
        np.testing.assert_array_equal(np.frombuffer(image.data, np.uint8).reshape(image.height, image.width, 3),
                                      view["rgb"])
        for text in queries:
            t_overlay, overlay = messages[f"/opennerf/queries/{safe_name(text)}/overlay"][vi]
            assert t_overlay == t and overlay.encoding == "rgb8" and overlay.header.frame_id == VIEW_FRAME
    # The overlay of a found query differs from the plain view where its points are.
    _, plain = messages["/opennerf/views/image"][0]
    _, over = messages[f"/opennerf/queries/{safe_name(queries[0])}/overlay"][0]
    assert np.count_nonzero(np.frombuffer(over.data, np.uint8) != np.frombuffer(plain.data, np.uint8)) > 50


def test_empty_query_list_is_refused(small_scene, tmp_path):
    with pytest.raises(ValueError, match="no queries"):
        write_results_mcap(tmp_path / "r.mcap", small_engine(small_scene, steps=1), ["  "])
    assert not (tmp_path / "r.mcap").exists()


def test_replay_writes_results_mcap(demo_bag, tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(["replay", str(demo_bag), "--iters", "2", "--max-frames", "9", "--holdout-every", "4",
                   "--query", "mug", "--out", str(out), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    topics, messages = read_bag(out / "results.mcap")
    assert "/opennerf/queries/mug/cloud" in topics and "/opennerf/markers" in topics
    assert len(messages["/opennerf/views/image"]) == 3  # frames 0, 4 and 8 were held out
