"""The runs of a sweep: each run's config, directory and stable id, the sweep they make up, its
SLURM resources, and the scaling of a spec's budget for a CPU.

A run lives at `<out>/[<variant>/]<env>/<bags>/<method>/seed<k>/`; its id is a hash of its
resolved config (out and display flags aside), the same wherever the sweep is written.

`--scale F` (or `--steps N`, i.e. F = N / steps) shrinks a spec for a CPU: steps, start_steps,
checkpoint_every and log_every are multiplied by F; eval_every too, but never below steps / 20,
so that a scaled run spends its time training rather than evaluating. update_every and the
methods' own cadences are not scaled: they shape the algorithm (e.g. the paper's 1000-update
bursts), not the budget.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from rlbr.train.config import NOT_RESULTS, TrainConfig, recorded
from rlbr.train.rundir import run_path

SCALED = ("steps", "start_steps", "checkpoint_every", "log_every", "eval_every")
MAX_SCALED_EVALS = 20


def identity(config: TrainConfig) -> dict:
    """What makes a run this run: its resolved config as spec.json records it (config.recorded:
    no other method's section) without the fields that change only where and how it is shown
    and saved (config.NOT_RESULTS, e.g. its checkpoint cadence), as JSON."""
    data = json.loads(json.dumps(recorded(config)))
    return {k: v for k, v in data.items() if k not in NOT_RESULTS}


@dataclasses.dataclass(frozen=True)
class SlurmOptions:
    """Resources of one SLURM job. From the spec's `slurm:` block, with the command line on top."""

    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    time: int = 60
    """Minutes per job; a job that runs out of time requeues itself and its runs resume."""
    cpus: int = 1
    """CPUs per job, shared by its runs (each pinned to its share)."""
    gpus: int = 0
    """GPUs per job, shared by its runs (JAX preallocation is off)."""
    mem: str | None = None
    """Memory per job in sbatch's form, e.g. 16G."""
    runs_per_job: int = 1
    """Runs side by side in one job, e.g. several small runs on one GPU."""
    array_parallelism: int = 256
    """Jobs of the array that may run at once."""


@dataclasses.dataclass(frozen=True)
class Run:
    config: TrainConfig
    variant: str = ""
    """The `vary` values of this run ("" without `vary`): also the first level under --out."""

    @property
    def dir(self) -> Path:
        c = self.config
        return run_path(c.out, c.env, c.bags, c.method, c.seed)

    @property
    def name(self) -> str:
        """The run's directory under --out, as on disk (dmc:cheetah-run is dmc_cheetah-run)."""
        c = self.config
        return str(run_path(self.variant, c.env, c.bags, c.method, c.seed))

    @property
    def id(self) -> str:
        text = json.dumps(identity(self.config), sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:10]


@dataclasses.dataclass
class Sweep:
    name: str
    spec: Path
    out: Path
    runs: list[Run]
    slurm: SlurmOptions


def scaled(config: TrainConfig, factor: float) -> TrainConfig:
    """The run `factor` times as long, its step cadences alike (see the module docstring)."""
    values = {name: max(round(getattr(config, name) * factor), 1) for name in SCALED
              if getattr(config, name) is not None}  # checkpoint_every None: a tenth of steps
    values["start_steps"] = round(config.start_steps * factor)
    values["eval_every"] = max(values["eval_every"], -(-values["steps"] // MAX_SCALED_EVALS))
    return dataclasses.replace(config, **values)
