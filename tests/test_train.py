"""The training loop end to end: determinism, every method, bad input, damaged checkpoints
(resume after a kill: test_resume.py)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rlbr.agents.sac import SACConfig
from rlbr.bench import BenchConfig, train_config
from rlbr.cli import main
from rlbr.errors import RlbrError
from rlbr.experiments.sweep import Run, run_status
from rlbr.methods import METHODS, Method
from rlbr.methods.diaster import DiasterConfig
from rlbr.methods.lirpg import LIRPGConfig
from rlbr.methods.lrr import LRRConfig
from rlbr.methods.rbt import RBTConfig
from rlbr.pytrees import restore_pytree
from rlbr.train.config import (SAVED_BEFORE_FIELD, TrainConfig, from_saved, recorded,
                               resumed_config)
from rlbr.train.loop import evaluation_envs, random_returns, train
from rlbr.train.rundir import read_csv, run_path
from rlbr.train.trained import load_run

TINY = dict(env="Pendulum-v1", bags="fixed:20", steps=600, start_steps=200, update_every=50,
            eval_every=300, eval_episodes=2, log_every=100, checkpoint_every=250,
            buffer_size=10_000, no_progress=True)
TINY_SAC = SACConfig(hidden_dims=(32, 32), batch_size=32)
TINY_LIRPG = LIRPGConfig(hidden_dims=(32, 32), rollout_steps=100, num_minibatches=4)
"""A rollout that fills within these tiny runs (the default 2048 steps would not)."""
TINY_RBT = RBTConfig(layers=1, width=16, heads=1, mlp_ratio=2, batch_size=8, min_window=32,
                     pretrain_steps=20, train_steps=5, train_every=100, relabel_batch=16)
"""A transformer small enough that the loop, not the model, is what these tests exercise."""
TINY_FLAGS = ["--env", "Pendulum-v1", "--bags", "fixed:20", "--steps", "1500",
              "--start-steps", "200", "--update-every", "50", "--eval-every", "300",
              "--eval-episodes", "2", "--log-every", "100", "--checkpoint-every", "250",
              "--buffer-size", "10000", "--no-progress",
              "--sac.hidden-dims", "32", "32", "--sac.batch-size", "32"]


TINY_DIASTER = DiasterConfig(gru_dim=16, hidden_dims=(32,), interval=100, bags=8, psi_steps=10,
                             phi_steps=10)
TINY_LRR = LRRConfig(hidden_dims=(32, 32))


def tiny(out: Path, **overrides) -> TrainConfig:
    return TrainConfig(**{**TINY, "out": str(out), "sac": TINY_SAC, "lirpg": TINY_LIRPG,
                          "rbt": TINY_RBT, "diaster": TINY_DIASTER, "lrr": TINY_LRR,
                          **overrides})


def run_dir(config: TrainConfig) -> Path:
    return run_path(config.out, config.env, config.bags, config.method, config.seed)


def eval_rows(config: TrainConfig) -> list[dict]:
    return read_csv(run_dir(config) / "eval.csv")


def test_same_seed_gives_identical_eval(tmp_path):
    a, b = tiny(tmp_path / "a"), tiny(tmp_path / "b")
    train(a)
    train(b)
    assert (run_dir(a) / "eval.csv").read_bytes() == (run_dir(b) / "eval.csv").read_bytes()
    c = tiny(tmp_path / "c", seed=1)
    train(c)
    assert eval_rows(c) != eval_rows(a)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains_end_to_end(tmp_path, method):
    config = tiny(tmp_path, method=method, bags="arbitrary:10-30:-5..5", steps=400,
                  eval_every=400)
    summary = train(config)
    assert summary["status"] == "finished" and summary["env_step"] == 400
    rows = eval_rows(config)
    assert [int(r["env_step"]) for r in rows] == [400]
    assert np.isfinite(float(rows[0]["return_mean"]))
    train_rows = read_csv(run_dir(config) / "train.csv")
    assert len(train_rows) == 4 and np.isfinite(float(train_rows[-1]["critic_loss"]))
    assert "nan" not in (run_dir(config) / "train.csv").read_text()  # undefined is left blank
    spec = json.loads((run_dir(config) / "spec.json").read_text())
    assert spec["config"]["method"] == method and "jax" in spec["versions"]
    own = METHODS[method].section  # spec.json holds sac and only the method's own section
    assert {k for k, v in spec["config"].items() if isinstance(v, dict)} == {"sac"} | (
        {own} if own else set())
    assert list((run_dir(config) / "tb").iterdir())
    case_study = run_dir(config) / "redistribution.npz"
    assert case_study.exists() == (METHODS[method].predict is not Method.predict)
    if case_study.exists():  # the latest whole episode (Pendulum: 200 steps), its r̂ and bags
        data = np.load(case_study)
        assert data["step_reward"].shape == data["predicted"].shape == (200,)
        assert np.isfinite(data["predicted"]).all() and int(data["env_step"]) == 400
        for start, end, reward in data["bags"]:
            assert np.isclose(data["step_reward"][int(start):int(end) + 1].sum(), reward, atol=1e-3)
    # Loaded for use (rlbr.load_run, rlbr eval), the run's policy scores its last evaluation:
    # the agent and the method's state come back from the checkpoint as the run left them.
    run = load_run(run_dir(config))
    assert run.finished and run.env_step == 400 and recorded(run.config) == recorded(config)
    returns = run.evaluate()
    assert float(np.mean(returns)) == float(rows[0]["return_mean"])
    assert " ".join(f"{r:.6g}" for r in returns) == rows[0]["returns"]


def test_summary_records_the_random_policy_return_from_the_evaluation_start_states(tmp_path):
    """summary.json's random_return (what `rlbr report --aggregate` scores as 0) is the mean
    return of a uniformly random policy from the evaluation's start states, the same on a rerun."""
    config = tiny(tmp_path, steps=300, eval_every=300, eval_episodes=3)
    summary = train(config)
    saved = json.loads((run_dir(config) / "summary.json").read_text())
    envs = evaluation_envs("Pendulum-v1", config.seed, 3)
    returns = random_returns(envs, config.seed)
    assert saved["random_return"] == summary["random_return"] == float(np.mean(returns))
    assert np.isfinite(returns).all() and len(set(returns.tolist())) == 3  # three start states
    assert (random_returns(envs, config.seed) == returns).all()
    # benchmarks/random_returns.py fills in the same value for a run made before it was recorded
    (run_dir(config) / "summary.json").write_text(json.dumps(
        {k: v for k, v in saved.items() if k != "random_return"}))
    script = Path(__file__).parents[1] / "benchmarks" / "random_returns.py"
    subprocess.run([sys.executable, str(script), str(tmp_path)], check=True, capture_output=True)
    assert json.loads((run_dir(config) / "summary.json").read_text()) == saved


