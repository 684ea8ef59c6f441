"""RND: running observation statistics, a bonus that falls on the states the predictor trains on
and stays high on others, SAC otherwise untouched, and training through the loop resumes."""

import dataclasses

import jax
import numpy as np
import pytest

from rlbr.agents import sac
from rlbr.buffer import DeviceMirror, ReplayBuffer
from rlbr.methods import RunFacts, rnd
from rlbr.methods.rnd import RND, RNDConfig
from resume_check import assert_resumes_exactly

OBS, ACT = 3, 2
TINY_RND = RNDConfig(dims=(32, 32, 16), lr=1e-3)
TINY_SAC = sac.SACConfig(hidden_dims=(32, 32), batch_size=64)


def make(config: RNDConfig = TINY_RND) -> RND:
    return RND(config, RunFacts(sac=TINY_SAC), OBS, ACT)


def fill(n: int, shift: float = 0.0, seed: int = 0) -> ReplayBuffer:
    """n steps of one episode with next observations N(shift, 1), a bag every 10 steps."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n, OBS, ACT)
    for t in range(n):
        buf.add(rng.normal(size=OBS), rng.uniform(-1, 1, ACT), shift + rng.normal(size=OBS),
                1.0, False, t == n - 1, 0, t)
        if t % 10 == 9:
            buf.add_bag(t - 9, t, 10.0)
    buf.mark_settled(n)
    return buf


def test_observation_statistics_fold_every_stored_step():
    method, buf = make(), fill(300)
    method.update(buf, jax.random.PRNGKey(0), 100)
    more = fill(500)
    method.update(more, jax.random.PRNGKey(1), 200)  # only steps 300..499 are new
    seen = np.concatenate([buf.next_obs, more.next_obs[300:]])
    mean, std = method.obs_normaliser()
    np.testing.assert_allclose(mean, seen.mean(0), rtol=1e-5)
    np.testing.assert_allclose(std, seen.std(0), rtol=1e-5)


def test_bonus_falls_on_trained_states_and_not_on_others():
    method, buf = make(), fill(2000)
    novel = fill(256, shift=3.0, seed=1).next_obs
    method.label(buf, buf.bags(), 0, buf.settled)
    method.update(buf, jax.random.PRNGKey(0), 2000)
    mean, std = method.obs_normaliser()

    def bonus(x):
        return float(rnd.bonus(method.learner, rnd.normalise(x, mean, std, 5.0)).mean())

    trained = buf.next_obs[:256]
    before = bonus(trained), bonus(novel)
    agent = sac.SAC.create(jax.random.PRNGKey(1), OBS, ACT, TINY_SAC)
    agent, metrics = method.update_agent(agent, DeviceMirror(buf), buf, 1000)
    after = bonus(trained), bonus(novel)
    assert after[0] < 0.3 * before[0]
    assert after[0] < 0.3 * after[1]
    assert float(metrics["rnd_intrinsic"]) > 0


def test_sac_is_untouched_without_the_bonus():
    """beta_int = 0 gives sac.update on the bag-end labels exactly; beta_int > 0 does not."""
    buf = fill(500)
    make().label(buf, buf.bags(), 0, buf.settled)  # R(B) on each bag's last step
    mirror = DeviceMirror(buf)
    agent = sac.SAC.create(jax.random.PRNGKey(1), OBS, ACT, TINY_SAC)
    runs = []
    for beta in (0.0, 1.0):
        method = make(dataclasses.replace(TINY_RND, beta_int=beta))
        method.update(buf, jax.random.PRNGKey(0), 500)
        runs.append(method.update_agent(agent, mirror, buf, 20))
    reference = sac.update(agent, mirror.arrays, mirror.oldest, mirror.settled, mirror.capacity,
                           20)
    for x, y in zip(jax.tree.leaves(runs[0][0]), jax.tree.leaves(reference[0])):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    assert float(runs[0][1]["q"]) == pytest.approx(float(reference[1]["q"]), rel=1e-4)
    assert float(runs[1][1]["q"]) > float(reference[1]["q"]) + 1e-3  # a positive bonus


def test_trains_and_resumes_exactly(tmp_path, monkeypatch):
    assert_resumes_exactly(tmp_path, monkeypatch, method="rnd", rnd=TINY_RND)
