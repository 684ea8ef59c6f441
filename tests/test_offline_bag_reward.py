"""Logged bags that report another aggregate than the sum (`rlbr redistribute --bag-reward`):
cut bags carry the aggregate of their step rewards, explicit ones are read as it, --exact-sum
makes each bag's aggregate of r̂ its reward, and what cannot hold is refused with one line."""

from __future__ import annotations

import numpy as np
import pytest

import rlbr.offline as offline
from rlbr.cli import main
from rlbr.errors import RlbrError

from test_offline import CONFIG, arrays, redistribute, with_explicit_bags
from test_train import _error_line

STEPS = ("obs", "actions", "next_obs", "terminated", "truncated")


def aggregate_of(values, start, end, kind: str, gamma: float = 0.9) -> np.ndarray:
    """Each bag's aggregate of a per-step array, written out bag by bag."""
    out = []
    for s, e in zip(start, end):
        v = np.asarray(values[s:e + 1], np.float64)
        out.append({"mean": v.mean(), "max": v.max(), "min": v.min(),
                    "discounted": (gamma ** np.arange(len(v))) @ v}[kind])
    return np.array(out)


@pytest.mark.parametrize("kind", ["mean", "max", "discounted"])
def test_cut_bags_carry_the_aggregate_of_their_step_rewards(kind):
    a = arrays()
    text = "discounted:0.9" if kind == "discounted" else kind
    data = offline.logged_data(*(a[k] for k in STEPS), a["rewards"], bags="fixed:10",
                               aggregate=text)
    sums = offline.logged_data(*(a[k] for k in STEPS), a["rewards"], bags="fixed:10")
    assert (data.bag_start == sums.bag_start).all() and (data.bag_end == sums.bag_end).all()
    np.testing.assert_allclose(data.bag_reward,
                               aggregate_of(a["rewards"], data.bag_start, data.bag_end, kind),
                               rtol=1e-5, atol=1e-6)
    assert not np.allclose(data.bag_reward, sums.bag_reward)


@pytest.mark.parametrize("agg", ["mean", "discounted:0.9"])
@pytest.mark.parametrize("explicit", [False, True], ids=["cut", "overlapping"])
def test_exact_projection_makes_each_bag_s_aggregate_of_r_hat_its_reward(agg, explicit):
    a = arrays()
    if explicit:  # overlapping bags, their rewards given as the aggregate
        b = with_explicit_bags(a)
        kind = agg.partition(":")[0]
        labels = aggregate_of(a["rewards"], b["bag_start"], b["bag_end"], kind)
        data = offline.logged_data(*(a[k] for k in STEPS), a["rewards"], bag_start=b["bag_start"],
                                   bag_end=b["bag_end"], bag_reward=labels, aggregate=agg)
    else:
        data = offline.logged_data(*(a[k] for k in STEPS), a["rewards"], bags="fixed:10",
                                   aggregate=agg)
    model = offline.fit("lrr", data, steps=20, seed=0, config=CONFIG)
    raw, exact = model.predict(), model.predict(exact=True)
    kind = agg.partition(":")[0]
    got = aggregate_of(exact.reward_hat, data.bag_start, data.bag_end, kind)
    np.testing.assert_allclose(got, data.bag_reward, atol=1e-5)
    np.testing.assert_allclose(exact.bag_sum_hat, data.bag_reward, atol=1e-5)  # its aggregate
    assert np.abs(raw.bag_sum_hat - data.bag_reward).max() > 1e-3  # the projection did the work


def test_what_cannot_hold_is_refused(tmp_path, capsys):
    a = arrays()
    data = offline.logged_data(*(a[k] for k in STEPS), a["rewards"], bags="fixed:10",
                               aggregate="max")
    with pytest.raises(RlbrError, match="rbt assumes a weighted sum of step rewards"):
        offline.fit("rbt", data, steps=1, config=CONFIG)
    model = offline.fit("uniform", data, steps=0)  # uniform reads max: R on every step
    np.testing.assert_allclose(model.predict().bag_sum_hat, data.bag_reward, atol=1e-6)
    with pytest.raises(RlbrError, match="--exact-sum: bag reward max is not a weighted sum"):
        model.predict(exact=True)
    path, out = tmp_path / "log.npz", tmp_path / "rhat.npz"
    np.savez(path, **a)
    base = [str(path), "--bags", "fixed:10", "--out", str(out)]
    rc, _, err = redistribute([*base, "--method", "rrd", "--bag-reward", "max"], capsys)
    assert rc == 2 and "rrd assumes a weighted sum of step rewards" in err
    rc, _, err = redistribute([*base, "--method", "uniform", "--bag-reward", "min",
                               "--exact-sum"], capsys)
    assert rc == 2 and "--exact-sum: bag reward min is not a weighted sum" in err
    assert main(["redistribute", *base, "--method", "uniform", "--bag-reward", "median"]) == 2
    assert "median" in _error_line(capsys)
    assert not out.exists()


def test_rlbr_redistribute_reads_and_reports_the_aggregate(tmp_path, capsys):
    a = arrays()
    path, out = tmp_path / "log.npz", tmp_path / "rhat.npz"
    np.savez(path, **a)
    rc, printed, _ = redistribute([str(path), "--bags", "fixed:10", "--bag-reward", "mean",
                                   "--method", "rbt", "--exact-sum", "--out", str(out)], capsys)
    assert rc == 0 and "mean |bag mean of r̂ - bag reward|" in printed
    written = np.load(out)
    labels = aggregate_of(a["rewards"], written["bag_start"], written["bag_end"], "mean")
    np.testing.assert_allclose(written["bag_reward"], labels, rtol=1e-5, atol=1e-6)
    got = aggregate_of(written["reward_hat"], written["bag_start"], written["bag_end"], "mean")
    np.testing.assert_allclose(got, labels, atol=1e-5)
