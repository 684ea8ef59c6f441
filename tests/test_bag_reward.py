"""--bag-reward: every aggregate reproduced exactly from the step rewards by the cutter, the
wrapper and the buffer's bag table; methods that assume sums refuse what they cannot read with
one line before anything is written; a method that supports mean and discounted:G trains under
them end to end."""

from __future__ import annotations

import numpy as np
import pytest

from rlbr.bags import cut_episode, parse_bag_reward
from rlbr.cli import main
from rlbr.envs import make_env
from rlbr.errors import RlbrError
from rlbr.methods import METHODS
from rlbr.train import checkpoint
from rlbr.train.config import TrainConfig, build_method
from rlbr.train.loop import validate

AGGREGATES = ["sum", "mean", "max", "min", "discounted:0.9", "discounted:1"]


def expected(aggregate: str, r: np.ndarray) -> float:
    """The aggregate of one bag's step rewards, written out independently of rlbr.bags."""
    if aggregate == "sum":
        return r.sum()
    if aggregate == "mean":
        return r.mean()
    if aggregate == "max":
        return r.max()
    if aggregate == "min":
        return r.min()
    gamma = float(aggregate.split(":")[1])
    return (gamma ** np.arange(len(r)) * r).sum()


@pytest.mark.parametrize("aggregate", AGGREGATES)
@pytest.mark.parametrize("spec", ["fixed:7", "arbitrary:3-9:-2..3", "traj", "dense"])
def test_the_cutter_reports_each_aggregate_of_the_step_rewards(aggregate, spec):
    r = np.random.default_rng(0).normal(size=60)
    bags = cut_episode(spec, r, seed=1, bag_reward=aggregate)
    assert bags
    for bag in bags:
        assert bag.reward == pytest.approx(expected(aggregate, r[bag.start : bag.end + 1]),
                                           rel=1e-9, abs=1e-12)


def test_discounted_one_is_the_sum_and_discounting_starts_at_the_bags_first_step():
    r = np.random.default_rng(1).normal(size=30)
    plain = cut_episode("fixed:6", r)
    assert [b.reward for b in cut_episode("fixed:6", r, bag_reward="discounted:1")] == \
        pytest.approx([b.reward for b in plain])
    second = cut_episode("fixed:6", r, bag_reward="discounted:0.5")[1]
    assert second.reward == pytest.approx(r[6] + 0.5 * r[7] + 0.25 * r[8] + 0.125 * r[9]
                                          + 0.0625 * r[10] + 0.03125 * r[11])


@pytest.mark.parametrize("aggregate", ["mean", "max", "discounted:0.99"])
def test_the_wrapper_reveals_the_aggregate_and_keeps_the_true_step_reward(aggregate):
    env = make_env("Pendulum-v1", bags="fixed:13", seed=0, bag_reward=aggregate)
    env.reset(seed=0)
    steps, bags, revealed = [], [], 0.0
    for _ in range(60):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps.append(info["step_reward"])
        bags.extend(info["bags"])
        revealed += reward
    steps = np.array(steps)
    assert len(bags) == 4
    for bag in bags:
        assert bag.reward == pytest.approx(expected(aggregate, steps[bag.start : bag.end + 1]),
                                           rel=1e-6)
    assert revealed == pytest.approx(sum(b.reward for b in bags), rel=1e-6)


@pytest.mark.parametrize("text", ["median", "discounted", "discounted:x", "discounted:0",
                                  "discounted:1.5", "sum:2"])
def test_malformed_bag_rewards_are_refused(text):
    with pytest.raises(RlbrError, match="bag reward"):
        parse_bag_reward(text)
    with pytest.raises(RlbrError):
        validate(TrainConfig(method="uniform", bag_reward=text))


@pytest.mark.parametrize("method", ["rrd", "rrd-unbiased", "rbt", "rbt-none", "diaster", "lrr"])
@pytest.mark.parametrize("aggregate", ["max", "min"])
def test_methods_that_assume_sums_refuse_max_and_min(method, aggregate):
    with pytest.raises(RlbrError) as error:
        validate(TrainConfig(method=method, bag_reward=aggregate))
    line = str(error.value)
    assert "\n" not in line and method in line and aggregate in line


