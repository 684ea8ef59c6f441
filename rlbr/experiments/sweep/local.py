"""The local executor: a sweep's runs as child processes (`python -m rlbr.experiments.sweep`), at
most `max_parallel` at a time, each pinned to its share of the cores, with a progress line."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import typing
from collections import deque
from pathlib import Path

from rlbr.errors import RlbrError
from rlbr.experiments.sweep.grid import Run
from rlbr.experiments.sweep.state import last_step, prepare, read_json, run_status, tail
from rlbr.train.rundir import IN_USE_EXIT, write_json

INTERRUPTED = {128 + signal.SIGINT, 128 + signal.SIGTERM, -signal.SIGINT, -signal.SIGTERM}
"""Exit codes of a run that stopped on a signal after writing its checkpoint."""
CACHE = ".jax-cache"
"""The sweep's XLA compilation cache, under --out."""


@dataclasses.dataclass
class Outcome:
    run: Run
    status: str
    """done, failed, partial, or running (left to another process that trains it)."""
    exit_code: int
    process_s: float
    """Wall time of the run's process, start-up included."""
    fresh: bool
    """The run started from nothing (its summary's wall_s is then this session's)."""


@dataclasses.dataclass
class _Child:
    run: Run
    proc: subprocess.Popen
    log: typing.IO
    cpus: list[int] | None
    started: float
    fresh: bool


@contextlib.contextmanager
def _usr2_blocked():
    """Children start with SIGUSR2 blocked: SLURM signals every process of a job step, and
    SIGUSR2 (submitit's requeue signal) would kill a run before it could checkpoint. The job
    stops its runs itself, with SIGTERM."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR2})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _run_env(threads: int, cache: Path | None) -> dict[str, str]:
    """The environment of one run: thread pools sized to its share of the cores, no GPU memory
    preallocation (so that runs can share a device), and a persistent XLA compilation cache
    shared by the sweep's runs: a run whose shapes an earlier run compiled starts in a second or
    two instead of ten (a user's own JAX_COMPILATION_CACHE_DIR wins)."""
    env = dict(os.environ)
    if cache is not None:
        env.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache))
        env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        env.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    if threads == 1:
        flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return env