def test_pendulum_learns_with_dense_bags(tmp_path):
    """SAC through the real loop reaches a deterministic return above -300 within 8k steps."""
    config = tiny(tmp_path, bags="dense", method="sac", steps=8000, start_steps=1000,
                  eval_every=8000, eval_episodes=5, checkpoint_every=8000,
                  sac=SACConfig(hidden_dims=(64, 64)))
    summary = train(config)
    assert summary["final_return"] > -300


def _cli(args: list[str], cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "rlbr.cli", "train", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 240,
              detail=lambda: "") -> None:
    """Wait until `path` exists; fail with the process's output if it exits first or the time
    runs out (then it is killed first, so that reading its output cannot hang), with
    `detail()` added."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            pytest.fail(f"the process exited ({proc.returncode}) first:\n{proc.communicate()}")
        if time.monotonic() > deadline:
            found = detail()
            proc.kill()
            pytest.fail(f"no {path} after {timeout:.0f} s; {found}\n{proc.communicate()}")
        time.sleep(0.05)


def _has_row(csv_path: Path, env_step: int) -> bool:
    return csv_path.exists() and f"\n{env_step}," in csv_path.read_text()


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _flags(out: Path, **changes) -> list[str]:
    flags = ["--out", str(out), *TINY_FLAGS]
    for name, value in changes.items():
        flags[flags.index(name) + 1] = value
    return flags


def test_unknown_method_and_negative_steps_are_refused(tmp_path, capsys):
    assert main(["train", *_flags(tmp_path, **{"--steps": "300"}), "--method", "nope"]) == 2
    assert "unknown method 'nope'" in _error_line(capsys)
    assert main(["train", *_flags(tmp_path, **{"--steps": "-5"})]) == 2
    assert "--steps must be positive" in _error_line(capsys)
    assert main(["train", *_flags(tmp_path, **{"--bags": "fixed:0"})]) == 2
    assert "bag length must be >= 1" in _error_line(capsys)
    assert main(["train", *_flags(tmp_path), "--env", "NoSuchEnv-v0"]) == 2
    assert "unknown environment" in _error_line(capsys)
    assert main(["train", *_flags(tmp_path), "--method", "ircr", "--reward-norm", "bag-rate"]) == 2
    assert "--reward-norm bag-rate applies to methods that train SAC" in _error_line(capsys)
    assert not any(tmp_path.iterdir())  # nothing was created for refused input


def test_bench_overrides_set_the_timed_runs_and_bad_ones_are_refused(capsys):
    config = train_config(BenchConfig(overrides=("hc.history=gru", "sac.batch_size=64")), "hc")
    assert (config.method, config.hc.history, config.sac.batch_size) == ("hc", "gru", 64)
    for bad, message in [("hc.history=lstm", "lstm"), ("hc.nope=1", "unknown field 'nope'"),
                         ("hc.history", "FIELD=VALUE")]:
        assert main(["bench", "--method", "hc", "--overrides", bad]) == 2
        assert message in _error_line(capsys)


def test_existing_run_directory_needs_resume(tmp_path, capsys):
    flags = _flags(tmp_path, **{"--steps": "300"})
    assert main(["train", *flags]) == 0
    capsys.readouterr()
    before = (run_dir(tiny(tmp_path)) / "eval.csv").read_bytes()
    assert main(["train", *flags]) == 2
    assert "exists; pass --resume" in _error_line(capsys)
    assert (run_dir(tiny(tmp_path)) / "eval.csv").read_bytes() == before
    assert main(["train", *flags, "--resume"]) == 0  # finished: nothing to do, nothing lost


def test_nan_reward_is_one_error_line_and_keeps_the_run(tmp_path, capsys):
    flags = [*_flags(tmp_path, **{"--steps": "300", "--start-steps": "10"}),
             "--env", "faulty_envs:RlbrNan-v0"]
    assert main(["train", *flags]) == 2
    assert "non-finite reward nan" in _error_line(capsys)
    directory = run_path(str(tmp_path), "faulty_envs:RlbrNan-v0", "fixed:20", "uniform", 0)
    assert json.loads((directory / "summary.json").read_text())["status"] == "failed"
    assert json.loads((directory / "checkpoint" / "checkpoint.json").read_text())["step"] == 29


@pytest.mark.parametrize("damage", ["flip-state", "drop-buffer-manifest", "truncate-meta"])
def test_corrupt_checkpoint_is_refused(tmp_path, capsys, damage):
    flags = _flags(tmp_path, **{"--steps": "300", "--checkpoint-every": "100"})
    config = tiny(tmp_path, steps=300)
    directory = run_dir(config)
    assert main(["train", *flags]) == 0
    (directory / "summary.json").unlink()  # pretend it was interrupted after its checkpoint
    ckpt = directory / "checkpoint"
    if damage == "flip-state":
        state = next(ckpt.glob("state-*.msgpack"))
        data = bytearray(state.read_bytes())
        data[len(data) // 2] ^= 0xFF
        state.write_bytes(bytes(data))
    elif damage == "drop-buffer-manifest":
        for name in ("manifest.json", "manifest.previous.json"):
            (ckpt / "buffer" / name).unlink()
    else:
        meta = ckpt / "checkpoint.json"
        meta.write_text(meta.read_text()[:40])
    capsys.readouterr()
    assert main(["train", *flags, "--resume"]) == 2
    line = _error_line(capsys)
    assert "checkpoint" in line or "buffer" in line
    assert not (directory / "summary.json").exists()  # refused, not overwritten


def test_restored_pytrees_must_have_the_saved_keys_and_shapes():
    """flax's from_state_dict alone takes extra keys and other shapes without a word."""
    template = {"w": np.zeros((2, 3), np.float32), "b": np.zeros(3, np.float32)}
    saved = {"w": np.ones((2, 3), np.float32), "b": np.ones(3, np.float32)}
    np.testing.assert_array_equal(restore_pytree(template, saved)["w"], saved["w"])
    for state, what in (({"w": saved["w"]}, "missing"), ({**saved, "skip": saved["b"]}, "extra"),
                        ({**saved, "w": np.ones((3, 3), np.float32)}, "shape")):
        with pytest.raises(ValueError, match=what):
            restore_pytree(template, state)


