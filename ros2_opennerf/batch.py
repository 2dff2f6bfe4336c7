"""Many sources, one ``opennerf replay`` each, as Ray tasks: on a local Ray (the default) or a cluster by address.

Layout of the output directory ``DIR``:

- ``DIR/<name>/``: one source's results exactly as replay writes them (checkpoint.safetensors, clouds/, images/,
  metrics.json with ``--eval``), plus ``replay.log`` (replay's output) and ``batch.json``, the marker of a complete
  source: its record, written last (temporary file + rename) into the job's temporary directory, which is then
  renamed to ``DIR/<name>/``. A directory without the marker is never taken as done.
- ``DIR/summary.json``: every source's record (status, frames, training time, query answers, metrics), rewritten
  atomically after each source finishes, so an interrupted run leaves a true summary behind.
- ``DIR/.batch/``: the jobs' temporary directories (``<name>.<token>.partial``), the last failed attempt's log of each
  failed source (``<name>.failed.log``) and the lock that keeps two drivers off one ``DIR``.

A task is a plain function (:func:`run_replay_job`): it reads its source by path (shared storage on a cluster),
writes under a temporary name, renames when complete and returns a small record. The driver (:func:`run_batch`)
skips complete sources, keeps at most as many jobs in flight as the cluster has room for, retries a failed source
and reports it with its error without stopping the others.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import json
import logging
import math
import os
import shutil
import signal
import socket
import sys
import threading
import time
import traceback
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from ros2_opennerf.batch_results import read_replay_results

MARKER = "batch.json"
"""The record of a complete source, in its result directory; written last."""
LOG_NAME = "replay.log"
"""Replay's standard output and error, in the result directory."""
WORK_DIR = ".batch"
"""Temporary job directories, failed attempts' logs and the driver's lock, under the output directory."""
SUMMARY = "summary.json"
"""Every source's record, under the output directory."""
SOURCE_SUFFIXES = (".mcap", ".db3")
"""File suffixes left out of a source's result-directory name (``run1.mcap`` -> ``run1``)."""
LOCAL_OBJECT_STORE_BYTES = 128 * 1024**2
"""Object store of the local Ray: records are a few kB; Ray's default (30% of RAM) is a lot on a shared machine."""


class BatchError(ValueError):
    """A batch the user can fix: clashing source names, a missing source, a cluster too small for one job."""


@dataclass
class Job:
    """One source and the directory name its results land in."""

    source: str
    """absolute path of the source (a bag file, a rosbag2 directory or an image folder)"""
    name: str
    """its result directory under the output directory"""


@dataclass
class BatchConfig:
    """How to run the replays; the replay options themselves are replay's own parsed options."""

    out_dir: Path
    """output directory: DIR/<name>/ per source, DIR/summary.json"""
    replay_options: dict = field(default_factory=dict)
    """replay's parsed options (argparse dest -> value), the source and output directory left out"""
    source_option: str = "bag"
    """the dest of replay's source argument"""
    address: str | None = None
    """a running Ray cluster to join ("auto" or HOST:PORT); None starts a local Ray on this machine"""
    num_cpus: int | None = None
    """CPUs of the local Ray (None: all of this machine's); only without ``address``"""
    cpus_per_job: float = 1.0
    """CPUs Ray reserves per replay; also its torch / OpenMP threads (at least one)"""
    gpus_per_job: float = 0.0
    """GPUs Ray reserves per replay (fractions share a GPU)"""
    retries: int = 1
    """attempts after a source's first failure before it is reported as failed"""
    progress: bool = True
    """one progress bar over the sources on standard error"""


def source_name(source: str | os.PathLike) -> str:
    """The result-directory name of a source: a directory's name, a bag file's name without its suffix."""
    path = Path(source)
    name = path.name
    if path.suffix.lower() in SOURCE_SUFFIXES and not path.is_dir():
        name = path.stem
    if not name or name in (".", ".."):
        name = Path(os.path.abspath(source)).name
    return name


def plan_jobs(sources: list[str], check_exist: bool = True) -> list[Job]:
    """Absolute paths and result names of ``sources``; a missing source (when checked) or two sources that would
    write the same result directory are a :class:`BatchError`."""
    jobs: list[Job] = []
    by_name: dict[str, str] = {}
    for source in sources:
        path = os.path.abspath(source)
        if check_exist and not os.path.exists(path):
            raise BatchError(f"{source}: no such file or directory (expected a bag, a rosbag2 directory or an image "
                             "folder)")
        name = source_name(path)
        if name.startswith(".") or name == SUMMARY:
            raise BatchError(f"{source}: its result name {name!r} is reserved; rename the source")
        if name in by_name:
            if by_name[name] == path:
                continue  # the same source named twice runs once
            raise BatchError(f"{by_name[name]} and {source} would both write DIR/{name}/; rename one of them")
        by_name[name] = path
        jobs.append(Job(path, name))
    return jobs


