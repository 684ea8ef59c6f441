"""HC: interval positions (online and stored agree), H (singleton and GRU) is zero at an interval
start and reads exactly the interval's earlier steps, the actor ignores H, and training through
the loop resumes exactly."""

import dataclasses

import jax
import numpy as np
import pytest

from rlbr.agents.sac import SACConfig
from rlbr.bags import BagCutter, parse_bags
from rlbr.buffer import DeviceMirror, ReplayBuffer
from rlbr.methods import RunFacts, hc
from rlbr.methods.hc import HC, HCConfig
from resume_check import assert_resumes_exactly

OBS, ACT = 3, 2
TINY_HC = HCConfig(hidden_dims=(32, 32), interval_steps=64)
TINY_GRU = dataclasses.replace(TINY_HC, history="gru", gru_width=8)
TINY_SAC = SACConfig(hidden_dims=(32, 32), batch_size=32)


def make(bags: str, config: HCConfig = TINY_HC) -> HC:
    return HC(config, RunFacts(bags=parse_bags(bags), sac=TINY_SAC), OBS, ACT)


def fill(method: HC, spec: str, episodes: int, length: int, seed: int = 0) -> ReplayBuffer:
    """Episodes stored as the loop stores them, labelled by HC."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(episodes * length, OBS, ACT)
    for episode in range(episodes):
        cutter, start = BagCutter(parse_bags(spec), seed, episode), buf.total
        for t in range(length):
            r, last = float(rng.normal()), t == length - 1
            buf.add(rng.normal(size=OBS), rng.uniform(-1, 1, ACT), rng.normal(size=OBS), r,
                    False, last, episode, t)
            for bag in cutter.step(r, last):
                buf.add_bag(start + bag.start, start + bag.end, bag.reward)
            buf.mark_settled(start + cutter.settled)
    method.label(buf, buf.bags(), 0, buf.settled)
    return buf


def test_positions_follow_reveals_online_and_stored():
    """Gap steps join the next interval, overlap steps stay in the earlier one, an episode start
    restarts the count; the position HC acts with is the one stored for the step."""
    method = make("arbitrary:4-8:-2..2")
    buf = ReplayBuffer(40, OBS, ACT)
    method.attach(buf)
    bags = {4: (0, 4), 12: (7, 12), 16: (11, 16), 24: (17, 24), 34: (30, 34)}  # episode 2 at 25
    online = []
    for t in range(40):
        online.append(hc.next_position(buf))
        episode, start = (0, 0) if t < 25 else (1, 25)
        buf.add(np.zeros(OBS), np.zeros(ACT), np.zeros(OBS), 1.0, False, t in (24, 39), episode,
                t - start)
        if t in bags:
            buf.add_bag(*bags[t], float(t))
    buf.mark_settled(40)
    method.label(buf, buf.bags(), 0, 40)
    expected = [*range(5), *range(8), *range(4), *range(8), *range(10), *range(5)]
    np.testing.assert_array_equal(method.position[:40], expected)
    np.testing.assert_array_equal(online, expected)
    np.testing.assert_array_equal(np.flatnonzero(method.end[:40]), sorted(bags))
    np.testing.assert_array_equal(buf.reward[sorted(bags)], sorted(bags))  # R(B) at the bag end


@pytest.fixture(scope="module", params=[TINY_HC, TINY_GRU], ids=["singleton", "gru"])
def sampled(request):
    """A filled range-bag buffer, a fresh agent and one batch, shared (one compilation)."""
    method = make("range:3-12", request.param)
    buf = fill(method, "range:3-12", episodes=6, length=40)
    agent = method.create_agent(jax.random.PRNGKey(1))
    mirror, columns = DeviceMirror(buf), hc.IntervalMirror(buf)
    columns.sync(buf, method.position, method.end, method.labelled)
    batch = jax.jit(hc.sample_batch, static_argnums=(6, 7))(
        jax.random.PRNGKey(0), mirror.arrays, columns.arrays, mirror.oldest, mirror.settled,
        mirror.capacity, method.layout(), 256)
    return method, buf, agent, batch


def test_history_is_zero_at_an_interval_start_and_reads_the_steps_before(sampled):
    """h_t from the batched pass over whole intervals equals H run directly on the steps of t's
    interval before t (for the singleton also Σ b over them), and is exactly 0 at a start."""
    method, buf, agent, batch = sampled
    through = jax.jit(hc.through_slots, static_argnums=0)(agent.h, agent.h_params, batch)
    h = np.asarray(hc.history(through, batch))
    index = np.asarray(batch["index"])
    assert (index < buf.settled).all()
    position = method.position[buf.rows(index)]
    np.testing.assert_array_equal(position, batch["slot"])
    at_start = position == 0
    assert at_start.any() and (~at_start).any()
    assert (h[at_start] == 0).all()
    run = jax.jit(agent.h.apply)
    direct = [float(run(agent.h_params, buf.obs[None, i - p : i], buf.action[None, i - p : i],
                        np.ones((1, p), bool))[0, -1]) for i, p in zip(index, position) if p]
    np.testing.assert_allclose(h[~at_start], direct, rtol=1e-5, atol=1e-5)
    assert np.abs(h[~at_start]).min() > 0
    # The regulariser's H(I) is the last slot of a complete row: H stays put after the interval.
    complete = np.flatnonzero(batch["complete"])
    assert len(complete)
    last = np.asarray(through)[complete, -1]
    whole = [float(run(agent.h_params, batch["grid_obs"][r][batch["valid"][r]][None],
                       batch["grid_action"][r][batch["valid"][r]][None],
                       np.ones((1, int(batch["valid"][r].sum())), bool))[0, -1]) for r in complete]
    np.testing.assert_allclose(last, whole, rtol=1e-5, atol=1e-5)
    if method.hc.history == "singleton":
        b_all = np.asarray(agent.h.apply(agent.h_params, buf.obs, buf.action,
                                         method=lambda net, s, a: net.b(s, a)))
        sums = [b_all[i - p : i].sum() for i, p in zip(index, position)]
        np.testing.assert_allclose(h, sums, rtol=1e-5, atol=1e-5)


def test_actor_ignores_h(sampled):
    """With the critic frozen (lr 0), two different b networks change the critic's loss but not
    the actor, its loss or the temperature: the actor reads C only."""
    method, _, agent, batch = sampled
    frozen = dataclasses.replace(TINY_SAC, critic_lr=0.0)
    agent = agent.replace(sac=agent.sac.replace(config=frozen))
    other = agent.replace(h_params=jax.tree.map(lambda x: 3 * x + 0.1, agent.h_params))
    step = jax.jit(hc.update_step, static_argnums=2)
    a, ma = step(agent, batch, method.norm)
    b, mb = step(other, batch, method.norm)
    assert abs(float(ma["critic_loss"]) - float(mb["critic_loss"])) > 1e-3
    assert abs(float(ma["hc_h"]) - float(mb["hc_h"])) > 1e-3
    for x, y in zip(jax.tree.leaves(a.sac.actor_params), jax.tree.leaves(b.sac.actor_params)):
        np.testing.assert_array_equal(x, y)
    for name in ("actor_loss", "entropy", "temperature"):
        assert float(ma[name]) == float(mb[name])
    assert not np.array_equal(jax.tree.leaves(a.sac.actor_params)[0],
                              jax.tree.leaves(agent.sac.actor_params)[0])


@pytest.mark.parametrize("bags,config", [
    pytest.param("arbitrary:10-30:-5..5", TINY_HC, id="arbitrary"),
    pytest.param("traj", TINY_HC, id="traj", marks=pytest.mark.slow),
    pytest.param("fixed:20", TINY_GRU, id="gru", marks=pytest.mark.slow)])
def test_trains_and_resumes_exactly(tmp_path, monkeypatch, bags, config):
    assert_resumes_exactly(tmp_path, monkeypatch, method="hc", bags=bags, hc=config)
