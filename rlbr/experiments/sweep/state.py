"""A run's state on disk (done, failed, partial, new or conflict), how far it has got, making its
directory ready to (re)start, and the sweep's manifest of every run of its grid."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from pathlib import Path

from rlbr.experiments.sweep.grid import Run, Sweep, identity
from rlbr.train.config import NOT_RESULTS, flat, saved_fields
from rlbr.train.rundir import RESTARTED, in_use, start_over, write_json


def read_json(path: Path) -> dict | None:
    """A JSON file's data, or None where it is absent or not JSON."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_status(run: Run) -> str:
    """done, failed, partial (started: it resumes or restarts), new, conflict (the directory
    holds a run with another config), or running (another process trains it now)."""
    spec = read_json(run.dir / "spec.json")
    if spec is not None and differences(run, spec.get("config", {})):
        return "conflict"
    if in_use(run.dir):
        return "running"
    summary = read_json(run.dir / "summary.json") or {}
    if summary.get("status") == "finished":
        return "done"
    if summary.get("status") == "failed":
        return "failed"
    if spec is not None or (run.dir / "checkpoint" / "checkpoint.json").exists():
        return "partial"
    return "new"


def differences(run: Run, saved: dict) -> list[str]:
    """Fields where a saved config differs from the run's (fields it does not record are new
    since it was written, and do not count, unless config.saved_fields knows their old value)."""
    ours = flat(identity(run.config))
    theirs = flat({k: v for k, v in saved_fields(saved).items() if k not in NOT_RESULTS})
    return [f"{k}: {ours[k]!r} here, {theirs[k]!r} there"
            for k in ours if k in theirs and ours[k] != theirs[k]]


def prepare(run: Run) -> None:
    """Make a run directory ready to (re)start: a run without a checkpoint starts over (its
    partial logs would otherwise be appended to), and a retried failure loses its failed summary."""
    if not (run.dir / "checkpoint" / "checkpoint.json").exists():
        start_over(run.dir, ("spec.json", *RESTARTED))
    elif (read_json(run.dir / "summary.json") or {}).get("status") == "failed":
        (run.dir / "summary.json").unlink()


def tail(path: Path, lines: int = 5) -> list[str]:
    """The last `lines` non-blank lines of a log (from its last 8 KiB), as a terminal shows them;
    none where it cannot be read."""
    try:
        with open(path, "rb") as f:
            f.seek(max(f.seek(0, os.SEEK_END) - 8192, 0))
            text = f.read().decode(errors="replace")
    except OSError:
        return []
    # tqdm and the live line redraw with \r: keep what a terminal would show
    shown = [part.rsplit("\r", 1)[-1].rstrip() for part in text.splitlines()]
    return [line for line in shown if line.strip()][-lines:]


def last_step(run: Run) -> int:
    """How far a run has got, from the last rows of its logs."""
    step = 0
    for name in ("train.csv", "eval.csv"):
        for line in tail(run.dir / name, 1):
            with contextlib.suppress(ValueError):
                step = max(step, int(line.split(",", 1)[0]))
    return step


def write_manifest(sweep: Sweep) -> Path:
    """<out>/<name>.sweep.json: every run of the grid, so that `rlbr report` can show the runs
    that never started instead of silently leaving them out."""
    path = sweep.out / f"{sweep.name}.sweep.json"
    sweep.out.mkdir(parents=True, exist_ok=True)
    write_json(path, {"name": sweep.name, "spec": str(sweep.spec), "runs": [
        {"id": r.id, "name": r.name, "dir": str(r.dir.relative_to(sweep.out)),
         "variant": r.variant, "config": dataclasses.asdict(r.config)} for r in sweep.runs]})
    return path
