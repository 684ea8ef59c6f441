"""RRD: bag sampling, a loss that reads only bag rewards, learning a known reward, SAC on r̂ on
the fly, the schedule, the bias-corrected loss and checkpoint round-trips.

Every test uses one tiny reward model (TINY) and one small SAC, so they share compilations."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from rlbr.agents import sac
from rlbr.bags import BagCutter, parse_bags
from rlbr.buffer import DeviceMirror, ReplayBuffer
from rlbr.errors import RlbrError
from rlbr.methods import RunFacts, diagnostics, onthefly, rrd
from rlbr.methods.rrd import RRD, RRDConfig

OBS, ACT = 4, 2
TINY = RRDConfig(hidden_dims=(32, 32), lr=1e-3, sample_size=8, scan_steps=50,
                 recovery_every=1000, recovery_steps=1000)
SMALL_SAC = sac.SACConfig(hidden_dims=(32, 32), batch_size=64)
WEIGHTS = np.array([1.0, -0.5, 0.3, 0.0])


def make(seed=0, update_every=50, updates_per_step=1.0, config=TINY, reward_norm="none"):
    run = RunFacts(seed=seed, update_every=update_every, updates_per_step=updates_per_step,
                   reward_norm=reward_norm)
    return RRD(config, run, OBS, ACT)


def fill(episodes=40, length=50, spec="fixed:10", bag_scale=1.0, seed=0):
    """Episodes of i.i.d. states and actions whose step reward is WEIGHTS·s, stored as the
    training loop stores them (bags as they close, settled as the cutter says); bag rewards are
    bag_scale x the true bag sums."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(episodes * length, OBS, ACT)
    spec = parse_bags(spec)
    for episode in range(episodes):
        cutter, start = BagCutter(spec, seed, episode), buf.total
        for t in range(length):
            obs, action = rng.normal(size=OBS), rng.uniform(-1, 1, ACT)
            r, last = float(WEIGHTS @ obs), t == length - 1
            buf.add(obs, action, rng.normal(size=OBS), r, False, last, episode, t)
            for bag in cutter.step(r, last):
                buf.add_bag(start + bag.start, start + bag.end, bag_scale * bag.reward)
            buf.mark_settled(start + cutter.settled)
    return buf


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def key(i):
    return jax.random.PRNGKey(i)


# --------------------------------------------------------------------- sampling and the loss


BAGS = [(0, 1, 2.0), (3, 10, 16.0), (8, 15, 24.0), (16, 19, 16.0)]


def hand_buffer():
    """One episode of 30 steps whose obs[0] is the step's index; bags [0,1], gap 2, [3,10] and
    [8,15] overlapping, [16,19] and [20,29], the last not settled. R(B)/|B| = 1, 2, 3, 4, 10
    names the bag."""
    buf = ReplayBuffer(30, OBS, ACT)
    for t in range(30):
        obs = np.full(OBS, float(t))
        buf.add(obs, np.zeros(ACT), obs + 1, 0.0, False, t == 29, 0, t)
    for start, end, reward in BAGS + [(20, 29, 100.0)]:
        buf.add_bag(start, end, reward)
    buf.mark_settled(25)
    return buf



