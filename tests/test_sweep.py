"""rlbr sweep: specs refused with line and key, grid expansion and stable ids, reruns that do only
what is missing, failures that do not stop a sweep, and the SLURM executor on a real single-node
cluster (tests/slurm/setup.sh)."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from test_train import _wait_for

from rlbr.cli import main
from rlbr.experiments.sweep import load_sweep, run_status
from rlbr.experiments.sweep.__main__ import main as sweep_child
from rlbr.methods import METHODS
from rlbr.train.config import TrainConfig
from rlbr.train import rundir
from rlbr.train.rundir import IN_USE_EXIT, hold

TESTS = Path(__file__).parent
REPO = TESTS.parent
TINY = """
overrides:
  start_steps: 100
  eval_every: 300
  eval_episodes: 2
  log_every: 100
  checkpoint_every: 100
  buffer_size: 10000
  sac.hidden_dims: [32, 32]
  sac.batch_size: 32
"""


def write(tmp_path: Path, text: str, name: str = "spec.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text.lstrip("\n"))
    return path


def run_dir(out: Path, env: str, bags: str, method: str, seed: int = 0) -> Path:
    return out / env.replace(":", "_") / bags.replace(":", "_") / method / f"seed{seed}"


def attempts(directory: Path) -> int:
    return (directory / "stdout.log").read_text().count("=== rlbr sweep")


@pytest.fixture
def test_envs_importable(monkeypatch):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))


# ------------------------------------------------------------------------------- expansion, ids
GRID = """
name: grid
envs: [Pendulum-v1, MountainCarContinuous-v0]
bags: [fixed:20, traj]
methods: [uniform, sac]
seeds: [0, 1, 2]
steps: 1000
overrides: {eval_every: 500, start_steps: 500, sac: {hidden_dims: [32, 32]}, sac.gamma: 0.98}
vary: {sac.batch_size: [32, 64]}
"""


def test_grid_expands_into_runs_with_stable_ids(tmp_path):
    sweep = load_sweep(write(tmp_path, GRID), tmp_path / "out")
    assert sweep.name == "grid" and len(sweep.runs) == 2 * 2 * 2 * 3 * 2
    first = sweep.runs[0]
    assert isinstance(first.config, TrainConfig)
    assert (first.config.steps, first.config.eval_every, first.config.sac.hidden_dims,
            first.config.sac.gamma, first.config.sac.batch_size) == (1000, 500, (32, 32), 0.98, 32)
    assert first.dir == run_dir(tmp_path / "out" / "sac.batch_size=32", "Pendulum-v1", "fixed:20",
                                "uniform")
    assert first.name == "sac.batch_size=32/Pendulum-v1/fixed_20/uniform/seed0"  # as on disk
    assert {r.config.sac.batch_size for r in sweep.runs} == {32, 64}
    ids = [r.id for r in sweep.runs]
    assert len(set(ids)) == len(ids) and all(len(i) == 10 for i in ids)
    # the same spec gives the same ids, wherever its runs go; any change of config changes them
    assert [r.id for r in load_sweep(write(tmp_path, GRID), tmp_path / "elsewhere").runs] == ids
    changed = load_sweep(write(tmp_path, GRID.replace("sac.gamma: 0.98", "sac.gamma: 0.97")))
    assert not {r.id for r in changed.runs} & set(ids)
    # how often a run checkpoints changes none of its results: no part of its identity
    cadence = GRID.replace("eval_every: 500,", "eval_every: 500, checkpoint_every: 77,")
    assert [r.id for r in load_sweep(write(tmp_path, cadence), tmp_path / "out").runs] == ids
    assert changed.out == Path("runs") / "grid"


def test_scale_shrinks_budget_and_cadences(tmp_path):
    path = write(tmp_path, """
