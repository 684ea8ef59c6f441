"""The README's "Extending" section, item by item: an environment and a method of your own
(examples/) trained through `rlbr train`, the README's Python snippet run from a folder of your
own, the extras for a GPU and for Weights & Biases (offline), and quiet DeepMind Control."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from rlbr.buffer import ReplayBuffer
from rlbr.cli import main
from rlbr.experiments.sweep.spec import load_sweep
from rlbr.methods import METHODS, RunFacts
from rlbr.train.loop import train
from rlbr.train.rundir import read_csv, scalars
from test_offline import arrays
from test_train import TINY_FLAGS, _error_line, run_dir, tiny

REPO = Path(__file__).parent.parent
EXAMPLES = REPO / "examples"


@pytest.fixture
def from_examples(monkeypatch):
    """The examples' folder as the current one, as the README says to run them; the modules and
    the method they register are forgotten afterwards."""
    monkeypatch.chdir(EXAMPLES)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(EXAMPLES))])
    yield
    METHODS.pop("last-half", None)
    for module in ("line_env", "last_half"):
        sys.modules.pop(module, None)


def test_an_own_env_and_method_train_through_rlbr_train(tmp_path, from_examples, capsys):
    """From the folder that holds them, as the README says: `--env line_env:Line-v0` and
    `--method last_half:last-half` import the modules, which register the env and the method;
    `--method-settings` sets the method's own Settings, which spec.json records."""
    flags = [*TINY_FLAGS, "--out", str(tmp_path), "--env", "line_env:Line-v0", "--bags", "fixed:10",
             "--method", "last_half:last-half", "--steps", "300", "--eval-every", "300"]
    assert main(["train", *flags, "--method-settings", "share=0.25"]) == 0
    out = capsys.readouterr().out
    directory = tmp_path / "line_env_Line-v0" / "fixed_10" / "last_half_last-half" / "seed0"
    assert f"{directory} on device" in out and f"results in {directory}" in out
    rows = read_csv(directory / "eval.csv")
    assert [r["env_step"] for r in rows] == ["300"] and np.isfinite(float(rows[0]["return_mean"]))
    saved = json.loads((directory / "spec.json").read_text())["config"]
    assert saved["method_settings"] == ["share=0.25"]
    assert main(["train", *flags, "--resume", "--method-settings", "share=0.5"]) == 2
    assert "--method-settings share=0.5 differs from the run's share=0.25" in _error_line(capsys)
    # rlbr eval rebuilds the env and the method of your own, with the run's settings, and scores
    # the policy as the run's evaluation did.
    assert main(["eval", str(directory)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert "last_half:last-half on line_env:Line-v0, fixed:10" in printed[0]
    assert printed[2].startswith(f"return {float(rows[0]['return_mean']):.2f} ")


@pytest.mark.parametrize(("method", "settings", "message"), [
    ("last_half:last-half", ["share=2"], "--method-settings share=2: share must be in (0, 1]"),
    ("last_half:last-half", ["shares=0.3"], "unknown field 'shares' of LastHalfSettings"),
    ("uniform", ["share=0.3"], "method uniform declares no Settings dataclass (it has none)"),
    ("rbt", ["width=8"], "method rbt declares no Settings dataclass (its settings are --rbt.FIELD)"),
])
def test_bad_method_settings_are_one_line_and_leave_nothing_behind(tmp_path, from_examples, capsys,
                                                                   method, settings, message):
    flags = [*TINY_FLAGS, "--out", str(tmp_path / "out"), "--method", method]
    assert main(["train", *flags, "--method-settings", *settings]) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_a_sweep_gives_method_settings_to_the_methods_that_declare_them(tmp_path, from_examples,
                                                                       monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))  # as `rlbr sweep` imports from the current folder
    spec = tmp_path / "own.yaml"
    spec.write_text("envs: [Pendulum-v1]\nbags: [fixed:10]\nmethods: [last_half:last-half, uniform]"
                    "\nseeds: [0]\nsteps: 10000\nvary: {method_settings: [[share=0.25], [share=1]]}\n")
    runs = load_sweep(spec, tmp_path / "out").runs
    assert sorted((r.config.method, r.config.method_settings) for r in runs) == [
        ("last_half:last-half", ("share=0.25",)), ("last_half:last-half", ("share=1",)),
        ("uniform", ()), ("uniform", ())]


def test_rlbr_redistribute_fits_a_method_of_your_own_on_logged_data(tmp_path, from_examples,
                                                                   capsys):
    """`rlbr redistribute --method MODULE:NAME` with its settings: every bag's labels sum to its
    reward, on the last quarter of its steps."""
    np.savez(tmp_path / "log.npz", **arrays())
    out = tmp_path / "r.npz"
    assert main(["redistribute", str(tmp_path / "log.npz"), "--bags", "fixed:10", "--method",
                 "last_half:last-half", "--set", "method_settings=[share=0.25]", "--out",
                 str(out)]) == 0
    result = np.load(out)
    np.testing.assert_allclose(result["bag_sum_hat"], result["bag_reward"], rtol=1e-5)
    for start, end in zip(result["bag_start"], result["bag_end"]):
        paid = int(np.ceil(0.25 * (end - start + 1)))
        assert not result["reward_hat"][start:end + 1 - paid].any()
    assert "fitted last_half:last-half" in capsys.readouterr().out


def _load_example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_method_gives_each_bag_its_reward_on_its_last_half(monkeypatch):
    monkeypatch.setattr("rlbr.methods.METHODS", dict(METHODS))  # registered into a copy
    example = _load_example("last_half")
    buffer = ReplayBuffer(64, 1, 1)
    for t in range(12):
        buffer.add(np.zeros(1), np.zeros(1), np.zeros(1), 1.0, False, False, 0, t)
    bags = [(0, 4, 5.0), (5, 5, -2.0), (6, 11, 3.0)]  # lengths 5, 1 and 6
    for start, end, reward in bags:
        buffer.add_bag(start, end, reward)
    buffer.mark_settled(12)
    for share, expected in ((0.5, [0, 0, 5 / 3, 5 / 3, 5 / 3, -2, 0, 0, 0, 1, 1, 1]),
                            (0.25, [0, 0, 0, 2.5, 2.5, -2, 0, 0, 0, 0, 1.5, 1.5])):
        buffer.reward[:12] = 0.0
        method = example.LastHalf(example.LastHalfSettings(share), RunFacts(), 1, 1)
        method.label(buffer, buffer.bags(), 0, 12)
        np.testing.assert_allclose(buffer.reward[:12], expected, rtol=1e-6)
        for start, end, reward in bags:  # every bag's labels sum to its reward
            assert np.isclose(buffer.reward[start:end + 1].sum(), reward)


def test_the_readme_snippet_runs_from_a_folder_of_your_own(tmp_path):
    """Beside a clone (a folder `rlbr/` holding the repository), a script in its own folder
    imports the installed package, as the README's Extending section says to do."""
    readme = (REPO / "README.md").read_text()
    snippet = re.search(r"```python\n(.*?)```", readme, re.S).group(1)
    (tmp_path / "rlbr" / "rlbr").mkdir(parents=True)  # the clone, beside the scripts' folder
    scripts = tmp_path / "scripts"
    scripts.mkdir()
    (scripts / "snippet.py").write_text(snippet + "print('ran', obs.shape)\n")
    done = subprocess.run([sys.executable, "snippet.py"], cwd=scripts, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "MUJOCO_GL": "egl"})
    assert done.returncode == 0 and "ran" in done.stdout, done.stderr
    assert "Extending" in readme and "shadow" in readme