def read_marker(result_dir: Path) -> dict | None:
    """The record of a complete source, or None when ``result_dir`` holds no (readable) marker."""
    try:
        record = json.loads((result_dir / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("status") == "done" else None


def set_threads(threads: int) -> None:
    """One process's compute threads: OpenMP/MKL for libraries loaded later, torch's intra-op pool now."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)


def threads_for(cpus_per_job: float) -> int:
    """Threads of a job that Ray gives ``cpus_per_job`` CPUs (fractions share a core: one thread)."""
    return max(1, int(math.floor(cpus_per_job)))


def run_replay_job(job: Job, out_dir: str, replay_options: dict, source_option: str = "bag", threads: int = 1,
                   attempt: int = 1) -> dict:
    """Replay one source into ``out_dir/<name>/`` and return its record; never raises for a failed replay.

    The Ray task of :func:`run_batch` (and a plain function: the benchmark runs it in-process too). Replay runs in
    this process with its own parsed options; its output goes to ``replay.log``. The results are written into
    ``out_dir/.batch/<name>.<token>.partial/``, the marker last, and the directory is renamed to ``out_dir/<name>/``
    only when complete.
    """
    from opennerf_core.outputs import write_json
    from ros2_opennerf.cli import CliError
    from ros2_opennerf.commands import replay

    started, started_at = time.monotonic(), time.time()
    set_threads(threads)
    out = Path(out_dir)
    work = out / WORK_DIR
    tmp = work / f"{job.name}.{uuid.uuid4().hex[:12]}.partial"
    tmp.mkdir(parents=True)
    log_path = tmp / LOG_NAME
    record = {"name": job.name, "source": job.source, "attempts": attempt, "host": socket.gethostname(),
              "pid": os.getpid(), "threads": threads, "started_at": round(started_at, 3)}
    error = None
    try:
        with open(log_path, "w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            try:
                rc = replay.run(_replay_args(replay, job.source, tmp, replay_options, source_option))
                if rc:
                    error = f"replay exited with status {rc}"
            except CliError as exc:  # the user-facing error replay would have printed
                error = str(exc)
                print(f"opennerf replay: error: {exc}", file=log)
            except SystemExit as exc:  # replay's parser refused (printed to the log)
                error = f"replay's options were refused on {socket.gethostname()} (exit status {exc.code})"
            except Exception as exc:  # a bug or an unforeseen input: the traceback goes to the log
                error = f"{type(exc).__name__}: {exc}".splitlines()[0]
                traceback.print_exc(file=log)
    except BaseException:  # interrupted (Ray's cancel, Ctrl-C): leave nothing half-written behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    record["wall_seconds"] = round(time.monotonic() - started, 1)
    record["finished_at"] = round(time.time(), 3)
    if error is not None:
        failed_log = work / f"{job.name}.failed.log"
        os.replace(log_path, failed_log)
        shutil.rmtree(tmp, ignore_errors=True)
        return {**record, "status": "failed", "error": error, "log": str(failed_log)}
    record.update(read_replay_results(tmp, log_path.read_text(errors="replace")))
    final = out / job.name
    record.update(status="done", error=None, out=str(final), log=str(final / LOG_NAME))
    write_json(tmp / MARKER, record)
    _publish(tmp, final, work)
    return record


def _replay_args(replay, source: str, out: Path, options: dict, source_option: str) -> argparse.Namespace:
    """Replay's namespace: its own parser's defaults (so an option this node's replay has and the driver's did not
    still has a value), then the driver's options, the source and the output directory."""
    parser = argparse.ArgumentParser(prog="opennerf replay")
    replay.add_parser(parser)
    args = parser.parse_args([source, "--out", str(out), "--quiet"])
    for dest, value in options.items():
        setattr(args, dest, value)
    setattr(args, source_option, source)
    return args


def _publish(tmp: Path, final: Path, work: Path) -> None:
    """Rename a complete job directory to its final name; a directory there without a marker is moved aside."""
    if final.exists() and read_marker(final) is None:
        stale = work / f"{final.name}.{uuid.uuid4().hex[:12]}.stale"
        os.rename(final, stale)
        shutil.rmtree(stale, ignore_errors=True)
    try:
        os.rename(tmp, final)
    except OSError:
        if read_marker(final) is None:
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # an earlier attempt finished first: keep its results


@contextlib.contextmanager
def locked_out_dir(out_dir: Path):
    """Hold ``out_dir``'s lock: a second driver on the same directory is a :class:`BatchError`."""
    work = out_dir / WORK_DIR
    work.mkdir(parents=True, exist_ok=True)
    with open(work / "lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BatchError(f"{out_dir}: another `opennerf batch` is writing there (lock {work / 'lock'})") from None
        yield


def start_ray(address: str | None = None, num_cpus: int | None = None) -> None:
    """Join the cluster at ``address``, or start a local Ray on this machine: ``num_cpus`` CPUs, no dashboard, no
    usage statistics, every server on 127.0.0.1 only, no memory monitor (see below)."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    if address is None:
        # Read when ray is imported: the node's IP is then the loopback address and its gRPC servers bind to it.
        if "ray" in sys.modules and not os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") == "0":
            raise RuntimeError("start_ray(): a local Ray must be started before anything imports ray, so that it "
                               "listens on 127.0.0.1 only")
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        # Ray's memory monitor judges the whole machine and kills a job for other programs' memory (seen on a shared
        # 24 GiB machine); the kernel still stops a job that exhausts memory, and the driver retries or reports it.
        os.environ.setdefault("RAY_memory_monitor_refresh_ms", "0")
        # Ray's workers stay the kernel's first victims when memory runs out (oom_score_adj 1000): a killed job is
        # retried or reported, which other programs on the machine cannot do.
    import ray

    kwargs = {"logging_level": logging.ERROR, "log_to_driver": False}
    if address is None:
        try:
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False,
                     object_store_memory=LOCAL_OBJECT_STORE_BYTES, **kwargs)
        except Exception as exc:  # Ray's daemons did not come up (e.g. a start-up timeout on an overloaded machine)
            message = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise BatchError(f"the local Ray did not start ({type(exc).__name__}: {message}); run again") from None
        node_ip = ray.util.get_node_ip_address()
        if node_ip != "127.0.0.1":
            ray.shutdown()
            raise RuntimeError(f"the local Ray took the address {node_ip}, not 127.0.0.1")
    else:
        try:
            ray.init(address=address, **kwargs)
        except ConnectionError as exc:
            hint = "" if os.environ.get("RAY_AUTH_MODE") else (
                "; a cluster started with token authentication also needs RAY_AUTH_MODE=token and its token here")
            raise BatchError(f"--address {address}: no Ray cluster answered ({exc}){hint}") from None


def job_slots(cpus_per_job: float, gpus_per_job: float) -> int:
    """How many jobs the connected Ray cluster can run at once; a cluster too small for one is a BatchError."""
    import ray

    resources = ray.cluster_resources()
    slots = int(resources.get("CPU", 0) // cpus_per_job) if cpus_per_job > 0 else 1 << 30
    if gpus_per_job > 0:
        slots = min(slots, int(resources.get("GPU", 0) // gpus_per_job))
    if slots < 1:
        raise BatchError(f"one job needs {cpus_per_job:g} CPUs and {gpus_per_job:g} GPUs; the Ray cluster has "
                         f"{resources.get('CPU', 0):g} CPUs and {resources.get('GPU', 0):g} GPUs")
    return slots


@dataclass
class BatchResult:
    """What a run did: every source's record, in the order given."""

    records: list[dict]
    counts: dict[str, int] = dataclasses.field(default_factory=dict)
    """status -> number of sources: done (this run), skipped (done earlier), failed, interrupted"""


def write_summary(out_dir: Path, jobs: list[Job], records: dict[str, dict], config: BatchConfig) -> BatchResult:
    """``DIR/summary.json`` (atomically) from the records so far; a source without one is ``pending``."""
    from opennerf_core.outputs import write_json

    ordered = [records.get(job.name, {"name": job.name, "source": job.source, "status": "pending"}) for job in jobs]
    counts: dict[str, int] = {}
    for record in ordered:
        counts[record["status"]] = counts.get(record["status"], 0) + 1
    write_json(out_dir / SUMMARY, {"out": str(out_dir), "counts": counts, "sources": ordered,
                                   "replay_options": _jsonable(config.replay_options)})
    return BatchResult(ordered, counts)


def _jsonable(options: dict) -> dict:
    return {k: v if isinstance(v, (str, int, float, bool, type(None), list)) else str(v) for k, v in options.items()}


def run_batch(jobs: list[Job], config: BatchConfig, log=print) -> BatchResult:
    """Run every incomplete job on Ray (a local one, or ``config.address``); returns when all are done or failed.

    A complete source (its marker present) is skipped without starting Ray. A failed attempt (replay's error, or
    its worker died) is retried up to ``config.retries`` times. KeyboardInterrupt cancels the jobs in flight, writes
    the summary (those jobs ``interrupted``) and propagates: the same call later finishes the rest.
    """
    out = Path(config.out_dir).absolute()
    records: dict[str, dict] = {}
    todo: list[Job] = []
    with locked_out_dir(out):
        for job in jobs:
            done = read_marker(out / job.name)
            if done is not None:
                records[job.name] = {**done, "status": "skipped"}
            else:
                todo.append(job)
        _remove_partials(out)
        result = write_summary(out, jobs, records, config)
        if not todo:
            return result
        start_ray(config.address, config.num_cpus)
        try:
            return _drive(todo, jobs, records, out, config, log)
        finally:
            import ray

            ray.shutdown()
            _remove_partials(out)


def _drive(todo: list[Job], jobs: list[Job], records: dict[str, dict], out: Path, config: BatchConfig,
           log) -> BatchResult:
    import ray
    from tqdm.auto import tqdm

    threads = threads_for(config.cpus_per_job)
    threads_env = {var: str(threads) for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    # A fresh worker per job (max_calls=1): torch's threads are set before its first use and nothing one replay
    # leaves in memory reaches the next. Retries are the driver's, for replay errors and dead workers alike.
    task = ray.remote(
        num_cpus=config.cpus_per_job, num_gpus=config.gpus_per_job, max_calls=1, max_retries=0,
        runtime_env={"env_vars": threads_env},
    )(run_replay_job)
    queue = deque((job, 1) for job in todo)
    in_flight: dict = {}
    skipped = sum(r["status"] == "skipped" for r in records.values())
    bar = tqdm(total=len(jobs), initial=skipped, desc="sources", unit="source", disable=not config.progress,
               dynamic_ncols=True, file=sys.stderr)
    write = bar.write if config.progress else log

    shown = [""]

    def show() -> None:
        failed = sum(r["status"] == "failed" for r in records.values())
        done = sum(r["status"] in ("done", "skipped") for r in records.values())
        counts = f"running {len(in_flight)}, done {done}, failed {failed}"
        if counts != shown[0]:  # redraw on change only: a log file gets one line per change, not one per second
            shown[0] = counts
            bar.set_postfix_str(counts, refresh=True)

    interrupted = _latch_sigint()
    try:
        while queue or in_flight:
            if interrupted.is_set():  # a Ctrl-C whose KeyboardInterrupt was lost on the way
                raise KeyboardInterrupt
            try:
                slots = job_slots(config.cpus_per_job, config.gpus_per_job)  # again each time: a cluster may change
            except BatchError:
                if not in_flight:
                    raise
                slots = 0  # a node left: finish what runs, then judge again
            while queue and len(in_flight) < slots:
                job, attempt = queue.popleft()
                ref = task.remote(job, str(out), config.replay_options, config.source_option, threads, attempt)
                in_flight[ref] = (job, attempt)
            show()
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
            for ref in ready:
                job, attempt = in_flight.pop(ref)
                try:
                    record = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died (killed, out of memory) or Ray failed it
                    message = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                    record = {"name": job.name, "source": job.source, "attempts": attempt, "status": "failed",
                              "error": f"{type(exc).__name__}: {message}"[:500]}
                if record["status"] == "failed" and attempt <= config.retries:
                    write(f"{job.name}: attempt {attempt} failed ({record['error']}); trying again")
                    queue.append((job, attempt + 1))
                    continue
                records[job.name] = record
                write_summary(out, jobs, records, config)
                bar.update(1)
                if record["status"] == "done":
                    write(f"{job.name}: done in {record.get('wall_seconds', 0):.0f} s -> {record['out']}")
                else:
                    write(f"{job.name}: failed after {attempt} attempts: {record['error']}")
        show()
    except KeyboardInterrupt:
        for ref, (job, attempt) in in_flight.items():
            ray.cancel(ref, force=True)
            records[job.name] = {"name": job.name, "source": job.source, "attempts": attempt,
                                 "status": "interrupted"}
        write_summary(out, jobs, records, config)
        raise
    finally:
        bar.close()
        interrupted.restore()
    return write_summary(out, jobs, records, config)


class _SigintLatch(threading.Event):
    """Set by Ctrl-C; ``restore`` puts the previous handler back."""

    previous = None

    def restore(self) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)
            self.previous = None


def _latch_sigint() -> _SigintLatch:
    """A SIGINT handler for the driver loop that remembers the signal as well as raising KeyboardInterrupt: the
    loop checks the latch each turn, so a Ctrl-C ends the run even if its KeyboardInterrupt is lost inside a library
    call (the test suite twice saw a run go on to finish its second bag after Ctrl-C; the cause is not found)."""
    latch = _SigintLatch()
    if threading.current_thread() is not threading.main_thread():
        return latch  # handlers can only be set from the main thread; KeyboardInterrupt alone there

    def on_sigint(signum, frame) -> None:  # noqa: ANN001 - signal handler signature
        latch.set()
        raise KeyboardInterrupt

    latch.previous = signal.signal(signal.SIGINT, on_sigint)
    return latch


def _remove_partials(out: Path) -> None:
    """Temporary job directories a killed run left (only while holding the lock: no job of ours is writing)."""
    for path in (out / WORK_DIR).glob("*.partial"):
        shutil.rmtree(path, ignore_errors=True)
