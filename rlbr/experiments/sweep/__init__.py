"""`rlbr sweep SPEC.yaml`: a grid of training runs, checked whole before any of it runs, then run
idempotently on this machine (`local`) or on a SLURM cluster (`slurm`, through submitit).

Every run is `<out>/[<variant>/]<env>/<bags>/<method>/seed<k>/`, with a stable id: a hash of its
resolved config (out and display flags aside). Rerunning a sweep skips finished runs, resumes
interrupted ones from their checkpoints (a run that died before its first checkpoint restarts
from scratch), and leaves failed ones alone unless `--retry-failed` (they resume from their last
checkpoint: the loop is deterministic, so only a fix or a transient fault changes the outcome).
A run directory that holds a different config refuses the whole sweep.

`--dry-run` lists every run with its status and runs nothing.

The jobs, one module each: the spec and its checks (spec.py), the runs of the grid, their ids and
the `--scale` of a spec (grid.py), each run's state on disk and the sweep's manifest (state.py),
the local executor (local.py), the SLURM executor (slurm.py) and the command (command.py). Each
run's own process is `python -m rlbr.experiments.sweep` (__main__.py).
"""

from rlbr.experiments.sweep.command import SweepArgs, cmd_sweep
from rlbr.experiments.sweep.grid import Run, SlurmOptions, Sweep, identity, scaled
from rlbr.experiments.sweep.local import LocalPool, Outcome
from rlbr.experiments.sweep.slurm import SlurmJob, submit_slurm, watch_slurm
from rlbr.experiments.sweep.spec import load_sweep
from rlbr.experiments.sweep.state import run_status, write_manifest

__all__ = ["LocalPool", "Outcome", "Run", "SlurmJob", "SlurmOptions", "Sweep", "SweepArgs",
           "cmd_sweep", "identity", "load_sweep", "run_status", "scaled", "submit_slurm",
           "watch_slurm", "write_manifest"]