@pytest.mark.parametrize("length_weighted", [True, False])
def test_sample_bags_draws_settled_bags_and_steps_inside_them(length_weighted):
    buf = hand_buffer()
    table = onthefly.settled_bags(buf)
    assert list(table.start) == [0, 3, 8, 16]  # [20, 29] ends after settled: never a target
    k, n = 4, 8000
    batch = rrd.sample_bags(buf, table, np.random.default_rng(0), (n // 4, 4), k, length_weighted)
    assert batch["obs"].shape == (n // 4, 4, k, OBS) and batch["target"].shape == (n // 4, 4)
    idx = batch["obs"][..., 0].reshape(n, k).astype(int)
    which = batch["target"].ravel().astype(int) - 1
    start, end = np.array(BAGS)[:, 0][which, None], np.array(BAGS)[:, 1][which, None]
    assert ((idx >= start) & (idx <= end)).all()
    lengths = np.array([2, 8, 8, 4])
    # K > |B| draws i.i.d. (repeats), K <= |B| draws k distinct steps.
    distinct = np.array([len(set(row)) for row in idx])
    assert (distinct[which != 0] == k).all() and (distinct[which == 0] < k).any()
    np.testing.assert_allclose(batch["var_coef"].ravel(),
                               np.where(k <= lengths, 1 - k / lengths, 1.0)[which])
    share = np.bincount(which, minlength=4) / n
    expected = lengths / lengths.sum() if length_weighted else np.full(4, 0.25)
    np.testing.assert_allclose(share, expected, atol=0.02)
    # Within bag [3, 10], every step is equally likely: k/|B| = 1/2 per draw.
    steps = idx[which == 1]
    np.testing.assert_allclose(np.bincount(steps.ravel(), minlength=11)[3:] / len(steps), 0.5,
                               atol=0.04)


def test_loss_reads_only_bag_rewards():
    """The hidden step reward never enters training: scrambling it leaves every update the same;
    scaling the bag rewards does not."""
    buf = fill(episodes=10)
    hidden = copy.deepcopy(buf)
    hidden.step_reward[:] = np.random.default_rng(1).normal(size=buf.capacity) * 100
    scaled = fill(episodes=10, bag_scale=2.0)
    table = onthefly.settled_bags(buf)
    batch = rrd.sample_bags(buf, table, np.random.default_rng(0), (4,), 8, True)
    again = rrd.sample_bags(hidden, onthefly.settled_bags(hidden), np.random.default_rng(0), (4,),
                            8, True)
    assert leaves_equal(batch, again)
    learner = make().learner
    grad = jax.grad(lambda p, b: rrd.loss_fn(p, learner, b)[0])
    assert leaves_equal(grad(learner.params, batch), grad(learner.params, again))

    runs = {}
    for name, b in [("buf", buf), ("hidden", hidden), ("scaled", scaled)]:
        method = make()
        metrics = method.update(b, key(3), env_step=500)
        runs[name] = method.learner, metrics["rrd_loss"]
    assert leaves_equal(runs["buf"], runs["hidden"])
    assert not leaves_equal(runs["buf"][0].params, runs["scaled"][0].params)


def test_bias_correction_follows_the_formula():
    # Two bags of K = 4 draws: |B| = 8 (distinct draws, coef 1 - 4/8) and |B| = 2 (i.i.d., 1).
    predicted = jnp.array([[1.0, 2.0, 3.0, 6.0], [0.0, 4.0, 0.0, 4.0]])
    target = jnp.array([2.0, 1.0])
    coef = jnp.asarray(rrd.variance_coef(np.array([8, 2]), 4))
    np.testing.assert_allclose(coef, [0.5, 1.0])
    # Squared errors (3 - 2)^2 = 1 and (2 - 1)^2 = 1; sample variances 14/3 and 16/3;
    # corrections 0.5 * 14/3 / 4 = 7/12 and 1 * 16/3 / 4 = 4/3; loss = 1 - (7/12 + 4/3) / 2.
    loss, error = rrd.bag_loss(predicted, target, coef, bias_correction=True)
    assert float(error) == pytest.approx(1.0)
    assert float(loss) == pytest.approx(1 / 24, abs=1e-6)
    assert float(rrd.bag_loss(predicted, target, coef, bias_correction=False)[0]) == 1.0

    # The same through the network, on sampled bags of a real buffer.
    buf = fill(episodes=4)
    batch = rrd.sample_bags(buf, onthefly.settled_bags(buf), np.random.default_rng(0), (6,), 8,
                            True)
    plain = make().learner
    corrected = plain.replace(config=dataclasses.replace(TINY, bias_correction=True))
    r = np.asarray(onthefly.predict(plain, batch["obs"], batch["action"], batch["next_obs"]),
                   np.float64)
    expected = np.mean((r.mean(-1) - batch["target"]) ** 2)
    expected_corrected = expected - np.mean(batch["var_coef"] * r.var(-1, ddof=1) / 8)
    assert float(rrd.loss_fn(plain.params, plain, batch)[0]) == pytest.approx(expected, rel=1e-5)
    assert float(rrd.loss_fn(corrected.params, corrected, batch)[0]) == pytest.approx(
        expected_corrected, rel=1e-5)
    with pytest.raises(RlbrError, match="sample_size"):
        make(config=dataclasses.replace(TINY, bias_correction=True, sample_size=1))


# --------------------------------------------------------------------- learning and the schedule


def test_learns_a_linear_reward():
    """Reward WEIGHTS·s, bags of 10, K = 8: after 4000 steps r̂ correlates with it (measured:
    r = 0.98, where the uniform share R(B)/|B| gets 0.33) and the bag sums miss the bag rewards
    by 0.66 on average (mean |R(B)| = 3.1; 0.56-0.73 over 4 seeds)."""
    buf = fill(episodes=60)
    method = make(update_every=500)
    for i in range(8):
        method.update(buf, key(i), env_step=500 * (i + 1))
    assert int(method.learner.step) == 4000
    idx = np.arange(buf.oldest, buf.settled)
    truth = buf.step_reward[buf.rows(idx)]
    table = onthefly.settled_bags(buf)
    result = diagnostics.recovery(onthefly.predict_steps(method.learner, buf, idx), truth, table,
                                  buf.oldest)
    length = table.end - table.start + 1
    uniform = np.repeat(table.reward / length, length)
    print(result, "uniform r =", diagnostics.pearson(uniform, truth))
    assert result["recovery_pearson"] > 0.8
    assert diagnostics.pearson(uniform, truth) < 0.5
    assert result["recovery_bag_error"] < 0.25 * np.abs(table.reward).mean()


def test_schedule_steps_and_diagnostics():
    # As many reward steps as SAC updates in a burst, times the ratio.
    config = dataclasses.replace(TINY, updates_per_agent_update=2.0)
    assert make(update_every=30, updates_per_step=0.5, config=config).steps_per_update == 30
    method = make(update_every=100)  # 100 steps a burst: 2 scans of 50
    empty = ReplayBuffer(10, OBS, ACT)
    empty.add(np.zeros(OBS), np.zeros(ACT), np.zeros(OBS), 0.0, False, False, 0, 0)
    assert method.update(empty, key(0), env_step=1) == {}  # no settled bag yet
    assert int(method.learner.step) == 0
    buf = fill(episodes=10)
    first = method.update(buf, key(1), env_step=100)
    assert int(method.learner.step) == 100
    assert set(first) == {"rrd_loss", *diagnostics.RECOVERY_METRICS}
    # The diagnostic scores the latest recovery_steps = 1000 settled steps.
    idx = np.arange(buf.settled - 1000, buf.settled)
    expected = diagnostics.recovery(onthefly.predict_steps(method.learner, buf, idx),
                                    buf.step_reward[buf.rows(idx)], onthefly.settled_bags(buf),
                                    idx[0])
    assert first["recovery_pearson"] == pytest.approx(expected["recovery_pearson"])
    assert first["recovery_bag_error"] == pytest.approx(expected["recovery_bag_error"])
    second = method.update(buf, key(2), env_step=100 + 999)  # diagnostic not yet due
    assert second["recovery_pearson"] == first["recovery_pearson"]
    assert second["rrd_loss"] != first["rrd_loss"]
    third = method.update(buf, key(3), env_step=100 + 1000)
    assert third["recovery_pearson"] != first["recovery_pearson"]
    assert int(method.learner.step) == 300


# --------------------------------------------------------------------- SAC on r̂


def test_sac_trains_on_r_hat_on_the_fly():
    """update_sac equals sac.update on a mirror whose reward column holds r̂, and differs from
    sac.update on the buffer's own (unused, zero) reward column."""
    buf = fill(episodes=8)
    method = make()
    method.update(buf, key(0), env_step=100)
    mirror = DeviceMirror(buf)
    agent = sac.SAC.create(key(1), OBS, ACT, SMALL_SAC)
    ours, metrics = method.update_agent(agent, mirror, buf, 20)
    idx = np.arange(buf.capacity)
    r_hat = onthefly.predict_steps(method.learner, buf, idx)
    relabelled = dict(mirror.arrays, reward=jnp.asarray(r_hat))
    reference, ref_metrics = sac.update(agent, relabelled, mirror.oldest, mirror.settled,
                                        mirror.capacity, 20)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    for name in sac.METRIC_NAMES:
        assert float(metrics[name]) == pytest.approx(float(ref_metrics[name]), rel=1e-4, abs=1e-5)
    _, plain = sac.update(agent, mirror.arrays, mirror.oldest, mirror.settled, mirror.capacity, 20)
    assert abs(float(plain["critic_loss"]) - float(metrics["critic_loss"])) > 1e-2


def test_bag_rate_norm_maps_r_hat_as_sac_samples_it():
    """With --reward-norm bag-rate, SAC sees (r̂ - m) / (M - m) for the extrema of R(B)/|B|."""
    buf = fill(episodes=8)
    method = make(reward_norm="bag-rate")
    method.receive(buf, buf.bags(), 0, buf.settled)
    method.update(buf, key(0), env_step=100)
    bags = buf.bags()
    rates = bags.reward / (bags.end - bags.start + 1)
    scale, shift = method.reward_affine()
    assert scale == pytest.approx(1 / np.ptp(rates)) and shift == pytest.approx(-rates.min() * scale)
    mirror = DeviceMirror(buf)
    agent = sac.SAC.create(key(1), OBS, ACT, SMALL_SAC)
    ours, _ = method.update_agent(agent, mirror, buf, 20)
    r_hat = onthefly.predict_steps(method.learner, buf, np.arange(buf.capacity))
    mapped = dict(mirror.arrays, reward=jnp.asarray(scale * r_hat + shift, jnp.float32))
    reference, _ = sac.update(agent, mapped, mirror.oldest, mirror.settled, mirror.capacity, 20)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------- checkpoints


def test_state_dict_round_trip_continues_exactly():
    buf = fill(episodes=8)
    mirror = DeviceMirror(buf)
    agent = sac.SAC.create(key(1), OBS, ACT, SMALL_SAC)
    a = make()
    a.update(buf, key(0), env_step=100)
    # Through msgpack, as the run checkpoint stores it.
    state = serialization.msgpack_restore(serialization.msgpack_serialize(
        jax.device_get(a.state_dict())))
    b = make(seed=1)
    assert not leaves_equal(a.learner.params, b.learner.params)
    b.load_state_dict(state)
    assert leaves_equal(a.learner, b.learner)
    for env_step in (600, 1100):  # the second is when the next diagnostic is due
        ma, mb = a.update(buf, key(env_step), env_step), b.update(buf, key(env_step), env_step)
        np.testing.assert_equal(ma, mb)
        assert leaves_equal(a.learner, b.learner)
    assert leaves_equal(a.update_agent(agent, mirror, buf, 20),
                        b.update_agent(agent, mirror, buf, 20))
