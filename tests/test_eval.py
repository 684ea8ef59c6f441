"""A trained run loaded for use: `rlbr.load_run` and `rlbr eval` (every method's policy is checked
against its last evaluation in test_train.py::test_every_method_trains_end_to_end)."""

from __future__ import annotations

import shutil
import sys

import numpy as np
import pytest

import rlbr
from rlbr.cli import main
from rlbr.errors import RlbrError
from rlbr.train import train  # the package-level export, as the README uses it
from rlbr.train.rundir import read_csv

from test_train import _error_line, run_dir, tiny


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny uniform run on Pendulum-v1: 400 steps, its one evaluation at the end."""
    config = tiny(tmp_path_factory.mktemp("runs"), method="uniform", steps=400, eval_every=400,
                  eval_episodes=2)
    train(config)
    return run_dir(config)


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_rlbr_eval_gives_the_last_evaluation_of_a_finished_run(finished, capsys):
    row = read_csv(finished / "eval.csv")[-1]
    before = _snapshot(finished)
    assert main(["eval", str(finished)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "uniform on Pendulum-v1, fixed:20, seed 0, checkpoint at step 400 (finished)" in out[0]
    assert out[1] == "returns: " + " ".join(f"{float(r):.2f}" for r in row["returns"].split())
    assert out[2].startswith(f"return {float(row['return_mean']):.2f} (sample std ")
    assert _snapshot(finished) == before  # evaluating reads the run, never writes it
    # Other start states give other returns; one episode has no std to give.
    assert main(["eval", str(finished), "--episodes", "1", "--seed", "7"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[2].endswith("(one episode) over 1 episodes")
    assert out[1] != "returns: " + f"{float(row['returns'].split()[0]):.2f}"


def test_the_loaded_policy_acts_on_one_observation_or_a_batch(finished):
    run = rlbr.load_run(finished)
    env = run.make_env()
    obs, _ = env.reset(seed=3)
    action = run.act(obs)
    assert action.shape == env.action_space.shape and env.action_space.contains(action)
    batch = run.act(np.stack([obs, obs + 0.1]))
    assert batch.shape == (2, *env.action_space.shape) and np.allclose(batch[0], action, atol=1e-5)
    _, reward, *_ = env.step(action)  # the run's own bags: no reward before a bag closes
    assert reward == 0.0 and run.config.bags == "fixed:20"


def test_rlbr_eval_records_each_episode_and_never_overwrites(finished, tmp_path, capsys):
    videos = tmp_path / "videos"
    assert main(["eval", str(finished), "--video", str(videos)]) == 0
    assert capsys.readouterr().out.rstrip().endswith(f"videos in {videos}")
    files = sorted(p.name for p in videos.iterdir())
    assert files == ["eval0-episode-0.mp4", "eval1-episode-0.mp4"]
    assert all((videos / f).stat().st_size > 1000 for f in files)
    kept = _snapshot(videos)
    assert main(["eval", str(finished), "--video", str(videos)]) == 2
    assert "exists and is not an empty folder" in _error_line(capsys)
    assert _snapshot(videos) == kept


def test_bad_input_gets_one_line_and_writes_nothing(finished, tmp_path, capsys, monkeypatch):
    assert main(["eval", str(tmp_path)]) == 2
    assert _error_line(capsys).endswith("is not a run directory (it has no spec.json)")
    above = finished.parents[2]  # <out>/<env>/<bags>: the run is below it
    assert main(["eval", str(above)]) == 2
    assert _error_line(capsys).endswith(f"(it has no spec.json); runs below it: {finished}")
    assert main(["eval", str(finished), "--episodes", "0"]) == 2
    assert "--episodes 0: expected at least 1" in _error_line(capsys)
    assert main(["eval", str(finished), "--seed", "-1"]) == 2
    assert "--seed -1: expected a seed of at least 0" in _error_line(capsys)
    # A run kept without its checkpoint (as committed results are) has no policy to load.
    kept = tmp_path / "kept"
    shutil.copytree(finished, kept, ignore=shutil.ignore_patterns("checkpoint"))
    assert main(["eval", str(kept)]) == 2
    assert "holds no checkpoint to load the policy from" in _error_line(capsys)
    # A damaged state file is refused by its checksum, not loaded.
    damaged = tmp_path / "damaged"
    shutil.copytree(finished, damaged)
    state = next((damaged / "checkpoint").glob("state-*.msgpack"))
    blob = bytearray(state.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    state.write_bytes(bytes(blob))
    with pytest.raises(RlbrError, match="fails its checksum"):
        rlbr.load_run(damaged)
    # Without moviepy, --video is refused before any episode runs or any folder is made.
    monkeypatch.setitem(sys.modules, "moviepy", None)
    assert main(["eval", str(finished), "--video", str(tmp_path / "v")]) == 2
    assert "--video needs moviepy: pip install 'rlbr[video]'" in _error_line(capsys)
    assert not (tmp_path / "v").exists()