def test_what_each_method_accepts():
    accepts = {name: set(m.bag_rewards) for name, m in METHODS.items()}
    linear = {"sum", "mean", "discounted"}
    for name in ("rrd", "rrd-unbiased", "diaster", "lrr", "rbt", "rbt-nobidir", "rbt-nostate",
                 "rbt-none"):
        assert accepts[name] == linear
    for name in ("oracle", "sac", "uniform", "ircr", "lirpg", "shaping", "rnd", "hc"):
        assert accepts[name] == linear | {"max", "min"}


@pytest.mark.parametrize("gamma", [0.9, 0.5])
def test_rbt_discounted_bag_sums_weigh_each_bag_from_its_first_step(gamma):
    import jax.numpy as jnp

    from rlbr.methods import rbt

    rng = np.random.default_rng(0)
    values = rng.normal(size=(2, 12)).astype(np.float32)
    mask = np.arange(12)[None] < np.array([[12], [9]])
    lo, hi = np.array([[0, 3, 7], [2, 4, 0]]), np.array([[2, 6, 11], [8, 4, 0]])
    got = np.asarray(rbt.discounted_bag_sums(jnp.asarray(values), jnp.asarray(mask),
                                             jnp.asarray(lo), jnp.asarray(hi), gamma))
    for b in range(2):
        for k in range(3):
            span = values[b, lo[b, k] : hi[b, k] + 1]
            assert got[b, k] == pytest.approx((gamma ** np.arange(len(span)) * span).sum(),
                                              rel=1e-5, abs=1e-6)
    plain = rbt.bag_sums(jnp.asarray(values), jnp.asarray(mask), jnp.asarray(lo), jnp.asarray(hi))
    one = rbt.discounted_bag_sums(jnp.asarray(values), jnp.asarray(mask), jnp.asarray(lo),
                                  jnp.asarray(hi), 1.0)
    np.testing.assert_allclose(one, plain, atol=1e-5)


def test_rbt_reads_mean_labels_as_sums_and_discounted_ones_with_its_weights():
    from test_methods import filled

    buffer = filled("fixed:7")
    windows = buffer.sample_windows(np.random.default_rng(0), 4, 16)
    mean = build_method(TrainConfig(method="rbt", bags="fixed:7", bag_reward="mean"), 3, 1)
    scaled = mean._as_sums(windows)
    length = windows.bag_hi - windows.bag_lo + 1
    np.testing.assert_allclose(scaled.bag_reward, windows.bag_reward * length)
    discounted = build_method(TrainConfig(method="rbt", bags="fixed:7",
                                         bag_reward="discounted:0.9"), 3, 1)
    assert discounted.learner.bag_gamma == 0.9 and discounted._as_sums(windows) is windows
    assert build_method(TrainConfig(method="rbt", bags="fixed:7"), 3, 1).learner.bag_gamma == 1.0


