"""The SLURM executor: a sweep's runs as one job array (through submitit), several runs side by side
in a job if asked, jobs that requeue themselves when preempted or out of time, and a progress
line read from the run directories while SLURM holds the jobs."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import time
from pathlib import Path

from rlbr.experiments.sweep.grid import Run, SlurmOptions, Sweep
from rlbr.experiments.sweep.local import CACHE, LocalPool
from rlbr.experiments.sweep.state import run_status
from rlbr.train.config import TrainConfig, from_dict

SIGNAL_GRACE_S = 150
"""How long a SLURM job whose runs were stopped from outside waits for submitit's requeue signal
(SIGUSR2 follows a preemption's SIGTERM, and the time-limit signal comes 90 s early)."""


class SlurmJob:
    """One SLURM job: its runs side by side, sharing the job's CPUs and GPUs. When the job is
    preempted or about to run out of time, submitit calls `checkpoint`: the runs checkpoint and
    stop, and the job is requeued as a copy of itself, whose runs resume."""

    def __init__(self, runs: list[tuple[dict, str]], cache: str):
        self.runs, self.cache = runs, cache
        self._pool: LocalPool | None = None

    def __call__(self) -> dict[str, str]:
        runs = [Run(from_dict(TrainConfig, config), variant) for config, variant in self.runs]
        todo = [r for r in runs if run_status(r) in ("new", "partial")]
        self._pool = LocalPool(todo, max(len(todo), 1), Path(self.cache), live=False)
        outcomes = self._pool.run()
        if any(o.status == "partial" for o in outcomes):
            time.sleep(SIGNAL_GRACE_S)  # stopped from outside: let submitit's signal requeue us
        return {o.run.name: o.status for o in outcomes}

    def checkpoint(self, *args, **kwargs):
        import submitit

        if self._pool is not None:
            self._pool.stop(signal.SIGTERM)
            self._pool.wait()
        return submitit.helpers.DelayedSubmission(SlurmJob(self.runs, self.cache))


def submit_slurm(sweep: Sweep, runs: list[Run], options: SlurmOptions) -> list:
    """One job array: `runs_per_job` runs per job. Returns the submitit jobs."""
    import submitit

    executor = submitit.SlurmExecutor(folder=str(sweep.out / ".submitit" / "%j"))
    params = {"job_name": f"rlbr-{sweep.name}", "time": options.time,
              "cpus_per_task": options.cpus, "array_parallelism": options.array_parallelism,
              "partition": options.partition, "account": options.account, "qos": options.qos,
              "mem": options.mem, "gpus_per_node": options.gpus or None}
    executor.update_parameters(**{k: v for k, v in params.items() if v is not None})
    size = options.runs_per_job
    with executor.batch():
        jobs = [executor.submit(SlurmJob([(_absolute(r.config), r.variant) for r in runs[i:i + size]],
                                         str((sweep.out / CACHE).resolve())))
                for i in range(0, len(runs), size)]
    return jobs


def _absolute(config: TrainConfig) -> dict:
    """A config for a job, which need not start in this directory."""
    return dataclasses.asdict(dataclasses.replace(config, out=str(Path(config.out).resolve())))


def _queued(job_ids: set[str]) -> bool:
    """Whether SLURM still lists any of these jobs (pending, running, requeued)."""
    result = subprocess.run(["squeue", "-h", "-o", "%i", "-j", ",".join(sorted(job_ids))],
                            capture_output=True, text=True, check=False)
    return bool(result.stdout.strip())


def watch_slurm(sweep: Sweep, runs: list[Run], jobs: list, poll_s: float = 5.0) -> None:
    """Show progress from the run directories until SLURM has no job of this sweep left."""
    ids = {job.job_id.split("_")[0] for job in jobs}
    print(f"submitted {len(jobs)} job(s) as {', '.join(sorted(ids))}; logs in "
          f"{sweep.out / '.submitit'}", file=sys.stderr, flush=True)
    gone = 0
    while gone < 2:  # twice in a row: a requeued job can be briefly unlisted
        time.sleep(poll_s)
        gone = gone + 1 if not _queued(ids) else 0
        counts: dict[str, int] = {}
        for run in runs:
            status = run_status(run)
            counts[status] = counts.get(status, 0) + 1
        print(f"[{sweep.name}] " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())),
              file=sys.stderr, flush=True)
