"""Our BiPaRS-MGL on SAC: the labels, the MGL loss, the weight learning to ignore a harmful shaping
reward (and to use a helpful one), and training through the loop with an exact resume."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlbr.agents.sac import SACConfig
from rlbr.buffer import ReplayBuffer
from rlbr.methods import RunFacts, shaping
from rlbr.methods.shaping import Shaping, ShapingAgent, ShapingConfig
from resume_check import assert_resumes_exactly

TINY_SHAPING = ShapingConfig(hidden_dims=(32, 32), upper_every=100, episodes=4)


def test_mgl_loss_is_the_double_sum():
    rng = np.random.default_rng(0)
    e, length, gamma = 3, 7, 0.9
    z, f, w = (rng.normal(size=(e, length)).astype(np.float32) for _ in range(3))
    mask = np.arange(length) < np.array([7, 4, 1])[:, None]
    expected = 0.0
    for k in range(e):
        for i in np.flatnonzero(mask[k]):
            tail = np.flatnonzero(mask[k] & (np.arange(length) >= i))
            expected -= w[k, i] * sum(gamma ** (t - i) * f[k, t] * z[k, t] for t in tail)
    loss = shaping.mgl_loss(jnp.asarray(z), jnp.asarray(f), jnp.asarray(w), jnp.asarray(mask),
                            gamma)
    assert np.isclose(float(loss), expected / mask.sum(), rtol=1e-5)


def _buffer(episode_lengths, capacity):
    buffer = ReplayBuffer(capacity, 1, 1)
    for episode, n in enumerate(episode_lengths):
        for t in range(n):
            buffer.add([0.0], [0.0], [0.0], 1.0, False, t == n - 1, episode, t)
    return buffer


def test_labels_are_the_bag_reward_at_its_end_and_its_uniform_share():
    method = Shaping(TINY_SHAPING, RunFacts(seed=0, sac=SACConfig(hidden_dims=(8,))), 1, 1)
    buffer = _buffer([10], capacity=16)
    for start, end, reward in [(0, 3, 4.0), (2, 5, 8.0), (8, 9, 1.0)]:  # overlap; gap 6..7
        buffer.add_bag(start, end, reward)
    method.label(buffer, buffer.bags(), 0, 10)
    r, f = method.rewards[:10, 0], method.rewards[:10, 1]
    np.testing.assert_allclose(r, [0, 0, 0, 4, 0, 8, 0, 0, 0, 1])
    np.testing.assert_allclose(f, [1, 1, 3, 3, 2, 2, 0, 0, 0.5, 0.5])
    # The ring wraps: the rows of new transitions start from zero, not from evicted labels.
    for t in range(10):
        buffer.add([0.0], [0.0], [0.0], 1.0, False, t == 9, 1, t)
    buffer.add_bag(12, 19, 16.0)
    method.label(buffer, buffer.bags(3, 4), 10, 20)
    rows = buffer.rows(np.arange(10, 20))
    np.testing.assert_allclose(method.rewards[rows, 0], [0] * 9 + [16])
    np.testing.assert_allclose(method.rewards[rows, 1], [0, 0] + [2] * 8)


def test_episode_windows_start_at_the_episode_and_stop_at_its_end():
    buffer = _buffer([5, 3, 6], capacity=14)
    buffer.mark_settled(12)  # the last episode is settled up to its 4th step
    rows, mask = shaping.episode_windows(buffer, np.random.default_rng(0), 64, 8)
    for row, real in zip(rows, mask):
        n = real.sum()
        assert real[:n].all() and not real[n:].any()  # a prefix
        first = row[0]
        assert buffer.step[first] == 0
        assert n == {0: 5, 5: 3, 8: 4}[first]
        np.testing.assert_array_equal(row[:n], np.arange(first, first + n))


@pytest.mark.parametrize("helpful", [False, True])
def test_weight_ignores_a_harmful_shaping_reward(helpful):
    """A one-step task: r = −(a − 0.5)². A harmful f = −2r makes r + z·f = (1 − 2z)·r point the
    wrong way for z > 0.5; a helpful f = r only rescales it. Starting from z = 0.5, the upper
    level must drive z down for the harmful f and up for the helpful one."""
    n = 512
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 2)).astype(np.float32)
    action = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    r = -np.square(action[:, 0] - 0.5)
    f = r if helpful else -2 * r
    data = {"obs": jnp.asarray(obs), "action": jnp.asarray(action),
            "next_obs": jnp.asarray(obs), "discount": jnp.zeros(n)}
    rewards = jnp.asarray(np.stack([r, f], -1))
    agent = ShapingAgent.create(jax.random.PRNGKey(0), 2, 1,
                                SACConfig(hidden_dims=(32, 32), batch_size=64),
                                ShapingConfig(hidden_dims=(32, 32), lr=3e-3))
    rows, mask = jnp.arange(n)[:, None], jnp.ones((n, 1), bool)  # n one-step episodes
    before = float(shaping.weight(agent, data["obs"], data["action"]).mean())
    for _ in range(150):
        agent, _ = shaping.update(agent, data, rewards, 0, n, n, 10)
        agent, _ = shaping.upper_step(agent, data, rewards, 0, n, n, rows, mask)
    after = float(shaping.weight(agent, data["obs"], data["action"]).mean())
    assert np.isclose(before, 0.5, atol=0.01)
    if helpful:
        assert after > 0.7
    else:
        assert after < 0.3


def test_trains_and_resumes_exactly(tmp_path, monkeypatch):
    assert_resumes_exactly(tmp_path, monkeypatch, method="shaping", shaping=TINY_SHAPING)
    # The upper level ran (its loss is logged once the first upper step is done).
    from rlbr.train.rundir import read_csv
    from test_train import run_dir, tiny

    rows = read_csv(run_dir(tiny(tmp_path / "whole", method="shaping")) / "train.csv")
    assert np.isfinite(float(rows[-1]["upper_loss"]))
    assert 0 < float(rows[-1]["shaping_weight"]) < 1
