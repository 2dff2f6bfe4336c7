"""``opennerf batch SOURCE... --out DIR``: one ``opennerf replay`` per source as a Ray task, resumable.

Every option of ``opennerf replay`` is an option of batch too (taken from replay's own parser, so options added to
replay appear here) and applies to every source. Without ``--address`` a local Ray starts on this machine; with it
batch joins a running cluster (``ray start --head`` on one node, ``ray start --address HEAD:6379`` on the others;
the same environment and the same paths on every node).
"""

from __future__ import annotations

import argparse
import math
import sys

from ros2_opennerf.cli import CliError

BATCH_OWN = frozenset({"--out", "--quiet"})
"""Replay options that batch defines itself (the output directory is per source; replay in a job is always quiet)."""


class ReplayOptions:
    """Stands in for a parser while ``replay.add_parser`` fills it: forwards each option to batch's parser (in a
    group of its own) and records its dest, leaving out replay's source positional and :data:`BATCH_OWN`."""

    def __init__(self, target, dests: list[str], sources: list[str]) -> None:
        self._target = target
        self.dests = dests
        """the dests of the forwarded options, in order"""
        self.sources = sources
        """the dests of the positionals left out (replay's source)"""

    def add_argument(self, *names: str, **kwargs):
        if names and not names[0].startswith("-"):
            self.sources.append(kwargs.get("dest", names[0]))
            return None
        if BATCH_OWN & set(names):
            return None
        action = self._target.add_argument(*names, **kwargs)
        self.dests.append(action.dest)
        return action

    def add_mutually_exclusive_group(self, **kwargs) -> ReplayOptions:
        return ReplayOptions(self._target.add_mutually_exclusive_group(**kwargs), self.dests, self.sources)

    def add_argument_group(self, *args, **kwargs) -> ReplayOptions:
        return self  # batch's parser already holds replay's options in one group

    def __getattr__(self, name: str):
        return getattr(self._target, name)


def add_parser(p: argparse.ArgumentParser) -> None:
    from ros2_opennerf.commands import replay

    p.add_argument("sources", nargs="+", metavar="SOURCE",
                   help="bags (.mcap, .db3), rosbag2 directories or image folders; results in DIR/<name>/")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (DIR/<name>/, DIR/summary.json)")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="join this Ray cluster ('auto' or HEAD:6379); default: a local Ray on this machine")
    p.add_argument("--num-cpus", type=int, default=None, metavar="N",
                   help="CPUs of the local Ray (default: all of this machine's); not with --address")
    p.add_argument("--cpus-per-job", type=float, default=1.0, metavar="N",
                   help="CPUs per replay, also its torch/OpenMP threads (default 1)")
    p.add_argument("--gpus-per-job", type=float, default=0.0, metavar="G",
                   help="GPUs per replay (default 0; 0.5 shares one)")
    p.add_argument("--retries", type=int, default=1, metavar="K",
                   help="attempts after a source's first failure before it is reported failed (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    group = p.add_argument_group("replay options", "applied to every source (see `opennerf replay --help`)")
    forwarded = ReplayOptions(group, [], [])
    replay.add_parser(forwarded)
    if len(forwarded.sources) != 1:
        raise RuntimeError(f"replay's parser has positionals {forwarded.sources}; batch expects one source")
    p.set_defaults(batch_replay_dests=tuple(forwarded.dests), batch_source_dest=forwarded.sources[0])


def run(args: argparse.Namespace) -> int:
    from ros2_opennerf.batch import BatchConfig, BatchError, plan_jobs, run_batch

    if args.retries < 0:
        raise CliError(f"--retries {args.retries}: expected 0 or more")
    if not args.cpus_per_job > 0:
        raise CliError(f"--cpus-per-job {args.cpus_per_job}: expected more than 0")
    if not args.gpus_per_job >= 0:
        raise CliError(f"--gpus-per-job {args.gpus_per_job}: expected 0 or more")
    if args.num_cpus is not None:
        if args.address:
            raise CliError("--num-cpus sizes the local Ray; a cluster joined with --address has its own CPUs")
        if args.num_cpus < 1:
            raise CliError(f"--num-cpus {args.num_cpus}: expected at least 1")
    config = BatchConfig(
        out_dir=args.out,
        replay_options={dest: getattr(args, dest) for dest in args.batch_replay_dests},
        source_option=args.batch_source_dest,
        address=args.address,
        num_cpus=args.num_cpus,
        cpus_per_job=args.cpus_per_job,
        gpus_per_job=args.gpus_per_job,
        retries=args.retries,
        progress=not args.quiet,
    )
    try:
        # On a cluster the sources are read by the workers: the driver's node need not see them.
        jobs = plan_jobs(args.sources, check_exist=args.address is None)
        where = f"the Ray cluster at {args.address}" if args.address else "a local Ray on this machine"
        print(f"batch: {len(jobs)} sources into {args.out}/ on {where}, {args.cpus_per_job:g} CPUs"
              + (f" and {args.gpus_per_job:g} GPUs" if args.gpus_per_job else "") + " per job", flush=True)
        result = run_batch(jobs, config)
    except BatchError as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:
        print(f"batch interrupted: finished sources are kept in {args.out}/; run the same command again to do the "
              "rest", file=sys.stderr, flush=True)
        raise
    print_batch_table(result.records, queries=args.query, with_metrics=args.eval)
    counts = ", ".join(f"{n} {status}" for status, n in result.counts.items())
    print(f"{counts}; summary in {args.out}/summary.json")
    failed = result.counts.get("failed", 0)
    if failed:
        print(f"opennerf batch: {failed} of {len(result.records)} sources failed (errors above and in "
              f"{args.out}/summary.json)", file=sys.stderr)
        return 1
    return 0


def _number(value, digits: int = 1, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{scale * value:.{digits}f}"


def _answer(answer: dict | None) -> str:
    if not answer or answer.get("found") is None:
        return "-" if not answer or answer.get("score") is None else f"? {_number(answer['score'], 2)}"
    return f"{'yes' if answer['found'] else 'no'} {_number(answer.get('score'), 2)}"


def print_batch_table(records: list[dict], queries: list[str], with_metrics: bool) -> None:
    """Per source: status, frames (train + held out), training time, each query's found / score and, with
    metrics, the mean AUPRC / FPR95 / AUROC (percent); a failed source shows its error."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title="batch")
    columns = ["source", "status", "frames", "train s"] + [f"{q}: found score" for q in queries]
    if with_metrics:
        columns += ["AUPRC %", "FPR95 %", "AUROC %"]
    for col in columns:
        table.add_column(col, justify="left" if col in ("source", "status") else "right", overflow="fold")
    errors = []
    for record in records:
        frames = record.get("frames") or {}
        train, held = frames.get("train"), frames.get("held_out")
        row = [record["name"], record["status"], "-" if train is None else f"{train}+{held}",
               _number(record.get("train_seconds"))]
        row += [_answer((record.get("queries") or {}).get(q)) for q in queries]
        if with_metrics:
            mean = (record.get("metrics") or {}).get("mean") or {}
            row += [_number(mean.get(k), scale=100.0) for k in ("auprc", "fpr95", "auroc")]
        table.add_row(*row)
        if record.get("error"):
            errors.append(f"{record['name']}: {record['error']}" + (f" (log: {record['log']})" if record.get("log")
                                                                     else ""))
    console = Console(width=max(110, 24 * len(columns)))
    console.print(table)
    for line in errors:
        console.print(line, markup=False, highlight=False)
