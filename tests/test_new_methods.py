"""rrd-unbiased, diaster and lrr: the properties methods-new.md lists for each (§1.8, §2.8, §3.8,
and the aggregate ones of §4.4), and each trains end to end through `rlbr train`."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from rlbr.bags import parse_bag_reward
from rlbr.buffer import ReplayBuffer
from rlbr.cli import main
from rlbr.methods import METHODS
from rlbr.methods import diaster as dia
from rlbr.methods import lrr, onthefly, rrd
from rlbr.train.config import TrainConfig, build_method
from resume_check import assert_resumes_exactly

AGGREGATES = ["sum", "mean", "discounted:0.9"]


def subsets_loss(x, k, target, weight=None, bias_correction=True):
    """The rrd loss of every k-subset of the bag x (one row each), without replacement."""
    n = len(x)
    subsets = np.array(list(itertools.combinations(range(n), k)))
    weight = np.ones(n) if weight is None else weight
    coef = np.full(len(subsets), 1 - k / n)
    per = [rrd.weighted_bag_loss(jnp.asarray(x[s][None]), jnp.asarray(weight[s][None]),
                                 jnp.ones((1, k), bool), jnp.asarray([target]),
                                 jnp.asarray(coef[:1]), bias_correction) for s in subsets]
    return np.array([float(p[0]) for p in per]), np.array([float(p[1]) for p in per])


# --------------------------------------------------------------------- rrd-unbiased (§1.8, §4.4)


@pytest.mark.parametrize("n,k", [(7, 3), (8, 2), (6, 5)])
def test_unbiased_loss_averages_to_the_exact_decomposition_loss_over_all_subsets(n, k):
    with jax.enable_x64(True):
        rng = np.random.default_rng(n * k)
        x, big_r = rng.normal(size=n), 2.3
        unbiased, plain = subsets_loss(x, k, big_r / n)
        assert unbiased.mean() == pytest.approx((x.mean() - big_r / n) ** 2, abs=1e-9)
        assert plain.mean() > unbiased.mean() + 1e-6  # plain RRD adds the variance term


def test_unbiased_discounted_loss_averages_to_the_weighted_decomposition_loss():
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        n, k, big_r = 8, 3, 1.7
        omega = parse_bag_reward("discounted:0.8").weights(n)
        x = rng.normal(size=n)
        unbiased, _ = subsets_loss(x, k, big_r / n, weight=omega)
        assert unbiased.mean() == pytest.approx(((omega @ x - big_r) / n) ** 2, abs=1e-9)


def test_with_replacement_draws_and_coefficient_one_are_unbiased_for_short_bags():
    rng = np.random.default_rng(0)
    n, k, big_r, chunks, per_chunk = 5, 9, 1.0, 200, 100
    x = rng.normal(size=n)
    assert rrd.variance_coef(np.array([n]), k)[0] == 1.0
    means = []
    for _ in range(chunks):
        offsets = rrd.bag_offsets(rng, np.full(per_chunk, n), k)
        loss, _ = rrd.weighted_bag_loss(jnp.asarray(x[offsets]), jnp.ones((per_chunk, k)),
                                        jnp.ones((per_chunk, k), bool),
                                        jnp.full(per_chunk, big_r / n), jnp.ones(per_chunk), True)
        means.append(float(loss))
    se = np.std(means, ddof=1) / math.sqrt(chunks)
    assert abs(np.mean(means) - (x.mean() - big_r / n) ** 2) < 4 * se


def test_short_bags_are_drawn_whole_and_get_the_exact_loss():
    rng = np.random.default_rng(0)
    length = np.array([3, 5, 12])
    offsets, mask = rrd.subset_offsets(rng, length, 8)
    assert mask.sum(1).tolist() == [3, 5, 8]
    assert sorted(offsets[0, :3]) == [0, 1, 2] and sorted(offsets[1, :5]) == list(range(5))
    assert len(set(offsets[2])) == 8 and offsets[2].max() < 12
    x = rng.normal(size=(1, 8))
    mask = np.arange(8)[None] < 5
    loss, error = rrd.weighted_bag_loss(jnp.asarray(x), jnp.ones((1, 8)), jnp.asarray(mask),
                                        jnp.asarray([0.4]), jnp.zeros(1), True)
    assert float(loss) == float(error)  # coefficient 1 − K_eff/|B| = 0
    assert float(error) == pytest.approx((x[0, :5].mean() - 0.4) ** 2, rel=1e-5)


def test_the_correction_is_the_scaled_sample_variance_and_vanishes_on_equal_draws():
    rng = np.random.default_rng(3)
    x, coef = rng.normal(size=(4, 6)), rng.uniform(0, 1, 4)
    loss, plain = rrd.weighted_bag_loss(jnp.asarray(x), jnp.ones((4, 6)), jnp.ones((4, 6), bool),
                                        jnp.zeros(4), jnp.asarray(coef), True)
    expected = (coef * x.var(1, ddof=1) / 6).mean()
    assert float(plain) - float(loss) == pytest.approx(expected, rel=1e-4)
    flat = np.full((4, 6), 0.7)
    loss, plain = rrd.weighted_bag_loss(jnp.asarray(flat), jnp.ones((4, 6)), jnp.ones((4, 6), bool),
                                        jnp.zeros(4), jnp.asarray(coef), True)
    assert float(loss) == pytest.approx(float(plain), abs=1e-7)


def test_every_exact_decomposition_is_a_zero_of_the_expected_unbiased_loss():
    with jax.enable_x64(True):
        n, k, big_r = 6, 3, 3.0
        spiky = np.array([3.0, 0, 0, 0, 0, 0])
        mixed = np.array([1.0, -1, 2, 0.5, 0.5, 0])
        flat = np.full(n, big_r / n)
        for x in (spiky, mixed, flat):
            assert x.sum() == pytest.approx(big_r)
            unbiased, plain = subsets_loss(x, k, big_r / n)
            assert unbiased.mean() == pytest.approx(0.0, abs=1e-12)
            assert (plain.mean() > 1e-3) == (x is not flat)  # plain RRD wants x_t = R/n


def test_rrd_unbiased_is_rrd_with_the_correction_and_subset_draws():
    config = TrainConfig(method="rrd-unbiased")
    method = build_method(config, 3, 1)
    assert method.rrd.bias_correction and method.rrd.sampling == "subset"
    plain = build_method(TrainConfig(method="rrd"), 3, 1)
    assert not plain.rrd.bias_correction and plain.rrd.sampling == "code"
    assert isinstance(method, METHODS["rrd"])


# --------------------------------------------------------------------- diaster (§2.8)


def reset_cumsum(r: np.ndarray, restart: int) -> np.ndarray:
    """The outputs of an exactly additive S with its state reset before `restart`."""
    y = np.cumsum(r)
    y[restart:] = np.cumsum(r[restart:])
    return y


@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_diaster_step_targets_telescope_to_the_label(aggregate):
    rng = np.random.default_rng(0)
    bag_reward = parse_bag_reward(aggregate)
    length, padded = np.array([5, 9, 1]), 12
    y = rng.normal(size=(3, padded)).astype(np.float32)
    mask = np.arange(padded) < length[:, None]
    weight = np.where(mask, bag_reward.weights(0, np.broadcast_to(np.arange(padded), mask.shape)),
                      0).astype(np.float32)
    rho = rng.normal(size=3).astype(np.float32)
    d = np.asarray(dia.step_targets(jnp.asarray(y), jnp.asarray(length), jnp.asarray(weight),
                                    jnp.asarray(mask), jnp.asarray(rho)))
    np.testing.assert_allclose((weight * d).sum(1), rho, atol=1e-5)
    assert np.all(d[~mask] == 0)
    assert d[2, 0] == pytest.approx(rho[2])  # a one-step bag's target is its label


def test_an_additive_sub_trajectory_model_fits_every_cut_and_gives_the_step_rewards():
    rng = np.random.default_rng(1)
    n, padded = 7, 8
    r = rng.normal(size=n)
    rho = r.sum()
    ones = np.ones((1, padded), np.float32)
    for c in range(n):
        y = np.zeros((1, padded), np.float32)
        y[0, :n] = reset_cumsum(r, c + 1)
        loss = dia.cut_loss(jnp.asarray(y), jnp.asarray([c]), jnp.asarray([n]), jnp.asarray(ones),
                            jnp.asarray([rho], jnp.float32))
        assert float(loss) == pytest.approx(0.0, abs=1e-9)
    y = np.zeros((1, padded), np.float32)
    y[0, :n] = np.cumsum(r)
    mask = np.arange(padded)[None] < n
    d = dia.step_targets(jnp.asarray(y), jnp.asarray([n]), jnp.asarray(ones), jnp.asarray(mask),
                         jnp.asarray([rho], jnp.float32))
    np.testing.assert_allclose(np.asarray(d)[0, :n], r, atol=1e-5)


def test_diaster_discounted_cut_weights_the_suffix():
    g, n = 0.9, 6
    r = np.random.default_rng(2).normal(size=n)
    omega = g ** np.arange(n)
    rho = omega @ r
    c = 2
    y = np.zeros((1, 8), np.float32)  # S as the discounted sum from each stretch's first step
    y[0, : c + 1] = np.cumsum(omega[: c + 1] * r[: c + 1])
    y[0, c + 1 : n] = np.cumsum(omega[: n - c - 1] * r[c + 1 :])
    weight = np.zeros((1, 8), np.float32)
    weight[0, :n] = omega
    loss = dia.cut_loss(jnp.asarray(y), jnp.asarray([c]), jnp.asarray([n]), jnp.asarray(weight),
                        jnp.asarray([rho], jnp.float32))
    assert float(loss) == pytest.approx(0.0, abs=1e-9)


def test_the_suffix_is_the_model_on_the_suffix_alone_and_padding_never_enters():
    config = dia.DiasterConfig(gru_dim=16, hidden_dims=(16,), sample=False)
    learner = dia.DiasterLearner.create(jax.random.PRNGKey(0), 3, 2, config)
    rng = np.random.default_rng(0)
    n, padded, c = 6, 8, 2
    obs = rng.normal(size=(1, padded, 3)).astype(np.float32)
    action = rng.normal(size=(1, padded, 2)).astype(np.float32)
    mu, _ = learner.s_net.apply(learner.psi, obs, action, jnp.asarray([c + 1]))
    alone, _ = learner.s_net.apply(learner.psi, obs[:, c + 1 : n], action[:, c + 1 : n],
                                   jnp.asarray([-1]))
    np.testing.assert_allclose(np.asarray(mu)[0, n - 1], np.asarray(alone)[0, -1], atol=1e-5)
    batch = {"obs": obs, "action": action, "mask": np.arange(padded)[None] < n,
             "weight": (np.arange(padded)[None] < n).astype(np.float32),
             "label": np.array([4.0], np.float32), "length": np.array([n], np.int32)}
    other = {**batch, "obs": obs.copy(), "action": action.copy()}
    other["obs"][:, n:] = 99.0
    other["action"][:, n:] = -99.0
    key = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(np.asarray(dia.targets(learner, batch, key)),
                                  np.asarray(dia.targets(learner, other, key)))
    cuts = jnp.asarray([[1], [4], [5]], jnp.int32)
    a = dia.train_psi(learner, batch, cuts, key)[1]
    b = dia.train_psi(learner, other, cuts, key)[1]
    assert float(a) == float(b)


def test_a_cut_at_the_last_step_is_the_whole_bag_fit():
    y = jnp.asarray([[0.3, 1.1, 2.5, 7.0]])
    loss = dia.cut_loss(y, jnp.asarray([2]), jnp.asarray([3]), jnp.ones((1, 4)), jnp.asarray([2.0]))
    assert float(loss) == pytest.approx((2.5 - 2.0) ** 2)


def constant_buffer(length=10, episodes=30, reward=0.5, obs_dim=3, act_dim=1, spec="fixed:5",
                    bag_reward="sum"):
    """Episodes whose steps all have the same inputs and step reward, cut by `spec`."""
    from rlbr.bags import cut_episode

    buffer = ReplayBuffer(length * episodes, obs_dim, act_dim)
    rewards = np.full(length, reward)
    for episode in range(episodes):
        first = buffer.total
        for t in range(length):
            buffer.add(np.ones(obs_dim), np.zeros(act_dim), np.ones(obs_dim), reward, False,
                       t == length - 1, episode, t)
        for bag in cut_episode(spec, rewards, episode=episode, bag_reward=bag_reward):
            buffer.add_bag(first + bag.start, first + bag.end, bag.reward)
        buffer.mark_settled(buffer.total)
    return buffer


@pytest.mark.parametrize("aggregate", ["sum", "discounted:0.9"])
def test_diaster_learns_the_uniform_reward_of_constant_bags(aggregate):
    config = TrainConfig(method="diaster", bag_reward=aggregate, diaster=dia.DiasterConfig(
        gru_dim=16, hidden_dims=(32,), lr=3e-3, bags=16, psi_steps=20, phi_steps=200,
        phi_batch=80, sample=False))  # 16 bags of 5 steps: φ regresses on all of them
    method = build_method(config, 3, 1)
    buffer = constant_buffer(bag_reward=aggregate)
    rng = np.random.default_rng(0)
    for _ in range(5):
        method.fit(buffer, onthefly.settled_bags(buffer), rng)
    predicted = method.predict(buffer, 0, buffer.total)
    np.testing.assert_allclose(predicted, 0.5, atol=0.02)  # κ·ρ/n back in step units


# --------------------------------------------------------------------- lrr (§3.8, §4.4)


def nll(mu, logvar, label, weight=None):
    mu, logvar = jnp.asarray(mu), jnp.asarray(logvar)
    weight = jnp.ones_like(mu) if weight is None else jnp.asarray(weight)
    return lrr.loo_nll(mu, logvar, weight, jnp.ones(mu.shape, bool), jnp.asarray(label))


def test_fixed_sigma_lrr_is_least_squares_on_the_bag_sum():
    rng = np.random.default_rng(0)
    mu, big_r = rng.normal(size=7).astype(np.float32), np.float32(2.0)
    zero = jnp.zeros(7)
    loss, delta = nll(mu, zero, big_r)
    assert float(delta) == pytest.approx(big_r - mu.sum(), rel=1e-6)
    assert float(loss) == pytest.approx(7 / 2 * float(delta) ** 2 + 7 * lrr.HALF_LOG_2PI, rel=1e-5)
    grad = jax.grad(lambda m: nll(m, zero, big_r)[0])(jnp.asarray(mu))
    grad_ls = jax.grad(lambda m: 0.5 * jnp.square(big_r - m.sum()))(jnp.asarray(mu))
    np.testing.assert_allclose(grad, grad_ls, atol=1e-6)


def test_each_variance_is_driven_to_the_squared_bag_residual():
    rng = np.random.default_rng(1)
    mu, big_r = rng.normal(size=5), 1.0
    delta = big_r - mu.sum()
    logvar = jnp.full(5, np.log(delta**2))
    grad = jax.grad(lambda lv: nll(mu, lv, big_r)[0])(logvar)
    np.testing.assert_allclose(grad, 0.0, atol=1e-5)
    off = jax.grad(lambda lv: nll(mu, lv, big_r)[0])(logvar + 1.0)
    assert np.all(np.asarray(off) > 0)  # too wide: the loss wants it narrower


def test_lrr_loss_is_permutation_invariant_and_finite_on_an_exact_fit():
    rng = np.random.default_rng(2)
    mu, logvar = rng.normal(size=6), rng.normal(size=6)
    perm = rng.permutation(6)
    assert float(nll(mu, logvar, 1.5)[0]) == pytest.approx(float(nll(mu[perm], logvar[perm], 1.5)[0]),
                                                           rel=1e-6)
    clamped = lrr.soft_clamp(jnp.asarray([-1e3, 0.0, 1e3]), -10.0, 10.0)
    assert float(clamped.min()) >= -10.0 and float(clamped.max()) <= 10.0 + 1e-3
    exact, delta = nll(mu, jnp.full(6, float(clamped[0])), float(mu.sum()))
    assert float(delta) == pytest.approx(0.0, abs=1e-5)
    assert np.isfinite(float(exact)) and float(exact) >= 6 * (-5.0 + lrr.HALF_LOG_2PI) - 1e-3


def test_a_one_step_bag_is_gaussian_regression_of_its_label():
    mu, logvar, big_r = 0.3, -0.4, 1.2
    loss, _ = nll([mu], [logvar], big_r)
    expected = -stats.norm.logpdf(big_r, mu, math.exp(logvar / 2))
    assert float(loss) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("aggregate", AGGREGATES + ["max"])
def test_the_constant_share_minimises_the_loss_of_a_constant_bag(aggregate):
    bag_reward = parse_bag_reward(aggregate)
    n, c = 6, 0.7
    big_r = bag_reward.aggregate(np.full(n, c))
    assert bag_reward.constant(big_r, n) == pytest.approx(c)
    if not bag_reward.linear:
        return
    label = float(bag_reward.label_scale(n) * big_r)
    weight = bag_reward.weights(n)
    grad = jax.grad(lambda m: nll(m, jnp.zeros(n), label, weight)[0])(jnp.full(n, c))
    np.testing.assert_allclose(grad, 0.0, atol=1e-5)
    loss, _ = rrd.weighted_bag_loss(jnp.full((1, n), c), jnp.asarray(weight[None]),
                                    jnp.ones((1, n), bool), jnp.asarray([label / n]), jnp.zeros(1),
                                    True)
    assert float(loss) == pytest.approx(0.0, abs=1e-10)


def test_mean_labels_are_sum_labels_times_the_bag_length():
    """§4.4.2: every L-method reads a mean label R as the sum label n·R (same batches)."""
    spec = "range:3-9"
    as_sum = constant_buffer(spec=spec, bag_reward="sum", reward=0.3)
    as_mean = constant_buffer(spec=spec, bag_reward="mean", reward=0.3)
    pick = np.arange(len(as_sum.bags().id))
    a = onthefly.whole_bags(as_sum, as_sum.bags(), pick, (len(pick),))
    b = onthefly.whole_bags(as_mean, as_mean.bags(), pick, (len(pick),), parse_bag_reward("mean"))
    np.testing.assert_allclose(a["label"], b["label"], rtol=1e-6)
    np.testing.assert_array_equal(a["weight"], b["weight"])
    rng_a, rng_b = np.random.default_rng(0), np.random.default_rng(0)
    x = rrd.sample_bags(as_sum, as_sum.bags(), rng_a, (20,), 4, True, "subset")
    y = rrd.sample_bags(as_mean, as_mean.bags(), rng_b, (20,), 4, True, "subset",
                        parse_bag_reward("mean"))
    np.testing.assert_allclose(x["target"], y["target"], rtol=1e-6)


def test_lrr_learns_the_uniform_reward_of_constant_bags_and_reports_a_std():
    config = TrainConfig(method="lrr", lrr=lrr.LRRConfig(hidden_dims=(32,), lr=3e-3))
    method = build_method(config, 3, 1)
    buffer = constant_buffer()
    method.fit(buffer, onthefly.settled_bags(buffer), np.random.default_rng(0), 400)
    mean, std = method.predict(buffer, 0, buffer.total), method.predict_std(buffer, 0, buffer.total)
    np.testing.assert_allclose(mean, 0.5, atol=0.02)
    assert std.shape == mean.shape and np.all(std > 0)


# --------------------------------------------------------------------- end to end

TINY = ["--env", "Pendulum-v1", "--bags", "fixed:50", "--steps", "600", "--start-steps", "300",
        "--update-every", "50", "--eval-every", "600", "--eval-episodes", "1", "--log-every", "300",
        "--sac.hidden-dims", "32", "32", "--sac.batch-size", "64", "--no-progress"]
SMALL = {"lrr": ["--lrr.hidden-dims", "32", "32"],
         "diaster": ["--diaster.gru-dim", "16", "--diaster.hidden-dims", "32", "--diaster.interval",
                     "100", "--diaster.psi-steps", "5", "--diaster.phi-steps", "5"],
         "rrd-unbiased": ["--rrd.hidden-dims", "32", "32"]}


@pytest.mark.slow  # test_train.py's every-method test trains these through the loop too
@pytest.mark.parametrize("method", ["rrd-unbiased", "diaster", "lrr"])
def test_trains_end_to_end(method, tmp_path):
    assert main(["train", "--method", method, "--out", str(tmp_path), *TINY, *SMALL[method]]) == 0
    run = tmp_path / "Pendulum-v1" / "fixed_50" / method / "seed0"
    assert (run / "summary.json").exists()
    rows = (run / "train.csv").read_text().splitlines()
    assert len(rows) == 3 and "nan" not in rows[-1]


def test_train_help_lists_every_method(capsys):
    assert main(["train", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    for name in METHODS:
        assert f" {name}," in text or f" {name} (" in text, name


@pytest.mark.slow  # about 100 s on a busy core; the end-to-end run above covers the loop
def test_diaster_resumes_exactly(tmp_path, monkeypatch):
    config = dia.DiasterConfig(gru_dim=8, hidden_dims=(16,), interval=100, bags=4, psi_steps=3,
                               phi_steps=3)
    assert_resumes_exactly(tmp_path, monkeypatch, method="diaster", diaster=config)


def test_lrr_resumes_exactly(tmp_path, monkeypatch):
    config = lrr.LRRConfig(hidden_dims=(16,))
    assert_resumes_exactly(tmp_path, monkeypatch, method="lrr", bag_reward="mean", lrr=config)