def test_the_extras_install_jax_for_cuda_12_and_wandb():
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(dep.startswith("jax[cuda12]") for dep in extras["cuda"])
    assert any(dep.startswith("wandb") for dep in extras["wandb"])
    assert any(dep.startswith("wandb") for dep in extras["test"])  # so that CI runs the W&B test


def test_wandb_offline_logs_what_the_csv_files_hold(tmp_path, monkeypatch):
    wandb = pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    logged = []
    log = wandb.sdk.wandb_run.Run.log

    def recording(self, data, step=None, **kwargs):
        logged.append((step, dict(data)))
        return log(self, data, step=step, **kwargs)

    monkeypatch.setattr(wandb.sdk.wandb_run.Run, "log", recording)
    config = tiny(tmp_path, steps=300, eval_every=150, wandb=True)
    assert train(config)["status"] == "finished"
    directory = run_dir(config)
    expected = sorted([(int(r["env_step"]), scalars("eval", r)) for r in read_csv(directory / "eval.csv")]
                      + [(int(r["env_step"]), scalars("train", r))
                         for r in read_csv(directory / "train.csv")], key=lambda e: e[0])
    assert sorted(logged, key=lambda e: e[0]) == expected and len(expected) == 5
    assert list((directory / "wandb").glob("offline-run-*"))  # the run W&B can sync later


def test_dmc_prints_no_known_warning_and_other_warnings_still_show():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    code = ("import rlbr; e = rlbr.make_env('dmc:cheetah-run'); e.reset(seed=0); "
            "rlbr.make_env('HalfCheetah-v5').close(); print('built')")  # its model warns too
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=120, cwd=REPO)
    assert done.returncode == 0 and "built" in done.stdout, done.stderr
    output = done.stdout + done.stderr
    assert "settotalmass" not in output and "DISPLAY" not in output, output
    # In fresh processes (an earlier dm_control import in this one replaces MuJoCo's handler):
    # with MuJoCo's own print handler, and with the C callback dm_control installs.
    for setup, handler in (("", "print"), ("import dm_control.suite; ", "callback")):
        done = subprocess.run([sys.executable, "-c", setup + QUIET_CHECK], capture_output=True,
                              text=True, env=env, timeout=120, cwd=REPO)
        assert done.returncode == 0, done.stderr
        assert "settotalmass" not in done.stdout + done.stderr
        assert "restored True" in done.stdout
        assert "another warning" in done.stdout + done.stderr  # absl's log (or dm_control's)
        assert "another MuJoCo warning" in done.stdout + done.stderr, handler
        if handler == "print":
            assert done.stderr == "WARNING: another MuJoCo warning\n"


QUIET_CHECK = """
import logging, sys, mujoco
from rlbr.envs.quiet import known_warnings_dropped
logging.basicConfig(stream=sys.stdout, format="absl: %(message)s")
before = mujoco.get_mju_user_warning()
with known_warnings_dropped():
    logging.getLogger("absl").warning("compiler attribute 'settotalmass' is deprecated and ...")
    logging.getLogger("absl").warning("another warning")
    hook = mujoco.get_mju_user_warning()
    hook("compiler attribute 'settotalmass' is deprecated and ...")
    hook("another MuJoCo warning")
after = mujoco.get_mju_user_warning()
print("restored", after is None if before is None else after is not None)
"""