class LocalPool:
    """Runs as child processes, at most `max_parallel` at a time. When they fit, each child is
    pinned to its own share of this process's cores; its output goes to <run dir>/stdout.log."""

    def __init__(self, runs: list[Run], max_parallel: int, cache: Path | None = None,
                 label: str = "sweep", live: bool | None = None, done_before: int = 0):
        if max_parallel < 1:
            raise RlbrError(f"--max-parallel must be >= 1, got {max_parallel}")
        self.pending = deque(runs)
        self.max_parallel = max_parallel
        cores = sorted(os.sched_getaffinity(0))
        per_run = len(cores) // max_parallel
        self.slots: list[list[int] | None] = (
            [cores[i * per_run:(i + 1) * per_run] for i in range(max_parallel)] if per_run
            else [None] * max_parallel)
        self.threads = max(per_run, 1)
        self.cache = cache
        self.running: dict[int, _Child] = {}
        self.outcomes: list[Outcome] = []
        self.stop_signal: int | None = None
        self.label, self.done_before = label, done_before
        self.live = sys.stderr.isatty() if live is None else live
        self.total_steps = sum(r.config.steps for r in runs)
        self.steps_before = {r.id: last_step(r) for r in runs}
        self.started = time.perf_counter()
        self.last_line = 0.0

    # --- control ----------------------------------------------------------------------------
    def run(self) -> list[Outcome]:
        while self.pending or self.running:
            free = [i for i in range(self.max_parallel) if i not in self.running]
            while free and self.pending and self.stop_signal is None:
                self._start(self.pending.popleft(), free.pop(0))
            self._reap()
            if self.stop_signal is not None and not self.running:
                break
            self._show()
            time.sleep(0.2)
        self._show(force=True)
        if self.live:
            print(file=sys.stderr)
        return self.outcomes

    def stop(self, signum: int) -> None:
        """Ask every running run to checkpoint and stop; start no new ones."""
        self.stop_signal = signum
        for child in self.running.values():
            child.proc.send_signal(signal.SIGTERM)

    def wait(self) -> None:
        for child in list(self.running.values()):
            child.proc.wait()
        self._reap()

    # --- children ---------------------------------------------------------------------------
    def _start(self, run: Run, slot: int) -> None:
        status = run_status(run)
        if status == "running":  # taken since the sweep began: left to the process that has it
            self.outcomes.append(Outcome(run, "running", IN_USE_EXIT, 0.0, False))
            self._event(self.outcomes[-1])
            return
        fresh = status == "new"
        prepare(run)
        run.dir.mkdir(parents=True, exist_ok=True)
        cpus = self.slots[slot]
        log = open(run.dir / "stdout.log", "a")  # noqa: SIM115 (closed when the run ends)
        log.write(f"=== rlbr sweep {time.strftime('%Y-%m-%d %H:%M:%S')}: {run.name} [{run.id}]"
                  f"{' on cpus ' + ','.join(map(str, cpus)) if cpus else ''}\n")
        log.flush()
        command = [sys.executable, "-m", "rlbr.experiments.sweep",
                   *(["--cpus", ",".join(map(str, cpus))] if cpus else []),
                   json.dumps(dataclasses.asdict(run.config))]
        with _usr2_blocked():
            proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, env=_run_env(self.threads, self.cache),
                                    start_new_session=True)
        self.running[slot] = _Child(run, proc, log, cpus, time.perf_counter(), fresh)

    def _reap(self) -> None:
        for slot, child in list(self.running.items()):
            code = child.proc.poll()
            if code is None:
                continue
            del self.running[slot]
            child.log.close()
            self.outcomes.append(self._outcome(child, code))
            self._event(self.outcomes[-1])

    def _outcome(self, child: _Child, code: int) -> Outcome:
        run = child.run
        summary = read_json(run.dir / "summary.json") or {}
        if code == 0 and summary.get("status") == "finished":
            status = "done"
        elif code in INTERRUPTED:
            status = "partial"
        elif code == IN_USE_EXIT:  # another process took the run as this one started
            status = "running"
        else:
            status = "failed"
            if summary.get("status") != "failed":  # a crash, not an error the loop reported
                why = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
                lines = tail(run.dir / "stdout.log", 1)
                write_json(run.dir / "summary.json", {
                    "status": "failed", "error": f"{why}: {lines[-1] if lines else 'no output'}",
                    "exit_code": code, "env_step": last_step(run)})
        return Outcome(run, status, code, time.perf_counter() - child.started, child.fresh)

    # --- what the user sees ---------------------------------------------------------------
    def _event(self, outcome: Outcome) -> None:
        if outcome.status == "failed":
            text = f"failed  {outcome.run.name} (exit {outcome.exit_code}); log {outcome.run.dir}/stdout.log"
        elif outcome.status == "running":
            text = f"skipped {outcome.run.name}: another process trains it"
        elif outcome.status == "partial":
            text = f"stopped {outcome.run.name} at step {last_step(outcome.run)} (checkpointed)"
        else:
            summary = read_json(outcome.run.dir / "summary.json") or {}
            text = (f"done    {outcome.run.name}: final return {summary.get('final_return', float('nan')):.2f}"
                    f" in {outcome.process_s:.0f} s")
        print(("\r\x1b[K" if self.live else "") + text, file=sys.stderr, flush=True)
        self._show(force=self.live)

    def _show(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last_line < (1.0 if self.live else 30.0):
            return
        self.last_line = now
        counts = {s: sum(o.status == s for o in self.outcomes) for s in ("done", "failed", "partial")}
        progress = {o.run.id: o.run.config.steps if o.status == "done" else last_step(o.run)
                    for o in self.outcomes}
        progress.update({c.run.id: last_step(c.run) for c in self.running.values()})
        steps = sum(progress.get(r, before) for r, before in self.steps_before.items())
        elapsed = now - self.started
        rate = (steps - sum(self.steps_before.values())) / max(elapsed, 1e-9)
        eta = f", ETA {_duration((self.total_steps - steps) / rate)}" if rate > 0 else ""
        stopped = f", {counts['partial']} stopped" if counts["partial"] else ""
        line = (f"[{self.label}] {counts['done'] + self.done_before} done, {len(self.running)} "
                f"running, {counts['failed']} failed, {len(self.pending)} pending{stopped} | "
                f"{steps / max(self.total_steps, 1):.0%} of steps, {_duration(elapsed)}{eta}")
        print(("\r\x1b[K" + line) if self.live else line, end="" if self.live else "\n",
              file=sys.stderr, flush=True)


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
