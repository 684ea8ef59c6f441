"""Golden runs: short fixed-seed runs of four methods on Pendulum-v1 must reproduce, bit for bit,
the eval.csv and the deterministic columns of train.csv recorded in tests/golden/. They guard
refactors that promise to change no behaviour.

XLA's CPU arithmetic depends on its thread count, the library versions and the CPU it compiles
for (its instruction sets), so each run is pinned to one core, the files are kept per CPU in
tests/golden/<cpu>/, and they are compared only under the versions they were recorded with (the
test is skipped, saying why, elsewhere); the runs use XLA's default flags (XLA_FLAGS is dropped
for them). The test is behind the `slow` marker: run it before and after a
refactor with

    python -m pytest tests/test_golden.py -m slow -n 0

and record the files for this CPU from the code before a change, or anew after a change that is
meant to alter results, with:

    RLBR_RECORD_GOLDEN=1 python -m pytest tests/test_golden.py -m slow -n 0
"""

from __future__ import annotations

import csv
import hashlib
import importlib.metadata
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

def _cpu() -> tuple[str, str]:
    """(a short id of this CPU, its model name): a hash of the model name and its flags."""
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    fields = dict(line.split(":", 1) for line in info.splitlines() if ":" in line)
    model = fields.get("model name\t", fields.get("model name", "unknown")).strip()
    flags = " ".join(sorted(fields.get("flags\t\t", fields.get("flags", "")).split()))
    return hashlib.sha1(f"{model}|{flags}".encode()).hexdigest()[:12], model


CPU, CPU_MODEL = _cpu()
GOLDEN = Path(__file__).parent / "golden" / CPU
VERSIONS = ("jax", "jaxlib", "numpy", "flax", "optax", "mujoco", "gymnasium")
TIMING = {"wall_s", "steps_per_s"}
"""train.csv columns that measure the machine, not the run."""
METHODS = {
    "uniform": [],
    "rrd": [],
    "rbt": ["--rbt.pretrain-steps", "50", "--rbt.train-every", "500", "--rbt.train-steps", "10"],
    "hc": [],
}
COMMON = ["--env", "Pendulum-v1", "--bags", "fixed:50", "--seed", "0", "--steps", "1500",
          "--start-steps", "500", "--eval-every", "500", "--eval-episodes", "2",
          "--log-every", "250", "--sac.hidden-dims", "64", "64", "--no-progress"]
RECORD = os.environ.get("RLBR_RECORD_GOLDEN") == "1"


def _versions() -> dict[str, str]:
    return {name: importlib.metadata.version(name) for name in VERSIONS}


def _deterministic_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def _run(method: str, out: Path) -> Path:
    core = min(os.sched_getaffinity(0))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # XLA's defaults
    subprocess.run(["taskset", "-c", str(core), sys.executable, "-m", "rlbr", "train",
                    "--method", method, *METHODS[method], *COMMON, "--out", str(out)],
                   check=True, capture_output=True, text=True, env=env)
    return out / "Pendulum-v1" / "fixed_50" / method / "seed0"


@pytest.mark.parametrize("method", list(METHODS))
def test_golden_run(method, tmp_path):
    recorded = GOLDEN / "versions.json"
    if not RECORD:
        if not recorded.exists():
            pytest.skip(f"no golden files for this CPU ({CPU_MODEL}, id {CPU}); record them "
                        "from the code before a change with RLBR_RECORD_GOLDEN=1")
        want = json.loads(recorded.read_text())
        differ = {k: f"{want.get(k)} recorded, {v} here" for k, v in _versions().items()
                  if want.get(k) != v}
        if differ:
            pytest.skip(f"golden files recorded under other versions: {differ}")
    run = _run(method, tmp_path)
    if RECORD:
        GOLDEN.mkdir(parents=True, exist_ok=True)
        (GOLDEN / "cpu.txt").write_text(CPU_MODEL + "\n")
        (GOLDEN / f"{method}.eval.csv").write_bytes((run / "eval.csv").read_bytes())
        (GOLDEN / f"{method}.train.json").write_text(
            json.dumps(_deterministic_rows(run / "train.csv"), indent=0) + "\n")
        recorded.write_text(json.dumps(_versions(), indent=2) + "\n")
        return
    assert (run / "eval.csv").read_bytes() == (GOLDEN / f"{method}.eval.csv").read_bytes()
    assert _deterministic_rows(run / "train.csv") == json.loads(
        (GOLDEN / f"{method}.train.json").read_text())
