"""LIRPG: the mixed advantage against [C]'s COEF_MAT, the meta-gradient (it moves r_in, and only
through the policy update's dependence on r_in), training through the loop, exact resume."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from resume_check import assert_resumes_exactly
from test_train import TINY_LIRPG, run_dir, tiny

from rlbr.methods import lirpg
from rlbr.train.loop import train
from rlbr.train.rundir import read_csv

N, OBS, ACT = 16, 3, 2
SMALL = lirpg.LIRPGConfig(hidden_dims=(8, 8), rollout_steps=N, num_minibatches=2, epochs=2)


def rollout_batch(seed: int = 0) -> dict[str, np.ndarray]:
    """A rollout with an episode end inside it (a termination and a truncation)."""
    rng = np.random.default_rng(seed)
    terminated, truncated = np.zeros(N, bool), np.zeros(N, bool)
    terminated[4], truncated[10] = True, True
    return {"obs": rng.normal(size=(N, OBS)).astype(np.float32),
            "next_obs": rng.normal(size=(N, OBS)).astype(np.float32),
            "action": rng.normal(size=(N, ACT)).astype(np.float32),
            "logp": rng.normal(size=N).astype(np.float32) - 2.0,
            "reward": np.where(rng.random(N) < 0.3, rng.normal(size=N) * 5, 0).astype(np.float32),
            "terminated": terminated, "truncated": truncated}


def agent(**overrides) -> lirpg.LIRPGAgent:
    return lirpg.LIRPGAgent.create(jax.random.PRNGKey(0), OBS, ACT,
                                   dataclasses.replace(SMALL, **overrides))


def coef_mat(done: np.ndarray, gamma_lambda: float) -> np.ndarray:
    """[C]'s COEF_MAT: (γλ)^(j−i) from step i on, cut where a new episode or the rollout begins."""
    mat = np.zeros((N, N))
    for i in range(N):
        coef = 1.0
        for j in range(i, N):
            if j > i and done[j - 1]:
                break
            mat[i, j] = coef
            coef *= gamma_lambda
    return mat


def test_advantages_equal_the_brute_force_sums():
    a, batch = agent(), rollout_batch()
    c = a.config
    _, rollout = lirpg.prepare(a, batch)
    mat = coef_mat(batch["terminated"] | batch["truncated"], c.gamma * c.gae_lambda)
    r_in = np.random.default_rng(1).uniform(-1, 1, N).astype(np.float32)
    td_mix, r_ex = np.asarray(rollout.td_mix), np.asarray(rollout.r_ex)
    got = lirpg.mixed_advantage(jnp.asarray(r_in), rollout, c_in=0.7, c_ex=1.0)
    np.testing.assert_allclose(got, mat @ (0.7 * r_in + r_ex + td_mix), rtol=1e-5, atol=1e-5)

    # the extrinsic GAE: bootstrapped through truncation, not through termination
    normalized = a.normalize(jnp.asarray(np.stack([batch["obs"], batch["next_obs"]])))
    v, next_v = np.asarray(a.value.apply(a.eta["v_ex"], normalized))
    delta = r_ex + c.gamma * (1 - batch["terminated"]) * next_v - v
    np.testing.assert_allclose(rollout.adv_ex, mat @ delta, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rollout.ret_ex, mat @ delta + v, rtol=1e-5, atol=1e-5)
    # r_ex is the bag reward scaled by a positive factor: zero where no bag ended
    assert np.all((r_ex == 0) == (batch["reward"] == 0)) and np.all(r_ex * batch["reward"] >= 0)


def _changed(before, after) -> bool:
    return any(not np.array_equal(x, y) for x, y in
               zip(jax.tree.leaves(before), jax.tree.leaves(after)))


@pytest.mark.parametrize("overrides, moves_r_in", [
    ({}, True),  # [C]'s mix: the policy sees only r_in
    ({"mix": "combined"}, True),
    ({"r_in_coef": 0.0}, False),  # the mixed loss does not read r_in
    ({"policy_lr": 0.0}, False),  # θ' = θ: the extrinsic loss does not depend on r_in
])
def test_meta_gradient_reaches_r_in_only_through_the_policy_update(overrides, moves_r_in):
    before = agent(**overrides)
    after, metrics = lirpg.update(before, rollout_batch())
    assert np.isfinite(metrics).all()
    # a fresh Adam moves a parameter iff its gradient was non-zero at some step: "unchanged"
    # means the meta-gradient on r_in was exactly zero at every minibatch
    assert _changed(before.eta["r_in"], after.eta["r_in"]) == moves_r_in
    assert _changed(before.eta["v_ex"], after.eta["v_ex"])  # its value loss always trains it
    assert _changed(before.theta, after.theta) == (overrides.get("policy_lr") != 0.0)
    assert int(after.adam_t) == SMALL.epochs * SMALL.num_minibatches


@pytest.mark.slow
def test_trains_end_to_end_with_the_combined_mix(tmp_path):
    config = tiny(tmp_path, method="lirpg", steps=400, eval_every=400,
                  lirpg=dataclasses.replace(TINY_LIRPG, mix="combined"))
    assert train(config)["status"] == "finished"
    rows = read_csv(run_dir(config) / "train.csv")
    assert [int(r["env_step"]) for r in rows] == [100, 200, 300, 400]
    for row in rows:  # a PPO iteration at every 100 steps, acting from step 0
        assert all(np.isfinite(float(row[name])) for name in lirpg.METRICS)
        assert -1.0 <= float(row["intrinsic_reward"]) <= 1.0
    assert np.isfinite(float(read_csv(run_dir(config) / "eval.csv")[0]["return_mean"]))


def test_resume_equals_an_uninterrupted_run(tmp_path, monkeypatch):
    # rollouts of 120 steps fill between updates (every 50): 30 steps wait in the next rollout,
    # and the stop at 275 falls inside a rollout
    assert_resumes_exactly(tmp_path, monkeypatch, method="lirpg",
                           lirpg=dataclasses.replace(TINY_LIRPG, rollout_steps=120))
