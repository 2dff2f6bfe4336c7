"""``opennerf replay`` and ``opennerf query`` end to end on a small generated bag (subprocesses, the real commands),
and their errors: one ``opennerf CMD: error:`` message, exit status 2, never a traceback."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import run_cli

from opennerf_core.evaluation import parse_query_gt
from opennerf_core.outputs import read_ply
from opennerf_core.types import SceneLabels
from ros2_opennerf import cli
from tests.helpers_bags import (
    H_TEST,
    REAL_ROSBAG2,
    W_TEST,
    McapBag,
    camera_pose,
    needs_real_rosbag2,
    pattern_image,
    write_posed_bag,
)

pytestmark = pytest.mark.usefixtures("torch_one_thread")

REAL_BAGS = REAL_ROSBAG2
REPLAY_ITERS = "60"
"""Training steps of the end-to-end replay: enough for relevancy far above chance, few enough for a loaded CPU."""
DEMO = {"num_frames": 24, "width": 120, "height": 90}
"""The scene of the ``demo_bag`` fixture (conftest), to compute chance levels from its ground truth."""


def run_in_process(capsys, *args: str) -> SimpleNamespace:
    """``opennerf ARGS`` in this process (no interpreter start-up: fast); an uncaught exception fails the test, so
    a clean return proves there is no traceback as well as a subprocess would."""
    try:
        rc = cli.main(list(args))
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code
    captured = capsys.readouterr()
    return SimpleNamespace(returncode=rc, stdout=captured.out, stderr=captured.err)


def assert_cli_error(proc, command: str, *fragments: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    errors = [line for line in proc.stderr.splitlines() if line.startswith(f"opennerf {command}: error:")]
    assert len(errors) == 1, proc.stderr
    for fragment in fragments:
        assert fragment in proc.stderr, proc.stderr


@pytest.fixture(scope="module")
def replay_out(demo_bag, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay")
    proc = run_cli("replay", str(demo_bag), "--iters", REPLAY_ITERS, "--eval", "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert "with integration" in proc.stdout and "simulated" in proc.stdout
    assert "AUPRC" in proc.stdout  # the table
    return out


def test_replay_writes_metrics_with_the_documented_schema(replay_out):
    metrics = json.loads((replay_out / "metrics.json").read_text())
    assert set(metrics) >= {"queries", "mean"}
    assert set(metrics["mean"]) == {"auprc", "fpr95", "auroc"}
    # By default every object label is a query against its own mask.
    assert {"mug", "toy car", "bowl", "table"} <= set(metrics["queries"])
    for text, m in metrics["queries"].items():
        assert {"auprc", "fpr95", "auroc", "level"} <= set(m), text
        assert m["level"] in ("object", "part", "background")
        for key in ("auprc", "fpr95", "auroc"):
            assert 0.0 <= m[key] <= 1.0, (text, key, m[key])
    for key in ("auprc", "fpr95", "auroc"):
        assert 0.0 <= metrics["mean"][key] <= 1.0


def positive_rates() -> dict[str, float]:
    """Each object's pixel share in the held-out views (every 8th frame): a random ranking's AUPRC."""
    from opennerf_core.scenes import SceneConfig, generate_frames

    frames, labels = generate_frames(SceneConfig(**DEMO))
    held = [f.gt_objects for f in frames if f.index % 8 == 0]
    return {name: float(np.mean([np.mean(ids == gid) for ids in held])) for gid, name in labels.objects.items()}


def reject_constant(name: str) -> None:
    raise ValueError(f"metrics.json holds {name}, which is not JSON (RFC 8259): jq, browsers and Foxglove reject it")


def test_metrics_json_is_strict_json(replay_out):
    json.loads((replay_out / "metrics.json").read_text(), parse_constant=reject_constant)


def test_replay_relevancy_beats_chance_clearly(replay_out):
    metrics = json.loads((replay_out / "metrics.json").read_text())
    rates = positive_rates()
    queries = metrics["queries"]
    assert set(rates) <= set(queries)
    assert metrics["mean_of"] == "paraphrase" and metrics["mean"]["auroc"] > 0.7, metrics["mean"]
    mean = metrics["mean_labels"]  # the labels: ``rates`` are theirs
    assert mean["auroc"] > 0.8, mean  # chance: 0.5
    assert mean["fpr95"] < 0.5, mean  # chance: 0.95
    chance = float(np.mean([rates[q] for q in rates]))
    # A 60-step field on 6 tiny frames, under the simulator's modality gap and SAM's failures (its defaults since
    # issue 11): 2.3x chance measured (3x before them).
    assert mean["auprc"] > 2 * chance, (mean, chance)
    # Per query: most objects well above their own chance level.
    above = [q for q in rates if queries[q]["auprc"] > 2 * rates[q] and queries[q]["auroc"] > 0.7]
    assert len(above) >= 0.75 * len(rates), {q: (queries[q]["auprc"], rates[q]) for q in rates}


def test_replay_writes_images_clouds_and_a_checkpoint(replay_out):
    assert (replay_out / "checkpoint.safetensors").is_file()
    images = replay_out / "images"
    assert list(images.glob("mug_view*_relevancy.png")) and list(images.glob("mug_view*_overlay.png"))
    assert list(images.glob("view*_rgb_rendered.png"))
    assert (replay_out / "clouds" / "mug.ply").is_file()  # empty when a short replay's field does not find the mug
    clouds = [read_ply(p) for p in sorted((replay_out / "clouds").glob("*.ply"))]
    assert any(len(c["xyz"]) for c in clouds), "every query's cloud is empty"
    for cloud in clouds:
        assert cloud["rgb"].dtype == np.uint8 and np.all(np.isfinite(cloud["relevancy"]))
    assert not list(replay_out.rglob(".*"))  # no temporary files left


def test_query_command_answers_from_the_checkpoint(replay_out, tmp_path):
    out = tmp_path / "q"
    proc = run_cli("query", str(replay_out / "checkpoint.safetensors"), "--query", "mug", "--query", "coffee cup",
                   "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    answers = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert [a["query"] for a in answers] == ["mug", "coffee cup"]
    for a in answers:
        assert a["level_used"] in ("object", "part", "background") and 0.0 <= a["score"] <= 1.0
        # A short replay's field may not name the mug well enough to be found: then no points and no box.
        assert (a["num_points"] > 0 and a["box"] is not None) if a["found"] else (a["num_points"] == 0
                                                                                    and a["box"] is None)
        assert Path(a["files"]["cloud"]).is_file()
    assert (out / "mug.ply").is_file()
    # The checkpoint holds replay's held-out views: the same heat maps and overlays as replay's, view by view.
    held_out = json.loads((replay_out / "metrics.json").read_text())["run"]["held_out"]
    replay_images = sorted(p.name for p in (replay_out / "images").glob("*") if p.name.startswith(("mug_view", "view")))
    query_images = sorted(p.name for p in (out / "images").glob("*") if not p.name.startswith("coffee"))
    assert query_images == replay_images and len(replay_images) == 3 * held_out
    assert len(answers[1]["files"]["overlay_views"]) == held_out
    assert all(Path(f).is_file() for f in answers[1]["files"]["relevancy_views"])


def test_query_command_without_stored_views_writes_one_view(replay_out, tmp_path, capsys):
    from opennerf_core.checkpoint import read_checkpoint, write_checkpoint
    from opennerf_core.engine import CHECKPOINT_VERSION

    state = read_checkpoint(replay_out / "checkpoint.safetensors", CHECKPOINT_VERSION)
    assert len(state["views"]) > 0
    old = tmp_path / "no_views.safetensors"
    write_checkpoint(old, {**state, "views": []}, CHECKPOINT_VERSION)  # as the node writes them
    proc = run_in_process(capsys, "query", str(old), "--query", "mug", "--out", str(tmp_path / "q"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "q" / "mug_relevancy.png").is_file() and (tmp_path / "q" / "mug_overlay.png").is_file()
    assert not (tmp_path / "q" / "images").exists()
    # --no-views skips rendering the stored views: the same one-view output from the new checkpoint.
    proc = run_in_process(capsys, "query", str(replay_out / "checkpoint.safetensors"), "--query", "mug", "--no-views",
                          "--out", str(tmp_path / "q2"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "q2" / "mug_overlay.png").is_file() and not (tmp_path / "q2" / "images").exists()


def test_query_command_errors(replay_out, tmp_path, capsys):
    def run(*args):
        return run_in_process(capsys, "query", *args)

    assert_cli_error(run(str(tmp_path / "missing.pt"), "--query", "mug"), "query", "no such file")
    proc = run(str(replay_out / "checkpoint.safetensors"), "--query", "  ", "--out", str(tmp_path))
    assert_cli_error(proc, "query", "query text is empty")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    assert_cli_error(run(str(bad), "--query", "mug"), "query", "not a ros2-opennerf checkpoint")
    assert_cli_error(run(str(bad), "--query", "mug", "--level", "parts"), "query", "invalid choice")


def test_replay_without_integration_runs(demo_bag, tmp_path):
    proc = run_cli("replay", str(demo_bag), "--iters", "3", "--no-integration", "--max-frames", "10",
                   "--query", "mug", "--out", str(tmp_path), "--quiet")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "without integration" in proc.stdout
    summary = json.loads(proc.stdout.strip().splitlines()[-1])["summary"]
    assert summary["integration"] is False and summary["steps"] == 3
    assert summary["train_frames"] + summary["held_out"] == 10
    assert (tmp_path / "clouds" / "mug.ply").is_file()
    assert not (tmp_path / "metrics.json").exists()  # only with --eval


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--holdout-every", "1"], "--holdout-every 1: expected at least 2"),
        (["--iters", "0"], "--iters 0: expected at least 1"),
        (["--iters", "many"], "invalid int value"),
        (["--image-topic", "/nope"], "image topic /nope is not in the bag"),
        # Named topics must be there: no silent fallback to /tf, no silently missing depth.
        (["--pose-topic", "/nope"], "pose topic /nope is not in the bag; pose topics there (PoseStamped or "
                                    "Odometry): /camera/pose"),
        (["--pose-topic", "/tf"], "pose topic /tf has type tf2_msgs/msg/TFMessage"),
        (["--depth-topic", "/nope"], "depth topic /nope is not in the bag; depth topics there (Image): "),
        (["--camera-info-topic", "/nope"], "camera_info topic /nope is not in the bag"),
    ],
)
def test_replay_bad_arguments(demo_bag, tmp_path, capsys, args, fragment):
    proc = run_in_process(capsys, "replay", str(demo_bag), *args, "--out", str(tmp_path), "--quiet")
    assert_cli_error(proc, "replay", fragment)
    assert not (tmp_path / "checkpoint.safetensors").exists()


def test_replay_of_a_bag_without_annotations_on_the_simulated_backend_says_so(tmp_path, capsys):
    bag = tmp_path / "posed.mcap"
    write_posed_bag(bag, n=4)
    proc = run_in_process(capsys, "replay", str(bag), "--out", str(tmp_path / "out"), "--quiet")
    assert_cli_error(proc, "replay", f"{bag}: simulated backend: frame 1 has no gt_objects")
    assert "record /opennerf/gt/objects or pick a real backend" in proc.stderr


def test_replay_missing_bag_and_no_bag(tmp_path, capsys):
    assert_cli_error(run_in_process(capsys, "replay", str(tmp_path / "nope.mcap")), "replay", "no such file")
    assert_cli_error(run_in_process(capsys, "replay"), "replay", "required: bag")


@needs_real_rosbag2
@pytest.mark.parametrize("bag", ["talker_mcap", "cdr_test_mcap", "cdr_test_sqlite3"])
def test_replay_on_real_bags_says_there_is_no_camera_data(bag, tmp_path, capsys):
    proc = run_in_process(capsys, "replay", str(REAL_BAGS / bag), "--out", str(tmp_path), "--quiet")
    assert_cli_error(proc, "replay", "no camera data")
    assert "/topic" in proc.stderr or "/test_topic" in proc.stderr  # it lists what the bag has


@needs_real_rosbag2
def test_replay_on_a_real_bag_as_a_process(tmp_path):
    proc = run_cli("replay", str(REAL_BAGS / "talker_mcap"), "--out", str(tmp_path), "--quiet")
    assert_cli_error(proc, "replay", "no camera data", "/rosout")


def test_replay_rejects_a_bad_query_gt_before_training(demo_bag, tmp_path, capsys):
    proc = run_in_process(capsys, "replay", str(demo_bag), "--iters", "1", "--max-frames", "3", "--query-gt", "mug",
                          "--out", str(tmp_path), "--quiet")
    assert_cli_error(proc, "replay", "expected TEXT=ID")
    assert "trained" not in proc.stdout  # a typo must not cost a whole training run


def test_replay_reports_dropped_frames(tmp_path, capsys):
    """Frames without a pose are dropped, and the run says so (counts by reason) but goes on with the others."""
    ids = np.zeros((H_TEST, W_TEST), np.uint16)
    ids[6:18, 8:24] = 1
    with McapBag(tmp_path / "gaps.mcap") as bag:
        bag.string("/opennerf/gt/labels", 10**9, json.dumps({"objects": {"1": "box"}}))
        for i in range(8):
            stamp = 10**9 + i * 100_000_000
            bag.camera_info("/camera/camera_info", stamp)
            bag.image("/camera/image_raw", stamp, pattern_image(i))
            bag.ids("/opennerf/gt/objects", stamp, ids)
            if i < 5:  # the last 3 images have no pose
                bag.pose_stamped("/camera/pose", stamp, camera_pose(stamp * 1e-9))
    proc = run_in_process(capsys, "replay", str(tmp_path / "gaps.mcap"), "--iters", "1", "--query", "box",
                          "--holdout-every", "4", "--out", str(tmp_path / "out"), "--quiet")
    assert proc.returncode == 0, proc.stderr[-3000:]
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("opennerf replay: warning:")]
    assert warnings == ["opennerf replay: warning: dropped 3 inputs (3 no pose: image newer than the last pose); "
                        "8 images on /camera/image_raw gave 5 frames"], proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])["summary"]
    assert (summary["train_frames"], summary["held_out"]) == (3, 2)


def test_replay_compressed_bag_with_tf_poses_and_holdout_every_4(tmp_path, capsys):
    bag = tmp_path / "compressed.mcap"
    proc = run_in_process(capsys, "make-scene", str(bag), "--frames", "8", "--size", "64x48", "--compressed",
                          "--quiet")
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "out"
    proc = run_in_process(capsys, "replay", str(bag), "--fixed-frame", "world", "--holdout-every", "4",
                          "--iters", "1", "--query", "mug", "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "every 4th frame held out" in proc.stdout
    assert "warning" not in proc.stderr  # every JPEG frame got a pose from /tf
    summary = json.loads(proc.stdout.strip().splitlines()[-1])["summary"]
    assert (summary["train_frames"], summary["held_out"]) == (6, 2)  # frames 0 and 4 held out
    for view in ("0000", "0004"):
        assert (out / "images" / f"mug_view{view}_relevancy.png").is_file()
        assert (out / "images" / f"mug_view{view}_overlay.png").is_file()
    assert not list((out / "images").glob("*_view0001_*"))
    assert (out / "clouds" / "mug.ply").is_file() and (out / "checkpoint.safetensors").is_file()


# ----- --query-gt ---------------------------------------------------------------------------------------------------

LABELS = SceneLabels(objects={1: "mug", 2: "toy car", 5: "Bowl"},
                     parts={11: ("handle", 1), 12: ("wheel", 2), 13: ("wheel", 2)})


@pytest.mark.parametrize(
    ("spec", "text", "ids"),
    [
        ("mug=1", "mug", [1]),
        ("red things=1, 2 ,5", "red things", [1, 2, 5]),
        ("cup handle=handle", "cup handle", [11]),
        ("a car=toy car", "a car", [2]),
        ("wheels=WHEEL", "wheels", [12, 13]),  # names are case-insensitive; a shared part name gives every id
        ("car and its wheels=toy car,wheel,", "car and its wheels", [2, 12, 13]),  # empty items are skipped
        ("bowl=bowl,13", "bowl", [5, 13]),
        ("x=y=1", "x=y", [1]),  # the last "=" separates the text from the ids
    ],
)
def test_parse_query_gt_ids_and_label_names(spec, text, ids):
    q = parse_query_gt(spec, LABELS)
    assert (q.text, q.gt_ids, q.kind) == (text, ids, "custom")


def test_parse_query_gt_takes_any_id_when_the_bag_has_no_labels():
    assert parse_query_gt("thing=99", SceneLabels()).gt_ids == [99]  # annotation images may come without labels


@pytest.mark.parametrize(
    ("spec", "labels", "fragment"),
    [
        ("mug=spoon", LABELS, "'spoon' is neither an id nor a label; labels: bowl, handle, mug, toy car, wheel"),
        ("mug=1,cup", LABELS, "'cup' is neither an id nor a label"),
        ("mug=spoon", SceneLabels(), "labels: none (the bag has no labels)"),
        ("mug=-1", LABELS, "'-1' is neither an id nor a label"),
        ("bowl=bowl,99", LABELS, "id 99 is not an annotated object or part; ids: 1=mug, 2=toy car, 5=Bowl, 11=handle"),
        ("mug", LABELS, "expected TEXT=ID[,ID...]"),
        (" =1", LABELS, "the query text is empty"),
        ("mug= , ", LABELS, "no ids given"),
    ],
)
def test_parse_query_gt_errors(spec, labels, fragment):
    with pytest.raises(ValueError) as err:
        parse_query_gt(spec, labels)
    assert fragment in str(err.value) and repr(spec) in str(err.value)
