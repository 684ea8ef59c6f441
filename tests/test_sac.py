"""SAC: determinism, the reward scale, the squashed-Gaussian density, replay-window sampling,
truncation bootstrapping, serialisation, and learning Pendulum-v1 from dense rewards."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from rlbr.agents import SAC, SACConfig, q_values, update
from rlbr.agents.networks import sample_tanh_normal

# The small tests share one config, capacity and burst length, so they share one compilation.
SMALL = SACConfig(hidden_dims=(32, 32), batch_size=64)
CAPACITY, BURST = 200, 20


def random_data(capacity=CAPACITY, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "obs": jnp.asarray(rng.normal(size=(capacity, obs_dim)), jnp.float32),
        "action": jnp.asarray(rng.uniform(-1, 1, (capacity, act_dim)), jnp.float32),
        "reward": jnp.asarray(rng.normal(size=capacity), jnp.float32),
        "next_obs": jnp.asarray(rng.normal(size=(capacity, obs_dim)), jnp.float32),
        "discount": jnp.asarray(rng.uniform(size=capacity) > 0.1, jnp.float32),
    }


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        x.dtype == y.dtype and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)
    )


def test_update_is_deterministic():
    data = random_data()
    burst = lambda agent: update(agent, data, 0, CAPACITY, CAPACITY, BURST)[0]
    first = burst(SAC.create(jax.random.PRNGKey(0), 3, 2, SMALL))
    again = burst(SAC.create(jax.random.PRNGKey(0), 3, 2, SMALL))
    other = burst(SAC.create(jax.random.PRNGKey(1), 3, 2, SMALL))
    assert int(first.step) == BURST
    assert leaves_equal(first, again)
    assert not leaves_equal(first.actor_params, other.actor_params)


def test_reward_scale_is_a_scaled_reward():
    """--sac.reward-scale c on rewards r trains exactly as c * r with no scale."""
    data = random_data()
    scaled_data = {**data, "reward": 4.0 * data["reward"]}
    key = jax.random.PRNGKey(0)
    scaled = update(SAC.create(key, 3, 2, dataclasses.replace(SMALL, reward_scale=4.0)), data, 0,
                    CAPACITY, CAPACITY, BURST)[0]
    by_hand = update(SAC.create(key, 3, 2, SMALL), scaled_data, 0, CAPACITY, CAPACITY, BURST)[0]
    unscaled = update(SAC.create(key, 3, 2, SMALL), data, 0, CAPACITY, CAPACITY, BURST)[0]
    close = lambda a, b: all(np.allclose(x, y, rtol=1e-5, atol=1e-6)
                             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert close(scaled.critic_params, by_hand.critic_params)
    assert close(scaled.actor_params, by_hand.actor_params)
    assert not close(scaled.critic_params, unscaled.critic_params)


def test_tanh_normal_log_prob():
    mean = jnp.array([[0.3, -1.2], [2.0, 0.0]])
    log_std = jnp.array([[-0.5, 0.2], [0.0, -2.0]])
    key = jax.random.PRNGKey(3)
    action, log_prob = sample_tanh_normal(mean, log_std, key)
    u = np.asarray(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), np.float64)
    std = np.exp(np.asarray(log_std, np.float64))
    gauss = -0.5 * ((u - np.asarray(mean)) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    expected = (gauss - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    np.testing.assert_allclose(action, np.tanh(u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-4, atol=1e-4)
    # Saturated tanh: 1 - tanh^2 rounds to 0 in float32, the stable form does not.
    _, saturated = sample_tanh_normal(jnp.full((1, 2), 30.0), jnp.full((1, 2), -10.0), key)
    assert np.isfinite(saturated).all() and saturated[0] > 100


def test_update_samples_only_the_window():
    data = random_data()
    # Rows outside the wrapped window [190, 210) = {190..199, 0..9} are poisoned.
    outside = np.ones(CAPACITY, bool)
    outside[190:] = outside[:10] = False
    data["reward"] = jnp.where(outside, jnp.nan, data["reward"])
    agent = SAC.create(jax.random.PRNGKey(0), 3, 2, SMALL)
    agent, metrics = update(agent, data, 190, 210, CAPACITY, BURST)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(agent.critic_params))
    assert all(np.isfinite(float(v)) for v in metrics.values())


def constant_reward_q(truncation_discount):
    """Mean Q after training on a single-state env with reward 1 and a 50-step time limit."""
    episodes, limit = 20, 50
    capacity = episodes * limit
    rng = np.random.default_rng(0)
    state = np.array([0.5, -0.2, 0.1], np.float32)
    discount = np.ones(capacity, np.float32)
    discount[limit - 1 :: limit] = truncation_discount
    data = {
        "obs": jnp.broadcast_to(state, (capacity, 3)),
        "action": jnp.asarray(rng.uniform(-1, 1, (capacity, 1)), jnp.float32),
        "reward": jnp.ones(capacity, jnp.float32),
        "next_obs": jnp.broadcast_to(state, (capacity, 3)),
        "discount": jnp.asarray(discount),
    }
    # A large tau makes the value iteration converge within the burst; no entropy in the target,
    # so the fixed point is known exactly.
    config = SACConfig(
        hidden_dims=(64, 64), gamma=0.9, tau=0.05, critic_lr=1e-3, backup_entropy=False,
        batch_size=32)
    agent = SAC.create(jax.random.PRNGKey(0), 3, 1, config)
    agent, _ = update(agent, data, 0, capacity, capacity, 1000)
    return float(q_values(agent, data["obs"], data["action"]).mean())


def test_truncation_bootstraps():
    bootstrapped = constant_reward_q(truncation_discount=1.0)
    cut = constant_reward_q(truncation_discount=0.0)
    assert bootstrapped == pytest.approx(1 / (1 - 0.9), rel=0.05)  # r / (1 - gamma) = 10
    assert cut == pytest.approx(1 / (1 - 0.9 * 49 / 50), rel=0.05)  # ~8.47, as if terminated
    assert bootstrapped - cut > 1.0


def test_serialisation_round_trip():
    data = random_data()
    burst = lambda agent: update(agent, data, 0, CAPACITY, CAPACITY, BURST)[0]
    agent = burst(SAC.create(jax.random.PRNGKey(0), 3, 2, SMALL))
    template = SAC.create(jax.random.PRNGKey(7), 3, 2, SMALL)
    restored = serialization.from_bytes(template, serialization.to_bytes(agent))
    assert jax.tree.structure(restored) == jax.tree.structure(agent)
    assert leaves_equal(restored, agent)
    assert not leaves_equal(template, agent)
    # The restored agent carries on exactly as the original would.
    assert leaves_equal(burst(restored), burst(agent))


# Learning Pendulum-v1 with dense bags through the real training loop: tests/test_train.py.
