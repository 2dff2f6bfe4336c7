"""``opennerf batch`` on a real local Ray (2 workers) over small generated bags, one of them damaged: two results and
one reported failure, a second run that skips the finished sources, and runs killed (Ctrl-C to the whole process
group, as a terminal sends it; SIGKILL) after the first bag that finish the rest on restart.

Each Ray job is a fresh worker process that imports the pipeline, so the jobs are kept tiny (6 frames of 48x36,
2 training steps)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, run_cli

from ros2_opennerf import cli
from ros2_opennerf.batch import MARKER, SUMMARY, WORK_DIR, BatchError, plan_jobs, source_name
from ros2_opennerf.batch_results import read_replay_results

REPLAY_OPTIONS = ["--iters", "2", "--max-frames", "6", "--holdout-every", "3", "--query", "mug"]
"""Options every tiny job gets (replay's own, passed through by batch)."""


def make_bag(path: Path, seed: int) -> Path:
    proc = run_cli("make-scene", str(path), "--frames", "6", "--size", "48x36", "--seed", str(seed), "--quiet")
    assert proc.returncode == 0, proc.stderr
    return path


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    good1 = make_bag(root / "kitchen.mcap", seed=0)
    good2 = make_bag(root / "office.mcap", seed=1)
    # A recording cut off mid-write: the first 2 kB of a real bag, then garbage.
    damaged = root / "damaged.mcap"
    damaged.write_bytes(good1.read_bytes()[:2048] + b"\x00garbage" * 64)
    return {"kitchen": good1, "office": good2, "damaged": damaged}


def batch_command(sources: list[Path], out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "ros2_opennerf.cli", "batch", *map(str, sources), "--out", str(out), *extra,
            *REPLAY_OPTIONS]


def run_batch_cli(sources: list[Path], out: Path, *extra: str) -> subprocess.CompletedProcess:
    return run_cli("batch", *map(str, sources), "--out", str(out), *extra, *REPLAY_OPTIONS, timeout=600)


def summary(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in json.loads((out / SUMMARY).read_text())["sources"]}


def assert_complete(out: Path, name: str) -> dict:
    """The source's results are replay's (checkpoint, clouds, answers) and its marker holds its record."""
    result = out / name
    marker = json.loads((result / MARKER).read_text())
    assert marker["status"] == "done" and marker["name"] == name
    assert any(result.glob("checkpoint.*")), sorted(p.name for p in result.iterdir())
    assert (result / "clouds").is_dir() and (result / "replay.log").is_file()
    return marker


def test_two_results_one_failure_then_a_second_run_skips_the_finished(bags, tmp_path):
    out = tmp_path / "batch"
    sources = [bags["kitchen"], bags["damaged"], bags["office"]]
    proc = run_batch_cli(sources, out, "--num-cpus", "2", "--cpus-per-job", "1", "--retries", "1", "--eval")
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stdout + proc.stderr
    assert "1 of 3 sources failed" in proc.stderr

    records = summary(out)
    assert [records[n]["status"] for n in ("kitchen", "damaged", "office")] == ["done", "failed", "done"]
    failed = records["damaged"]
    assert failed["attempts"] == 2  # the first try and one retry
    assert str(bags["damaged"]) in failed["error"] and "Traceback" not in failed["error"]
    assert Path(failed["log"]).is_file()
    assert not (out / "damaged").exists()  # a failed source leaves no result directory
    for name in ("kitchen", "office"):
        marker = assert_complete(out, name)
        record = records[name]
        assert record == marker
        assert record["frames"]["train"] + record["frames"]["held_out"] == 6
        assert record["frames"]["held_out"] == 2  # frames 0 and 3 of 6
        assert record["steps"] == 2 and record["train_seconds"] >= 0
        assert isinstance(record["queries"]["mug"]["found"], bool), record["queries"]
        assert isinstance(record["queries"]["mug"]["score"], float)
        metrics = json.loads((out / name / "metrics.json").read_text())
        assert record["metrics"]["mean"] == pytest.approx(metrics["mean"])
        assert record["threads"] == 1
    # Two workers: the two good bags ran at the same time, each in a fresh worker process.
    a, b = records["kitchen"], records["office"]
    assert a["started_at"] < b["finished_at"] and b["started_at"] < a["finished_at"], (a, b)
    assert a["pid"] != b["pid"]
    assert not list((out / WORK_DIR).glob("*.partial"))
    # The printed table: one row per source, the failure's error below it.
    table = proc.stdout
    assert "mug: found score" in table and "AUPRC %" in table
    for name, status in (("kitchen", "done"), ("damaged", "failed"), ("office", "done")):
        assert any(name in line and status in line for line in table.splitlines()), table
    assert f"damaged: {failed['error'][:40]}" in table.replace("\n", "")

    mtimes = {n: (out / n / MARKER).stat().st_mtime_ns for n in ("kitchen", "office")}
    again = run_batch_cli(sources, out, "--num-cpus", "2", "--retries", "0", "--eval")
    assert again.returncode == 1 and "Traceback" not in again.stderr, again.stdout[-3000:] + again.stderr[-3000:]
    records = summary(out)
    assert [records[n]["status"] for n in ("kitchen", "damaged", "office")] == ["skipped", "failed", "skipped"]
    assert records["damaged"]["attempts"] == 1  # --retries 0
    assert {n: (out / n / MARKER).stat().st_mtime_ns for n in ("kitchen", "office")} == mtimes
    assert records["kitchen"]["queries"] == summary_queries(out, "kitchen")


def summary_queries(out: Path, name: str) -> dict:
    return json.loads((out / name / MARKER).read_text())["queries"]


@pytest.mark.parametrize("how", ["ctrl-c", "sigkill"])
def test_a_run_killed_after_the_first_bag_finishes_the_rest_on_restart(bags, tmp_path, how):
    out = tmp_path / "batch"
    sources = [bags["kitchen"], bags["office"]]
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "OMP_NUM_THREADS": "1"}
    # One worker: the second bag starts when the first is done, and is running when the driver is killed.
    proc = subprocess.Popen(batch_command(sources, out, "--num-cpus", "1", "--quiet"), cwd=str(REPO), env=env,
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 600
        while not any((out / n / MARKER).exists() for n in ("kitchen", "office")):
            assert proc.poll() is None, proc.communicate()[0][-3000:]
            assert time.monotonic() < deadline, "no source finished in 10 minutes"
            time.sleep(0.2)
        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the driver and Ray's processes
        else:
            proc.kill()
        output = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    first = next(n for n in ("kitchen", "office") if (out / n / MARKER).exists())
    second = "office" if first == "kitchen" else "kitchen"
    if how == "ctrl-c":
        assert proc.returncode == 130, output[-3000:]
        assert "run the same command again" in output and "Traceback" not in output
        records = summary(out)
        # The second is interrupted, or still pending when Ctrl-C came between the first's marker and its start.
        assert records[first]["status"] == "done" and records[second]["status"] in ("interrupted", "pending"), records
    assert not (out / second / MARKER).exists()
    marker_mtime = (out / first / MARKER).stat().st_mtime_ns

    # Two retries: on a machine shared with other memory-hungry processes the kernel may kill a worker once.
    restart = run_batch_cli(sources, out, "--num-cpus", "1", "--retries", "2", "--quiet")
    assert restart.returncode == 0, restart.stdout[-3000:] + restart.stderr[-3000:]
    records = summary(out)
    assert records[first]["status"] == "skipped" and records[second]["status"] == "done", records
    assert (out / first / MARKER).stat().st_mtime_ns == marker_mtime
    assert_complete(out, second)
    assert not list((out / WORK_DIR).glob("*.partial"))  # the killed job's temporary directory is gone


def test_source_names_and_clashes(tmp_path):
    (tmp_path / "run1").mkdir()
    (tmp_path / "b").mkdir()
    for name in ("a.mcap", "b/a.mcap", "c.db3"):
        (tmp_path / name).write_bytes(b"")
    assert source_name(tmp_path / "a.mcap") == "a"
    assert source_name(tmp_path / "c.db3") == "c"
    assert source_name(str(tmp_path / "run1") + "/") == "run1"
    jobs = plan_jobs([str(tmp_path / "a.mcap"), str(tmp_path / "run1"), str(tmp_path / "a.mcap")])
    assert [j.name for j in jobs] == ["a", "run1"]  # the same source twice runs once
    with pytest.raises(BatchError, match="would both write DIR/a/"):
        plan_jobs([str(tmp_path / "a.mcap"), str(tmp_path / "b" / "a.mcap")])
    with pytest.raises(BatchError, match="no such file"):
        plan_jobs([str(tmp_path / "missing.mcap")])
    assert [j.name for j in plan_jobs([str(tmp_path / "missing.mcap")], check_exist=False)] == ["missing"]


def test_results_are_read_from_what_replay_writes(tmp_path):
    (tmp_path / "metrics.json").write_text(json.dumps(
        {"queries": {"mug": {"auprc": 0.5, "fpr95": 0.1, "auroc": 0.9, "level": "object"}},
         "mean": {"auprc": 0.5, "fpr95": 0.1, "auroc": 0.9}}))
    (tmp_path / "answers.json").write_text(json.dumps(
        {"answers": {"mug": {"query": "mug", "found": True, "score": 0.8}, "zebra": {"found": False, "score": 0.1}}}))
    log = 'replay ...\n{"summary": {"steps": 5, "train_seconds": 1.5, "train_frames": 7, "held_out": 1}}\n'
    result = read_replay_results(tmp_path, log)
    assert result["frames"] == {"train": 7, "held_out": 1}
    assert result["steps"] == 5 and result["train_seconds"] == 1.5
    assert result["queries"] == {"mug": {"found": True, "score": 0.8}, "zebra": {"found": False, "score": 0.1}}
    assert result["metrics"]["mean"]["auprc"] == 0.5 and result["metrics"]["queries"]["mug"]["level"] == "object"
    bare = read_replay_results(tmp_path / "nothing", "no json here")
    assert bare["frames"] == {"train": None, "held_out": None} and bare["queries"] == {} and bare["metrics"] is None


def test_batch_takes_every_replay_option(monkeypatch):
    """Options added to replay become batch options: batch builds them from replay's own parser."""
    import argparse

    from ros2_opennerf.commands import batch, replay

    replay_parser = argparse.ArgumentParser()
    replay.add_parser(replay_parser)
    batch_parser = argparse.ArgumentParser()
    batch.add_parser(batch_parser)
    replay_options = {s for a in replay_parser._actions for s in a.option_strings} - {"-h", "--help"}
    batch_options = {s for a in batch_parser._actions for s in a.option_strings}
    assert replay_options - batch.BATCH_OWN <= batch_options
    args = batch_parser.parse_args(["a.mcap", "--out", "o", "--iters", "7", "--query", "mug", "--eval"])
    assert args.iters == 7 and args.query == ["mug"] and args.eval
    assert set(args.batch_replay_dests) >= {"iters", "query", "eval", "holdout_every"}
    assert "out" not in args.batch_replay_dests and args.batch_source_dest == "bag"


@pytest.mark.parametrize("argv, fragment", [
    (["--address", "auto", "--num-cpus", "2"], "--num-cpus sizes the local Ray"),
    (["--retries", "-1"], "--retries -1"),
    (["--cpus-per-job", "0"], "--cpus-per-job 0"),
])
def test_batch_option_errors_are_one_line(tmp_path, capsys, argv, fragment):
    rc = cli.main(["batch", str(tmp_path / "x.mcap"), "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and fragment in err and "Traceback" not in err


def test_a_missing_source_is_named_before_ray_starts(tmp_path, capsys):
    rc = cli.main(["batch", str(tmp_path / "nowhere.mcap"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "nowhere.mcap: no such file" in err


def test_the_driver_remembers_a_ctrl_c_whose_keyboard_interrupt_was_swallowed():
    import os
    import signal

    from ros2_opennerf.batch import _latch_sigint

    before = signal.getsignal(signal.SIGINT)
    latch = _latch_sigint()
    try:
        assert not latch.is_set()
        try:  # a library call that swallows the KeyboardInterrupt on its way
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handler runs between bytecodes of the main thread
                pass
        except KeyboardInterrupt:
            pass
        assert latch.is_set()  # the driver's next turn raises it again
    finally:
        latch.restore()
    assert signal.getsignal(signal.SIGINT) is before
