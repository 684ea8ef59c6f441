"""The run directory: where a run's spec, logs, checkpoint and summary live, and how they are written.

<out>/<env>/<bags>/<method>/seed<k>/{spec.json, eval.csv, train.csv, tb/, checkpoint/, summary.json}

The CSV logs are the record; TensorBoard's events (and W&B's history, with --wandb) are a view of
them, rebuilt from the CSV rows whenever a session of the run starts. A resumed run cuts the CSV
files back to the checkpoint it restores, so every log holds each row once.
"""

from __future__ import annotations

import csv
import fcntl
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from rlbr.errors import RlbrError
from rlbr.fileio import write_atomic
from rlbr.train.config import recorded

PACKAGES = ("rlbr", "jax", "jaxlib", "flax", "optax", "numpy", "gymnasium", "mujoco", "dm_control")


def run_path(out: str, env: str, bags: str, method: str, seed: int) -> Path:
    """The run directory of one (env, bags, method, seed): ':' and '/' in a name are written '_'
    (dmc:cheetah-run is dmc_cheetah-run, fixed:25 is fixed_25)."""
    return Path(out) / path_name(env) / path_name(bags) / path_name(method) / f"seed{seed}"


def path_name(name: str) -> str:
    """A name as a run directory's path writes it."""
    return name.replace(":", "_").replace("/", "_")


RESTARTED = ("eval.csv", "train.csv", "tb", "checkpoint", "summary.json", "redistribution.npz",
             "wandb")
"""What a run that starts over loses: everything but its spec.json and stdout.log."""

LOCK = ".lock"
"""The file whose lock a process holds while it trains the run (rlbr train, a sweep's child)."""
IN_USE_EXIT = 75
"""The exit code of a sweep's child that found its run directory in use (EX_TEMPFAIL)."""


class RunInUse(RlbrError):
    """Another process holds the run directory's lock."""


def hold(directory: Path, wait_s: float = 1.0):
    """Take the run directory's lock (created with the directory if need be) for as long as the
    returned file stays open: a second process that trains the same run, whose logs and
    checkpoint would interleave with this one's, is refused. The lock is the kernel's (flock),
    so it ends with the process, even one killed with -9; over NFS Linux maps it to a POSIX lock.
    It is retried for `wait_s`, past any in_use probe (which holds it for a moment only)."""
    directory.mkdir(parents=True, exist_ok=True)
    handle = open(directory / LOCK, "a")  # noqa: SIM115 (open while the run trains)
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return handle
        except OSError as e:
            if not isinstance(e, BlockingIOError):  # a file system without locks: run unlocked
                print(f"rlbr: warning: {directory} cannot be locked ({e.strerror}); a second "
                      "process on this run would not be refused", file=sys.stderr, flush=True)
                return handle
            if time.monotonic() >= deadline:
                handle.close()
                raise RunInUse(f"run directory {directory} is in use by another process (an "
                               "rlbr train or sweep of the same run); let it end, or stop it "
                               "first") from None
            time.sleep(0.05)


def in_use(directory: Path) -> bool:
    """Whether another process holds the run directory's lock (tried once and let go at once;
    never where the file system has no locks)."""
    if not (directory / LOCK).exists():
        return False
    with open(directory / LOCK, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        except OSError:
            return False
    return False


def start_over(directory: Path, names=RESTARTED) -> None:
    """Remove a run's logs and partial state so that it starts from step 0 with fresh logs."""
    for name in names:
        path = directory / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def write_json(path: Path, obj) -> None:
    write_atomic(path, (json.dumps(obj, indent=2, default=str) + "\n").encode())


def git_sha() -> str:
    """The commit of the rlbr source tree, with '-dirty' when it has uncommitted changes."""
    root = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "rlbr"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def versions() -> dict[str, str]:
    found = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "absent"
    return found


def device() -> str:
    """The device JAX runs on, with how to get a GPU where it found none."""
    import jax

    found = jax.devices()[0]
    if found.platform == "cpu":
        return f"{found} (no GPU found; on an NVIDIA GPU: pip install 'rlbr[cuda]')"
    return f"{found} ({getattr(found, 'device_kind', found.platform)})"


def spec_record(config) -> dict:
    import jax

    return {
        "config": recorded(config),
        "versions": versions(),
        "git_sha": git_sha(),
        "device": str(jax.devices()[0]),
        "command": sys.argv,
    }


class CsvLog:
    """An append-only CSV file with a fixed header; its byte size is the resume point."""

    def __init__(self, path: Path, columns: list[str]):
        self.path, self.columns = path, columns
        if not path.exists():
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(columns)

    def append(self, row: dict) -> dict[str, str]:
        """Write a row; returns it as written (as `read_csv` reads it back)."""
        cells = [_fmt(row.get(c, "")) for c in self.columns]
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow(cells)
        return dict(zip(self.columns, cells))

    def size(self) -> int:
        return self.path.stat().st_size

    def truncate(self, size: int) -> None:
        """Drop the rows written after a checkpoint, which the resumed run writes again."""
        with open(self.path, "r+b") as f:
            f.truncate(size)


def _fmt(value) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def scalars(kind: str, row: dict[str, str]) -> dict[str, float]:
    """The TensorBoard and W&B scalars of one row of eval.csv (kind "eval") or train.csv. An
    undefined value (nan, e.g. recovery_pearson while the true step reward is constant, as in a
    sparse task before its first success) stays in the CSV only."""
    if kind == "eval":
        return {"eval/return": float(row["return_mean"])}
    values = {f"train/{k}": float(v) for k, v in row.items() if k not in ("env_step", "wall_s") and v}
    return {k: v for k, v in values.items() if not math.isnan(v)}


class ScalarLog:
    """TensorBoard events under tb/ (and a W&B run, with --wandb) of the CSV logs' rows: on
    opening, the events are rebuilt from the rows the CSV files hold, then `write` adds each new
    row as it is logged. So after a resume the events hold what the CSV files hold, no more."""

    def __init__(self, directory: Path, config, logs: dict[str, CsvLog]):
        from tensorboardX import SummaryWriter

        shutil.rmtree(directory / "tb", ignore_errors=True)
        self.tb = SummaryWriter(str(directory / "tb"))
        self.wandb = _wandb_run(directory, config) if config.wandb else None
        rows = [(int(row["env_step"]), order, kind, row)
                for order, (kind, log) in enumerate(logs.items()) for row in read_csv(log.path)]
        for _, _, kind, row in sorted(rows, key=lambda r: r[:2]):  # as the loop logs them
            self.write(kind, row)

    def write(self, kind: str, row: dict[str, str]) -> None:
        step, values = int(row["env_step"]), scalars(kind, row)
        for tag, value in values.items():
            self.tb.add_scalar(tag, value, step)
        if self.wandb is not None:
            self.wandb.log(values, step=step)

    def close(self) -> None:
        self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def _wandb_run(directory: Path, config):
    """A W&B run for this session of the run: every session is one W&B run of the group named by
    the run directory, holding the run's whole history up to where the session stops."""
    try:
        import wandb
    except ImportError:
        from rlbr.errors import RlbrError

        raise RlbrError("--wandb needs the wandb package: pip install 'rlbr[wandb]'") from None
    name = "/".join(directory.parts[-4:])
    return wandb.init(project=os.environ.get("WANDB_PROJECT", "rlbr"), group=name, name=name,
                      dir=str(directory), config=recorded(config), reinit="create_new")
