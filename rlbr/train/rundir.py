"""The run directory: where a run's spec, logs, checkpoint and summary live, and how they are written.

<out>/<env>/<bags>/<method>/seed<k>/{spec.json, eval.csv, train.csv, tb/, checkpoint/, summary.json}
"""

from __future__ import annotations

import csv
import dataclasses
import json
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from rlbr.fileio import write_atomic

PACKAGES = ("rlbr", "jax", "jaxlib", "flax", "optax", "numpy", "gymnasium", "mujoco", "dm_control")


def run_path(out: str, env: str, bags: str, method: str, seed: int) -> Path:
    """The run directory of one (env, bags, method, seed); ':' is kept out of path names."""
    clean = lambda s: s.replace(":", "_").replace("/", "_")  # noqa: E731
    return Path(out) / clean(env) / clean(bags) / method / f"seed{seed}"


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


def spec_record(config) -> dict:
    import jax

    return {
        "config": dataclasses.asdict(config),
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

    def append(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(c, "")) for c in self.columns])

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
