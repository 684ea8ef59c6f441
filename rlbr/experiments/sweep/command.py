"""The command line of `rlbr sweep`: load and check the spec, list or run what is missing on the
chosen executor, and report where the sweep stands."""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import time
import typing

import tyro

from rlbr.errors import RlbrError
from rlbr.experiments.sweep.grid import Sweep
from rlbr.experiments.sweep.local import CACHE, LocalPool, Outcome
from rlbr.experiments.sweep.slurm import submit_slurm, watch_slurm
from rlbr.experiments.sweep.spec import load_sweep
from rlbr.experiments.sweep.state import (differences, prepare, read_json, run_status, tail,
                                         write_manifest)


@dataclasses.dataclass
class SweepArgs:
    """Run a grid of training runs from a YAML spec; rerunning it continues where it stopped."""

    spec: typing.Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SPEC.yaml")]
    """The sweep spec (see experiments/*.yaml)."""
    out: str | None = None
    """Root of the run directories (default: runs/<spec name>)."""
    executor: typing.Literal["local", "slurm"] = "local"
    max_parallel: int | None = None
    """local: runs at a time (default: one per CPU core of this process)."""
    dry_run: bool = False
    """List every run and its status (done, partial, failed, new, ...) and run nothing."""
    scale: float | None = None
    """Shrink the budget and the step cadences by this factor (e.g. 0.01 for a CPU)."""
    steps: int | None = None
    """Scale so that each run has this many steps."""
    retry_failed: bool = False
    """Rerun failed runs (from their last checkpoint)."""
    partition: str | None = None
    """slurm: overrides the spec's slurm block, like the options below."""
    time: int | None = None
    """slurm: minutes per job."""
    cpus: int | None = None
    """slurm: CPUs per job."""
    gpus: int | None = None
    """slurm: GPUs per job."""
    mem: str | None = None
    """slurm: memory per job, e.g. 16G."""
    runs_per_job: int | None = None
    """slurm: runs side by side in one job."""


def cmd_sweep(argv: list[str]) -> int:
    args = tyro.cli(SweepArgs, args=argv, prog="rlbr sweep")
    sweep = load_sweep(args.spec, args.out, args.scale, args.steps)
    statuses = {r.id: run_status(r) for r in sweep.runs}
    if args.dry_run:
        print(f"sweep {sweep.name} ({sweep.spec}): {len(sweep.runs)} runs under {sweep.out}")
        for run in sweep.runs:
            print(f"  {statuses[run.id]:<8} {run.id}  {run.name}")
        print(_counts(statuses.values()))
        return 0
    conflicts = [r for r in sweep.runs if statuses[r.id] == "conflict"]
    if conflicts:
        spec = read_json(conflicts[0].dir / "spec.json") or {}
        raise RlbrError(f"{len(conflicts)} run director{'ies hold runs' if len(conflicts) > 1 else 'y holds a run'}"
                        f" of another config, e.g. {conflicts[0].dir} "
                        f"({'; '.join(differences(conflicts[0], spec.get('config', {}))[:3])}); "
                        "give another --out")
    wanted = {"new", "partial"} | ({"failed"} if args.retry_failed else set())
    # seed by seed: a sweep stopped part-way holds every cell of its grid at fewer seeds
    todo = sorted((r for r in sweep.runs if statuses[r.id] in wanted), key=lambda r: r.config.seed)
    for run in todo:
        if statuses[run.id] == "failed":
            prepare(run)
    write_manifest(sweep)
    print(f"sweep {sweep.name}: {len(sweep.runs)} runs under {sweep.out}: {_counts(statuses.values())}; "
          f"running {len(todo)}", file=sys.stderr, flush=True)
    started = time.perf_counter()
    interrupted = None
    outcomes: list[Outcome] = []
    if args.executor == "local" and todo:
        pool = LocalPool(todo, args.max_parallel or len(os.sched_getaffinity(0)),
                         sweep.out / CACHE, sweep.name,
                         done_before=sum(s == "done" for s in statuses.values()))
        handlers = {s: signal.signal(s, lambda signum, _: pool.stop(signum))
                    for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            outcomes = pool.run()
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
        interrupted = pool.stop_signal
    elif todo:
        options = sweep.slurm
        for name in ("partition", "time", "cpus", "gpus", "mem", "runs_per_job"):
            if getattr(args, name) is not None:
                options = dataclasses.replace(options, **{name: getattr(args, name)})
        jobs = submit_slurm(sweep, todo, options)
        try:
            watch_slurm(sweep, todo, jobs)
        except KeyboardInterrupt:
            print(f"\nstopped watching; the jobs go on (squeue -n rlbr-{sweep.name}); rerun "
                  "this command to see where they are", file=sys.stderr)
            return 128 + signal.SIGINT
    return _finish(sweep, outcomes, time.perf_counter() - started, interrupted)


def _counts(statuses) -> str:
    counts: dict[str, int] = {}
    for status in statuses:
        counts[status] = counts.get(status, 0) + 1
    order = ("done", "running", "partial", "failed", "new", "conflict")
    return ", ".join(f"{counts[s]} {s}" for s in order if s in counts)


def _finish(sweep: Sweep, outcomes: list[Outcome], wall_s: float, interrupted: int | None) -> int:
    """Print where the sweep stands, with the last lines of every failure, and its timing."""
    statuses = {r.id: run_status(r) for r in sweep.runs}
    print(f"sweep {sweep.name}: {_counts(statuses.values())}", file=sys.stderr)
    for run in sweep.runs:
        if statuses[run.id] == "failed":
            summary = read_json(run.dir / "summary.json") or {}
            print(f"  failed {run.name} [{run.id}]: {summary.get('error', '?')}\n"
                  f"    log {run.dir / 'stdout.log'}:", file=sys.stderr)
            for line in tail(run.dir / "stdout.log"):
                print(f"    | {line}", file=sys.stderr)
    if statuses and "failed" in statuses.values():
        print("  (failed runs are kept as they are; rerun with --retry-failed to retry them)",
              file=sys.stderr)
    done = [o for o in outcomes if o.status == "done"]
    if done:
        run_wall = sum((read_json(o.run.dir / "summary.json") or {}).get("wall_s", 0.0) for o in done)
        fresh = [o for o in done if o.fresh]
        startup = (sum(o.process_s - (read_json(o.run.dir / "summary.json") or {}).get("wall_s", 0.0)
                       for o in fresh) / len(fresh)) if fresh else float("nan")
        print(f"  timing: {len(done)} runs in {wall_s:.1f} s of sweep wall time; their own wall "
              f"times (summary.json) sum to {run_wall:.1f} s, their processes to "
              f"{sum(o.process_s for o in done):.1f} s; start-up {startup:.1f} s per new run",
              file=sys.stderr)
    if interrupted is not None:
        print("  interrupted: rerun the same command to resume", file=sys.stderr)
        return 128 + interrupted
    unfinished = [s for s in statuses.values() if s != "done"]
    return 1 if unfinished else 0
