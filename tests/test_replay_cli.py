"""``opennerf replay`` and ``opennerf query`` end to end on a small generated bag (subprocesses, the real commands),
and their errors: one ``opennerf CMD: error:`` message, exit status 2, never a traceback."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import run_cli

from opennerf_core.outputs import read_ply
from ros2_opennerf import cli

pytestmark = pytest.mark.usefixtures("torch_one_thread")

REAL_BAGS = Path("/work/shared/data/real/rosbag2")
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
        assert m["level"] in ("object", "part")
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
    mean = metrics["mean"]
    assert mean["auroc"] > 0.8, mean  # chance: 0.5
    assert mean["fpr95"] < 0.5, mean  # chance: 0.95
    chance = float(np.mean([rates[q] for q in rates]))
    assert mean["auprc"] > 3 * chance, (mean, chance)
    # Per query: most objects far above their own chance level.
    above = [q for q in rates if queries[q]["auprc"] > 3 * rates[q] and queries[q]["auroc"] > 0.7]
    assert len(above) >= 0.75 * len(rates), {q: (queries[q]["auprc"], rates[q]) for q in rates}


def test_replay_writes_images_clouds_and_a_checkpoint(replay_out):
    assert (replay_out / "checkpoint.pt").is_file()
    images = replay_out / "images"
    assert list(images.glob("mug_view*_relevancy.png")) and list(images.glob("mug_view*_overlay.png"))
    assert list(images.glob("view*_rgb_rendered.png"))
    cloud = read_ply(replay_out / "clouds" / "mug.ply")
    assert len(cloud["xyz"]) > 0 and cloud["rgb"].dtype == np.uint8
    assert np.all(np.isfinite(cloud["relevancy"]))
    assert not list(replay_out.rglob(".*"))  # no temporary files left


def test_query_command_answers_from_the_checkpoint(replay_out, tmp_path):
    out = tmp_path / "q"
    proc = run_cli("query", str(replay_out / "checkpoint.pt"), "--query", "mug", "--query", "coffee cup",
                   "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    answers = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert [a["query"] for a in answers] == ["mug", "coffee cup"]
    for a in answers:
        assert a["level_used"] in ("object", "part") and a["num_points"] > 0
        assert Path(a["files"]["cloud"]).is_file()
    assert (out / "mug.ply").is_file() and (out / "mug_relevancy.png").is_file()


def test_query_command_errors(replay_out, tmp_path, capsys):
    def run(*args):
        return run_in_process(capsys, "query", *args)

    assert_cli_error(run(str(tmp_path / "missing.pt"), "--query", "mug"), "query", "no such file")
    proc = run(str(replay_out / "checkpoint.pt"), "--query", "  ", "--out", str(tmp_path))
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
    ],
)
def test_replay_bad_arguments(demo_bag, tmp_path, capsys, args, fragment):
    proc = run_in_process(capsys, "replay", str(demo_bag), *args, "--out", str(tmp_path), "--quiet")
    assert_cli_error(proc, "replay", fragment)
    assert not (tmp_path / "checkpoint.pt").exists()


def test_replay_missing_bag_and_no_bag(tmp_path, capsys):
    assert_cli_error(run_in_process(capsys, "replay", str(tmp_path / "nope.mcap")), "replay", "no such file")
    assert_cli_error(run_in_process(capsys, "replay"), "replay", "required: bag")


@pytest.mark.skipif(not REAL_BAGS.is_dir(), reason="the real rosbag2 recordings are not on this machine")
@pytest.mark.parametrize("bag", ["talker_mcap", "cdr_test_mcap", "cdr_test_sqlite3"])
def test_replay_on_real_bags_says_there_is_no_camera_data(bag, tmp_path, capsys):
    proc = run_in_process(capsys, "replay", str(REAL_BAGS / bag), "--out", str(tmp_path), "--quiet")
    assert_cli_error(proc, "replay", "no camera data")
    assert "/topic" in proc.stderr or "/test_topic" in proc.stderr  # it lists what the bag has


@pytest.mark.skipif(not REAL_BAGS.is_dir(), reason="the real rosbag2 recordings are not on this machine")
def test_replay_on_a_real_bag_as_a_process(tmp_path):
    proc = run_cli("replay", str(REAL_BAGS / "talker_mcap"), "--out", str(tmp_path), "--quiet")
    assert_cli_error(proc, "replay", "no camera data", "/rosout")


def test_replay_rejects_a_bad_query_gt_before_training(demo_bag, tmp_path, capsys):
    proc = run_in_process(capsys, "replay", str(demo_bag), "--iters", "1", "--max-frames", "3", "--query-gt", "mug",
                          "--out", str(tmp_path), "--quiet")
    assert_cli_error(proc, "replay", "expected TEXT=ID")
    assert "trained" not in proc.stdout  # a typo must not cost a whole training run