def test_a_checkpoint_of_another_reward_model_is_refused(tmp_path, capsys):
    """A reward model whose saved parameters are not the run's (here saved with step inputs,
    resumed from a spec without them, as an architecture change between versions would leave
    it) is one error line and exit 2, and the checkpoint stays as it was."""
    config = tiny(tmp_path, method="rbt-nobidir", steps=300, checkpoint_every=100)
    train(config)
    directory = run_dir(config)
    (directory / "summary.json").unlink()  # pretend it was interrupted after its checkpoint
    spec = json.loads((directory / "spec.json").read_text())
    spec["config"]["rbt"]["step_inputs"] = False
    (directory / "spec.json").write_text(json.dumps(spec))
    saved = sorted((p.name, p.read_bytes()) for p in (directory / "checkpoint").glob("*.*"))
    capsys.readouterr()
    flags = _flags(tmp_path, **{"--steps": "300", "--checkpoint-every": "100"})
    assert main(["train", *flags, "--method", "rbt-nobidir", "--resume"]) == 2
    assert "reward model state does not match this run's rbt-nobidir" in _error_line(capsys)
    assert sorted((p.name, p.read_bytes()) for p in (directory / "checkpoint").glob("*.*")) == saved


@pytest.mark.parametrize("field", ["time_embedding", "least_squares_readout", "step_inputs"])
def test_runs_saved_before_a_default_changed_keep_the_value_they_ran_with(tmp_path, field):
    """rbt.time_embedding's default went from on to off, rbt.least_squares_readout's and
    rbt.step_inputs' from off to on. A spec.json written before the field existed resumes and
    sweeps as the run it was; runs of methods that never read the rbt section are unaffected."""
    default = getattr(TrainConfig().rbt, field)
    legacy_value = SAVED_BEFORE_FIELD["rbt"][field]
    assert legacy_value != default
    for method, status in (("rbt", "conflict"), ("rbt-none", "conflict"), ("uniform", "partial")):
        config = TrainConfig(method=method, out=str(tmp_path / field))
        saved = json.loads(json.dumps(dataclasses.asdict(config)))
        del saved["rbt"][field]
        expected = legacy_value if method != "uniform" else default
        assert getattr(from_saved(saved).rbt, field) == expected
        if method == "uniform":  # a section the method never reads may take any value
            assert getattr(resumed_config(config, saved).rbt, field) == default
        else:  # a resume that names the other value is refused; one that names none keeps it
            with pytest.raises(RlbrError, match=f"--rbt.{field.replace('_', '-')}"):
                resumed_config(config, saved)
        directory = run_path(config.out, config.env, config.bags, method, config.seed)
        directory.mkdir(parents=True)
        (directory / "spec.json").write_text(json.dumps({"config": saved}))
        assert run_status(Run(config)) == status
        saved["rbt"][field] = default  # written since: taken as it is
        assert getattr(from_saved(saved).rbt, field) == default
        (directory / "spec.json").write_text(json.dumps({"config": saved}))
        assert run_status(Run(config)) == "partial"
