"""The methods without a learned reward model label the buffer as specified."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlbr.agents import sac
from rlbr.bags import cut_episode
from rlbr.buffer import DeviceMirror, ReplayBuffer
from rlbr.train.config import TrainConfig, build_method
from resume_check import assert_resumes_exactly


def filled(spec: str, lengths=(37, 52, 41), seed=0):
    """A buffer holding episodes of random step rewards, cut into bags by `spec`."""
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(500, 3, 1)
    for episode, n in enumerate(lengths):
        rewards = rng.normal(size=n).astype(np.float32)
        first = buffer.total
        for t, r in enumerate(rewards):
            buffer.add(np.zeros(3), np.zeros(1), np.zeros(3), r, False, t == n - 1, episode, t)
        for bag in cut_episode(spec, rewards.astype(np.float64), seed=seed, episode=episode):
            buffer.add_bag(first + bag.start, first + bag.end, bag.reward)
        buffer.mark_settled(buffer.total)
    return buffer


def labelled(method: str, spec: str, chunks: int = 3, reward_norm: str = "none"):
    """Hand the buffer's bags over as the loop does: new bags in several calls, in id order."""
    buffer = filled(spec)
    config = TrainConfig(method=method, bags=spec, reward_norm=reward_norm,
                         sac=sac.SACConfig(hidden_dims=(32, 32), batch_size=32))
    m = build_method(config, 3, 1)
    cuts = np.linspace(0, buffer.bags_total, chunks + 1).astype(int)
    steps = np.linspace(0, buffer.total, chunks + 1).astype(int)
    for i in range(chunks):
        m.receive(buffer, buffer.bags(cuts[i], cuts[i + 1]), steps[i], steps[i + 1])
    return buffer, m


def per_bag_sums(buffer):
    bags = buffer.bags()
    idx, segment = buffer.bag_steps(bags.id)
    return bags, np.bincount(segment, weights=buffer.reward[buffer.rows(idx)], minlength=len(bags.id))


@pytest.mark.parametrize("spec", ["fixed:7", "range:3-15", "traj", "dense"])
def test_uniform_rewards_sum_to_each_bag(spec):
    buffer, _ = labelled("uniform", spec)
    bags, sums = per_bag_sums(buffer)
    np.testing.assert_allclose(sums, bags.reward, rtol=1e-5, atol=1e-5)
    for start, end in zip(bags.start, bags.end):  # and each step holds the same share
        assert np.ptp(buffer.reward[buffer.rows(np.arange(start, end + 1))]) < 1e-6


def test_uniform_with_overlaps_and_gaps():
    buffer, _ = labelled("uniform", "arbitrary:4-9:-3..3")
    bags = buffer.bags()
    assert (buffer.bag_count == 2).any() and (buffer.bag_count[: buffer.total] == 0).any()
    shares = np.zeros(buffer.total)
    for start, end, reward in zip(bags.start, bags.end, bags.reward):
        shares[start : end + 1] += reward / (end - start + 1)
    np.testing.assert_allclose(buffer.reward[: buffer.total], shares, rtol=1e-5, atol=1e-5)
    # every bag's reward is redistributed once in total
    np.testing.assert_allclose(buffer.reward[: buffer.total].sum(), bags.reward.sum(), rtol=1e-4)


def test_sac_puts_the_bag_reward_on_the_last_step():
    buffer, _ = labelled("sac", "arbitrary:4-9:-3..3")
    bags = buffer.bags()
    expected = np.zeros(buffer.total)
    np.add.at(expected, bags.end, bags.reward)  # bags cut together at an episode end add up
    np.testing.assert_allclose(buffer.reward[: buffer.total], expected, rtol=1e-6, atol=1e-6)


def test_oracle_sees_the_hidden_step_reward_everywhere():
    buffer, _ = labelled("oracle", "arbitrary:4-9:2..5")  # gap steps included
    np.testing.assert_array_equal(buffer.reward[: buffer.total], buffer.step_reward[: buffer.total])


def test_ircr_labels_and_normalises_as_the_authors():
    buffer, method = labelled("ircr", "arbitrary:4-9:-3..3")
    bags = buffer.bags()
    expected = np.zeros(buffer.total)
    for start, end, reward in zip(bags.start[::-1], bags.end[::-1], bags.reward[::-1]):
        expected[start : end + 1] = reward  # written last-to-first: the earlier bag wins
    np.testing.assert_allclose(buffer.reward[: buffer.total], expected, rtol=1e-6)
    scale, shift = method.reward_affine()
    normalised = scale * bags.reward + shift
    assert normalised.min() == pytest.approx(0.0, abs=1e-6)
    assert normalised.max() == pytest.approx(1.0, abs=1e-6)
    state = method.state_dict()
    fresh = build_method(TrainConfig(method="ircr"), 3, 1)
    fresh.load_state_dict(state)
    assert fresh.reward_affine() == method.reward_affine()


@pytest.mark.parametrize("method", ["oracle", "uniform"])
def test_bag_rate_norm_maps_the_bag_rates_onto_0_1_and_keeps_the_labels(method):
    """--reward-norm bag-rate changes only what SAC sees: the labels stay the method's, and the
    map takes the lowest and highest R(B)/|B| received (in several calls) to 0 and 1."""
    spec = "arbitrary:4-9:-3..3"
    plain, _ = labelled(method, spec)
    buffer, normed = labelled(method, spec, reward_norm="bag-rate")
    np.testing.assert_array_equal(buffer.reward, plain.reward)
    bags = buffer.bags()
    rates = bags.reward / (bags.end - bags.start + 1)
    scale, shift = normed.reward_affine()
    assert (scale * rates + shift).min() == pytest.approx(0.0, abs=1e-6)
    assert (scale * rates + shift).max() == pytest.approx(1.0, abs=1e-6)
    assert labelled(method, spec)[1].reward_affine() == (1.0, 0.0)  # off by default
    fresh = build_method(TrainConfig(method=method, reward_norm="bag-rate"), 3, 1)
    assert fresh.reward_affine() == (1.0, 0.0)  # the identity until a bag closes


def test_bag_rate_norm_is_what_sac_trains_on():
    """The agent's update samples the mapped labels: it equals sac.update on a reward column
    that holds them, and differs from the update on the raw labels."""
    buffer, method = labelled("uniform", "range:3-15", reward_norm="bag-rate")
    scale, shift = method.reward_affine()
    assert (scale, shift) != (1.0, 0.0)
    mirror = DeviceMirror(buffer)
    agent = method.create_agent(jax.random.PRNGKey(0))
    ours, metrics = method.update_agent(agent, mirror, buffer, 10)
    mapped = dict(mirror.arrays, reward=jnp.float32(scale) * mirror.reward + jnp.float32(shift))
    reference, _ = sac.update(agent, mapped, mirror.oldest, mirror.settled, mirror.capacity, 10)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    _, raw = sac.update(agent, mirror.arrays, mirror.oldest, mirror.settled, mirror.capacity, 10)
    assert abs(float(raw["critic_loss"]) - float(metrics["critic_loss"])) > 1e-3


def test_bag_rate_norm_resumes_exactly(tmp_path, monkeypatch):
    """The map's extrema are in the checkpoint: a run stopped and resumed logs what a whole run
    logs (without them the resumed map would start again from the bags after the stop)."""
    assert_resumes_exactly(tmp_path, monkeypatch, method="uniform", reward_norm="bag-rate")