envs: [Pendulum-v1]
bags: [traj]
methods: [sac]
seeds: [0]
steps: 1000000
profile: paper
""")
    full = load_sweep(path).runs[0].config
    assert (full.steps, full.start_steps, full.update_every) == (1_000_000, 10_000, 1000)
    small = load_sweep(path, scale=0.01).runs[0].config
    assert (small.steps, small.start_steps, small.log_every) == (10_000, 100, 10)
    assert small.checkpoint_every is None and small.checkpoint_steps == 1000  # a tenth of steps
    assert small.eval_every == 500  # 5000 * 0.01 = 50 would evaluate 200 times: at most 20
    assert small.update_every == 1000 and small.eval_episodes == full.eval_episodes
    assert load_sweep(path, steps=10_000).runs[0].config == small


CPU_SPECS = ("cpu-example", "reward-norm", "bag-reward", "bag-reward-max", "bag-reward-sum",
             "cpu-table-a", "cpu-table-b", "learning-pendulum", "learning-hopper", "learning-walker")


def test_paper_specs_parse(tmp_path, monkeypatch):
    """Every spec under experiments/ expands to its grid; unregistered methods are set aside."""
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the DMC models' deprecation warnings to ./MUJOCO_LOG.TXT
    expected = {"table-a": 4 * 2 * 6 * 6, "table-b": 2 * 7 * 6, "table-c": 4 * 2 * 6 * 3,
                "fixed-length": 8 * 7 * 7 * 6, "ablation": 4 * 4 * 6, "sensitivity": 3 * 3 * 3,
                "case-study": 1, "sparse-baselines": 2 * 4 * 6, "cpu-example": 2 * 2 * 4 * 2,
                "reward-norm": 4 * 5 * 2, "bag-reward": 4 * 3 * 2, "bag-reward-max": 3 * 3,
                "bag-reward-sum": 5 * 3,
                "cpu-table-a": 4 * 8 * 3, "cpu-table-b": 2 * 8 * 3, "learning-pendulum": 10 * 5, "learning-hopper": 10 * 5,
                "learning-walker": 5 * 5}
    specs = sorted((REPO / "experiments").glob("*.yaml"))
    assert {p.stem for p in specs} == set(expected)
    for path in specs:
        sweep = load_sweep(path, tmp_path)
        assert len(sweep.runs) == expected[path.stem], path
        assert {r.config.method for r in sweep.runs} <= set(METHODS)
        if path.stem not in CPU_SPECS:  # sized for a CPU
            assert {r.config.steps for r in sweep.runs} == {1_000_000}
            assert {r.config.profile for r in sweep.runs} == {"paper"}


# ------------------------------------------------------------------------------------ bad specs
BASE = "envs: [Pendulum-v1]\nbags: [traj]\nmethods: [uniform]\nseeds: [0]\nsteps: 5000\n"


@pytest.mark.parametrize("text, where, problem", [
    (BASE + "seed: [1]\n", "6: seed", "unknown key"),
    (BASE.replace("steps: 5000\n", ""), "1: steps", "missing"),
    (BASE.replace("[Pendulum-v1]", "[Pendulum-v1, NoSuchEnv-v0]"), "1: envs", "unknown environment"),
    (BASE.replace("[Pendulum-v1]", "[CartPole-v1]"), "1: envs", "continuous (Box) actions"),
    (BASE.replace("[traj]", "[traj, fixed:0]"), "2: bags", "bag length must be >= 1"),
    (BASE.replace("[uniform]", "\n  - uniform\n  - rbtt"), "5: methods", "unknown method 'rbtt'"),
    (BASE.replace("seeds: [0]", "seeds: []"), "4: seeds", "empty list"),
    (BASE.replace("seeds: [0]", "seeds: [0, zero]"), "4: seeds", "expected int items"),
    (BASE.replace("seeds: [0]", "seeds: [0, 0]"), "4: seeds", "listed twice"),
    (BASE + "steps: 400\n", "6: steps", "given twice"),
    (BASE.replace("steps: 5000", "steps: -3"), "5: steps", "must be positive"),
    (BASE + "profile: fast\n", "6: profile", "unknown profile"),
    (BASE + "overrides:\n  eval_every: 100\n  sac:\n    hidden: [32]\n", "9: overrides.sac.hidden",
     "unknown field 'hidden' of SACConfig"),
    (BASE + "overrides:\n  eval_every: often\n", "7: overrides.eval_every", "expected int"),
    (BASE + "overrides: {seed: 3}\n", "6: overrides.seed", "use the spec's key 'seeds'"),
    (BASE + "overrides: {sac: {batch_size: 8}, sac.batch_size: 16}\n", "6: overrides.sac.batch_size",
     "given twice"),
    (BASE + "overrides:\n  eval_every: 0\n", "6: overrides", "--eval-every must be positive"),
    (BASE + "vary:\n  sac.gamma: [0.9, 0.9]\n", "7: vary.sac.gamma", "listed twice"),
    (BASE.replace("[uniform]", "[uniform, ircr]") + "vary:\n  reward_norm: [none, bag-rate]\n",
     "3: methods", "--reward-norm bag-rate applies to methods that train SAC"),
    (BASE.replace("[uniform]", "[uniform, rrd]") + "vary:\n  bag_reward: [mean, max]\n",
     "3: methods", "--bag-reward max: rrd assumes a weighted sum"),
    (BASE + "overrides: {bag_reward: median}\n", "6: overrides", "unknown bag reward 'median'"),
    (BASE + "overrides:\n  rbt.layers: 4\n", "7: overrides.rbt.layers",
     "no method of this sweep reads the rbt section (methods: uniform)"),
    (BASE + "vary:\n  hc.reg_coef: [1, 5]\n", "7: vary.hc.reg_coef", "reads the hc section"),
    (BASE + "overrides: {method_settings: [share=0.3]}\n", "6: overrides.method_settings",
     "no method of this sweep reads --method-settings (methods: uniform)"),
    (BASE + "slurm:\n  partitionn: gpu\n", "7: slurm.partitionn", "unknown field"),
    (BASE + "envs: [Pendulum-v1\n", "7: ", "not valid YAML"),
])
def test_malformed_spec_is_refused_with_line_and_key(tmp_path, capsys, text, where, problem):
    path = write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(f"rlbr: error: {path}:{where}") and problem in line, line
    assert not out.exists()  # refused before anything ran


# ------------------------------------------------------------------------------- running sweeps
def test_interrupted_sweep_reruns_only_what_is_missing(tmp_path):
    spec = write(tmp_path, "name: resume\nenvs: [Pendulum-v1]\nbags: [fixed:20]\n"
                 "methods: [uniform, sac]\nseeds: [0]\nsteps: 300\n" + TINY)
    out = tmp_path / "out"
    first, second = run_dir(out, "Pendulum-v1", "fixed:20", "uniform"), run_dir(out, "Pendulum-v1", "fixed:20", "sac")
    command = [sys.executable, "-m", "rlbr.cli", "sweep", str(spec), "--out", str(out),
               "--max-parallel", "1"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait_for(first / "checkpoint" / "checkpoint.json", proc, 120)
    proc.send_signal(signal.SIGTERM)
    log = proc.communicate(timeout=60)[0]
    assert proc.returncode == 128 + signal.SIGTERM, log
    assert "rerun the same command to resume" in log

    sweep = load_sweep(spec, out)
    assert [run_status(r) for r in sweep.runs] == ["partial", "new"]
    listing = subprocess.run([*command, "--dry-run"], capture_output=True, text=True, check=False).stdout
    assert "partial" in listing and "new" in listing and "1 partial, 1 new" in listing

    assert subprocess.run(command, capture_output=True, text=True, check=False).returncode == 0
    assert [run_status(r) for r in sweep.runs] == ["done", "done"]
    assert (attempts(first), attempts(second)) == (2, 1)
    assert "interrupted by signal 15" in (first / "stdout.log").read_text()
    steps = [int(line.split(",")[0]) for line in (first / "eval.csv").read_text().splitlines()[1:]]
    assert steps == [300]  # the resumed run wrote each evaluation once

    before = {p: p.read_bytes() for p in (first / "eval.csv", second / "eval.csv")}
    again = subprocess.run(command, capture_output=True, text=True, check=False)
    assert again.returncode == 0 and "running 0" in again.stderr
    assert {p: p.read_bytes() for p in before} == before
    assert (attempts(first), attempts(second)) == (2, 1)
    manifest = json.loads((out / "resume.sweep.json").read_text())
    assert [r["id"] for r in manifest["runs"]] == [r.id for r in sweep.runs]


def test_a_run_that_another_process_trains_is_left_to_it(tmp_path, capsys):
    """A run directory whose lock another process holds (its `rlbr train`, or another sweep's
    child) is reported as running and neither started over nor started; the rest of the sweep
    runs. A child that finds its run taken exits 75, not as a failure of the run."""
    spec = write(tmp_path, "name: busy\nenvs: [Pendulum-v1]\nbags: [fixed:20]\n"
                 "methods: [uniform, sac]\nseeds: [0]\nsteps: 300\n" + TINY)
    out = tmp_path / "out"
    busy = run_dir(out, "Pendulum-v1", "fixed:20", "sac")
    lock = hold(busy)  # as the training process holds it; its logs so far, no checkpoint yet
    (busy / "train.csv").write_text("env_step\n100\n")
    try:
        assert main(["sweep", str(spec), "--out", str(out), "--max-parallel", "1"]) == 1
        child = sweep_child([json.dumps(dataclasses.asdict(load_sweep(spec, out).runs[1].config))])
        assert child == IN_USE_EXIT
    finally:
        lock.close()
    err = capsys.readouterr().err
    assert "1 running, 1 new; running 1" in err and "sweep busy: 1 done, 1 running" in err
    assert (busy / "train.csv").read_text() == "env_step\n100\n"
    assert not (busy / "summary.json").exists() and not (busy / "stdout.log").exists()
    assert [run_status(r) for r in load_sweep(spec, out).runs] == ["done", "new"]


def test_a_file_system_without_locks_runs_unlocked_with_a_warning(tmp_path, monkeypatch, capsys):
    def no_locks(*_):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(rundir.fcntl, "flock", no_locks)
    hold(tmp_path / "run").close()
    assert "cannot be locked (No locks available)" in capsys.readouterr().err
    assert not rundir.in_use(tmp_path / "run")


def test_failing_runs_do_not_stop_the_sweep(tmp_path, capsys, test_envs_importable):
    spec = write(tmp_path, "name: faults\n"
                 "envs: [faulty_envs:RlbrNan-v0, faulty_envs:RlbrCrash-v0, Pendulum-v1]\n"
                 "bags: [fixed:20]\nmethods: [uniform]\nseeds: [0]\nsteps: 300\n" + TINY)
    out = tmp_path / "out"
    args = ["sweep", str(spec), "--out", str(out), "--max-parallel", "2"]
    assert main(args) == 1
    err = capsys.readouterr().err
    nan, crash, fine = (run_dir(out, e, "fixed:20", "uniform") for e in
                        ("faulty_envs:RlbrNan-v0", "faulty_envs:RlbrCrash-v0", "Pendulum-v1"))
    assert "1 done, 2 failed" in err
    assert json.loads((fine / "summary.json").read_text())["status"] == "finished"
    assert "non-finite reward nan" in err  # the loop's own error, from its summary and its log
    assert "RuntimeError: boom at step 30" in err  # a crash: the last lines of its traceback
    crash_summary = json.loads((crash / "summary.json").read_text())
    assert crash_summary["status"] == "failed" and crash_summary["exit_code"] == 1
    assert "boom at step 30" in crash_summary["error"]
    assert "--retry-failed" in err

    assert main(args) == 1  # a rerun leaves failures alone and reports them again
    assert "running 0" in capsys.readouterr().err and (attempts(nan), attempts(crash)) == (1, 1)
    assert main([*args, "--retry-failed"]) == 1
    assert "running 2" in capsys.readouterr().err and (attempts(nan), attempts(crash)) == (2, 2)
    assert attempts(fine) == 1


# ------------------------------------------------------------------------------------------ SLURM
@pytest.fixture(scope="module")
def slurm_cluster():
    if shutil.which("sinfo") is None:
        pytest.skip("sinfo is absent: `bash tests/slurm/setup.sh` installs and starts a "
                    "single-node SLURM cluster (.ci/run does)")
    # On every core: tests/conftest.py pins this worker to one, and setup.sh sizes the node by
    # the cores it may use; the daemons it starts would inherit the pin.
    cores = os.environ.get("RLBR_TESTS_ALL_CORES")
    unpin = ["taskset", "-c", cores] if cores and shutil.which("taskset") else []
    setup = subprocess.run([*unpin, "bash", str(TESTS / "slurm" / "setup.sh")],
                           capture_output=True, text=True, check=False)
    if setup.returncode != 0:
        pytest.fail(f"tests/slurm/setup.sh could not start the cluster:\n{setup.stdout}{setup.stderr}")


def test_slurm_sweep_requeues_and_completes(tmp_path, slurm_cluster):
    """Two runs share one job; the job is preempted (SIGUSR2, submitit's signal) once the first
    run has a checkpoint; it requeues, and both runs finish, the first resumed. 1200 steps: the
    signal travels scancel -> slurmd -> submitit -> the run, and on a quiet machine a 300-step run
    finished before it arrived."""
    spec = write(tmp_path, "name: slurm-test\nenvs: [Pendulum-v1]\nbags: [fixed:20]\n"
                 "methods: [uniform, sac]\nseeds: [0]\nsteps: 1200\n" + TINY +
                 "slurm: {time: 10, cpus: 2, runs_per_job: 2}\n")
    out = tmp_path / "out"
    first = run_dir(out, "Pendulum-v1", "fixed:20", "uniform")
    proc = subprocess.Popen([sys.executable, "-m", "rlbr.cli", "sweep", str(spec), "--out", str(out),
                             "--executor", "slurm"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        _wait_for(first / "checkpoint" / "checkpoint.json", proc, 120, lambda: subprocess.run(
            ["squeue", "--name=rlbr-slurm-test", "-o", "%i %T %R"], capture_output=True,
            text=True, check=False).stdout)
        subprocess.run(["scancel", "--signal=USR2", "--name=rlbr-slurm-test"], check=True)
        log = proc.communicate(timeout=240)[0]
    finally:  # a failed test leaves no job queued and no sweep waiting for one
        subprocess.run(["scancel", "--name=rlbr-slurm-test"], check=False)
        proc.kill()
    assert proc.returncode == 0, log
    assert "submitted 1 job(s)" in log and "sweep slurm-test: 2 done" in log
    assert [run_status(r) for r in load_sweep(spec, out).runs] == ["done", "done"]
    text = (first / "stdout.log").read_text()
    assert text.count("=== rlbr sweep") == 2 and "interrupted by signal 15" in text, text
