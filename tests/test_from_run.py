"""A reward model learned online, applied to logged steps (rlbr.offline.from_run, `rlbr
redistribute --from-run`): on the run's own steps and bags it predicts what the run's model
predicts there; it refuses runs and data it cannot apply to, with one line."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import rlbr.offline as offline
from rlbr.bags import parse_bag_reward
from rlbr.cli import main
from rlbr.errors import RlbrError
from rlbr.train import checkpoint
from rlbr.train.loop import train
from rlbr.train.trained import load_run

from test_offline import arrays
from test_train import _error_line, run_dir, tiny


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Finished tiny runs on Pendulum-v1 with fixed:20 bags: rbt (windows over bags), lrr (a
    per-step std) and sac (no reward model)."""
    out = tmp_path_factory.mktemp("runs")
    dirs = {}
    for method in ("rbt", "lrr", "sac"):
        config = tiny(out, method=method, steps=400, eval_every=400)
        train(config)
        dirs[method] = run_dir(config)
    return dirs


def logged(run) -> tuple[offline.LoggedData, object]:
    """The run's own settled steps and bags (from its checkpoint's buffer) as logged data."""
    _, _, buffer = checkpoint.load(run)
    n, bags = buffer.settled, buffer.bags()
    data = offline.logged_data(buffer.obs[:n], buffer.action[:n], buffer.next_obs[:n],
                               buffer.terminated[:n], buffer.truncated[:n],
                               bag_start=bags.start, bag_end=bags.end, bag_reward=bags.reward)
    return data, buffer


@pytest.mark.parametrize("method", ["rbt", "lrr"])
def test_on_the_run_s_own_steps_it_predicts_what_the_run_s_model_does(runs, method):
    data, buffer = logged(runs[method])
    online = load_run(runs[method]).method
    online.attach(buffer)
    want = online.predict(buffer, 0, buffer.settled)
    got = offline.from_run(runs[method], data).predict()
    np.testing.assert_allclose(got.reward_hat, want, rtol=1e-5, atol=1e-5)
    if method == "lrr":
        np.testing.assert_allclose(got.reward_std, online.predict_std(buffer, 0, buffer.settled),
                                   rtol=1e-5, atol=1e-5)
    if method == "rbt":  # whole 200-step episodes as bags: the windows grow to hold them
        n = buffer.settled
        episodes = offline.logged_data(buffer.obs[:n], buffer.action[:n], buffer.next_obs[:n],
                                       buffer.terminated[:n], buffer.truncated[:n],
                                       buffer.step_reward[:n], bags="traj")
        assert online.window < 200 <= offline.from_run(runs[method], episodes).method.window
    # More gradient steps on the logged bags move the model on from where the run left it.
    further = offline.from_run(runs[method], data, steps=5, seed=1).predict()
    assert not np.allclose(further.reward_hat, got.reward_hat)


def test_rlbr_redistribute_from_run_writes_the_run_s_r_hat(runs, tmp_path, capsys):
    data, _ = logged(runs["rbt"])
    path = tmp_path / "log.npz"
    np.savez(path, obs=data.obs, actions=data.actions, next_obs=data.next_obs,
             terminated=data.terminated, truncated=data.truncated, bag_start=data.bag_start,
             bag_end=data.bag_end, bag_reward=data.bag_reward)
    out = tmp_path / "rhat.npz"
    assert main(["redistribute", str(path), "--from-run", str(runs["rbt"]), "--out", str(out),
                 "--exact-sum"]) == 0
    printed = capsys.readouterr().out
    assert f"fitted rbt of {runs['rbt']} on {data.num_steps} steps" in printed
    assert "0 gradient steps" in printed
    want = offline.from_run(runs["rbt"], data).predict(exact=True)
    written = np.load(out)
    np.testing.assert_allclose(written["reward_hat"], want.reward_hat, atol=1e-6)
    np.testing.assert_allclose(written["bag_sum_hat"], data.in_input_order(data.bag_reward),
                               atol=1e-4)


def test_runs_and_data_it_cannot_apply_to_are_refused(runs, tmp_path, capsys):
    path = tmp_path / "log.npz"
    np.savez(path, **arrays())  # 4-dimensional observations, 2-dimensional actions
    out = tmp_path / "rhat.npz"
    args = ["redistribute", str(path), "--bags", "fixed:10", "--out", str(out), "--from-run"]
    assert main([*args, str(runs["sac"])]) == 2
    assert "the run's method sac learns no reward for logged steps" in _error_line(capsys)
    assert main([*args, str(runs["rbt"]), "--set", "rbt.lr=1e-3"]) == 2
    assert "--from-run keeps the run's settings" in _error_line(capsys)
    assert main([*args, str(runs["rbt"])]) == 2
    assert "observations and actions of sizes (4, 2), but the run" in _error_line(capsys)
    assert main([*args, str(tmp_path)]) == 2
    assert "is not a run directory" in _error_line(capsys)
    assert not out.exists()
    own, _ = logged(runs["rbt"])
    with pytest.raises(RlbrError, match="steps must be >= 0"):
        offline.from_run(runs["rbt"], own, steps=-1)
    # Bags that report their mean, to a model trained on sums: it would read them as sums.
    means = dataclasses.replace(own, aggregate=parse_bag_reward("mean"))
    with pytest.raises(RlbrError, match="its bags report mean of their step rewards, the run's "
                                        "bags reported sum"):
        offline.from_run(runs["rbt"], means)