def test_a_refusal_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "runs"
    assert main(["train", "--method", "rrd", "--bag-reward", "max", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rlbr: error: --bag-reward max: rrd") and "\n" not in err
    assert not out.exists()


@pytest.mark.parametrize("aggregate", ["mean", "discounted:0.9", "max"])
def test_uniform_labels_each_step_with_the_constant_of_the_aggregate(aggregate):
    from test_methods import filled

    bag_reward = parse_bag_reward(aggregate)
    buffer = filled("fixed:7")  # bags of summed rewards: only their lengths matter here
    method = build_method(TrainConfig(method="uniform", bag_reward=aggregate, bags="fixed:7"), 3, 1)
    bags = buffer.bags()
    method.receive(buffer, bags, 0, buffer.total)
    idx, segment = buffer.bag_steps(bags.id)
    labels = buffer.reward[buffer.rows(idx)]
    for i, bag in enumerate(bags.id):
        share = labels[segment == i]
        assert bag_reward.aggregate(share) == pytest.approx(bags.reward[i], rel=1e-5)


TINY = ["--env", "Pendulum-v1", "--bags", "fixed:25", "--steps", "400", "--start-steps", "200",
        "--update-every", "50", "--eval-every", "400", "--eval-episodes", "1", "--log-every", "200",
        "--sac.hidden-dims", "32", "32", "--sac.batch-size", "64", "--no-progress"]


@pytest.mark.parametrize("aggregate", ["mean", "discounted:0.99"])
def test_lrr_trains_end_to_end_and_the_buffer_stores_the_aggregate(aggregate, tmp_path):
    args = ["train", "--method", "lrr", "--bag-reward", aggregate, "--out", str(tmp_path), *TINY,
            "--lrr.hidden-dims", "32", "32"]
    assert main(args) == 0
    run = tmp_path / "Pendulum-v1" / "fixed_25" / "lrr" / "seed0"
    assert "nan" not in (run / "train.csv").read_text().splitlines()[-1]
    _, _, buffer = checkpoint.load(run)
    bags = buffer.bags()
    assert len(bags.id) == 16
    for start, end, reward in zip(bags.start, bags.end, bags.reward):
        r = buffer.step_reward[buffer.rows(np.arange(start, end + 1))].astype(np.float64)
        assert reward == pytest.approx(expected(aggregate, r), rel=1e-5)


def test_hc_regulariser_weighs_each_interval_as_its_bag_reward():
    """hc's (H_ω(I) − s·R)²: `mean` on label R is `sum` on label n·R, `discounted:1` is `sum`,
    `discounted:G` weighs the singleton's b_φ of slot k by G^k (the GRU's read, not a sum, is
    matched to R), and `max`/`min` turn it off. Intervals of 3..6 valid slots in rows of 6."""
    import jax.numpy as jnp

    from rlbr.methods.hc.agent import interval_error

    rng = np.random.default_rng(0)
    n = np.array([6, 3, 5, 4])
    valid = np.arange(6)[None] < n[:, None]
    b = np.where(valid, rng.normal(size=(4, 6)), 0.0).astype(np.float32)
    through = jnp.asarray(np.cumsum(b, axis=1))  # H stays put after the last valid slot
    reward = rng.normal(size=4).astype(np.float32)
    complete = np.array([True, True, False, True])
    batch = {"valid": jnp.asarray(valid), "complete": jnp.asarray(complete),
             "row_reward": jnp.asarray(reward)}
    err = lambda kind, gamma=1.0, additive=True, labels=reward: float(interval_error(
        through, {**batch, "row_reward": jnp.asarray(labels)}, (kind, gamma), additive))
    mean_sq = lambda e: float(np.mean(e[complete]))
    assert err("sum") == pytest.approx(mean_sq((b.sum(1) - reward) ** 2), rel=1e-5)
    assert err("mean") == pytest.approx(err("sum", labels=n * reward), rel=1e-6)
    assert err("discounted", 1.0) == err("sum")
    weights = 0.8 ** np.arange(6)
    assert err("discounted", 0.8) == pytest.approx(
        mean_sq(((b * weights).sum(1) - reward) ** 2), rel=1e-5)
    assert err("discounted", 0.8, additive=False) == pytest.approx(err("sum"), rel=1e-6)
    assert err("max") == err("min") == 0.0


@pytest.mark.parametrize("aggregate", ["discounted:0.9", "max"])
def test_hc_trains_end_to_end_under_other_bag_rewards(aggregate, tmp_path):
    args = ["train", "--method", "hc", "--bag-reward", aggregate, "--out", str(tmp_path), *TINY,
            "--hc.hidden-dims", "32", "32", "--hc.interval-steps", "64"]
    assert main(args) == 0
    rows = (tmp_path / "Pendulum-v1" / "fixed_25" / "hc" / "seed0" / "train.csv").read_text()
    header, last = rows.splitlines()[0].split(","), rows.splitlines()[-1].split(",")
    assert "nan" not in last
    reg = float(last[header.index("hc_reg")])
    assert (reg == 0.0) == (aggregate == "max")
