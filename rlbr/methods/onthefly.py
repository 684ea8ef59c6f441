"""The shared part of the methods whose Markov reward model SAC reads on the fly (rrd,
rrd-unbiased, lrr, diaster): the Method base class OnTheFlyReward, SAC's update with every sampled
batch's reward replaced by the model's r̂(s, a, s') (`update_sac`), the settled bags that are
their targets, whole-bag sampling, and r̂ of buffer steps (`predict_steps`).

Nothing is written to the buffer: `label` stays a no-op and the buffer's reward column is never
read. A reward model here is a pytree with `params` and a `net` called as
net.apply(params, obs, action, next_obs).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from rlbr.agents import sac
from rlbr.bags import SUM, BagReward
from rlbr.buffer import BagTable, ReplayBuffer
from rlbr.methods.base import Method
from rlbr.methods.diagnostics import RECOVERY_METRICS, recovery
from rlbr.pytrees import restore_pytree

INIT_STREAM = 6
"""Folded into the run seed for the reward model's initial key, apart from the agent's key."""


# --------------------------------------------------------------------- the reward model in SAC


@jax.jit
def predict(learner, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
    """r̂(s, a, s') of a reward model (a pytree with `params` and `net`)."""
    return learner.net.apply(learner.params, obs, action, next_obs)


@functools.partial(jax.jit, static_argnames="num_updates")
def update_sac(agent: sac.SAC, learner, data: dict[str, jax.Array],
               oldest: int | jax.Array, settled: int | jax.Array, capacity: int | jax.Array,
               num_updates: int, reward_scale: float | jax.Array = 1.0,
               reward_shift: float | jax.Array = 0.0) -> tuple[sac.SAC, dict[str, jax.Array]]:
    """sac.update with the reward of every sampled batch replaced by r̂(s, a, s') of the frozen
    reward model (stop-gradient), seen as reward_scale * r̂ + reward_shift: the same rows, keys
    and steps, so it equals sac.update on a mirror whose reward column holds r̂. The mirror's
    reward column is never read."""

    def body(agent: sac.SAC, _):
        key, batch_key = jax.random.split(agent.key)
        batch = sac.sample_batch(batch_key, data, oldest, settled, capacity,
                                 agent.config.batch_size)
        reward = predict(learner, batch["obs"], batch["action"], batch["next_obs"])
        batch["reward"] = reward_scale * jax.lax.stop_gradient(reward) + reward_shift
        return sac.update_step(agent.replace(key=key), batch)

    agent, metrics = jax.lax.scan(body, agent, length=num_updates)
    return agent, jax.tree.map(jnp.mean, metrics)


# --------------------------------------------------------------------- numpy side: bags and steps


def settled_bags(buffer: ReplayBuffer) -> BagTable:
    """The live bags that end before `settled`: a prefix of the table, as ends never decrease."""
    table = buffer.bags()
    n = int(np.searchsorted(table.end, buffer.settled))
    return BagTable(*(column[:n] for column in table))


def pick_bags(table: BagTable, rng: np.random.Generator, size: int,
              length_weighted: bool) -> np.ndarray:
    """`size` rows of `table` drawn i.i.d., with probability ∝ |B| or uniformly."""
    length = table.length
    if length_weighted:
        return np.searchsorted(np.cumsum(length), rng.integers(0, length.sum(), size), "right")
    return rng.integers(0, len(length), size)


def whole_bags(buffer: ReplayBuffer, table: BagTable, pick: np.ndarray, shape: tuple[int, ...],
               bag_reward: BagReward = SUM) -> dict[str, np.ndarray]:
    """The bags `pick` of `table` whole, into `shape`, each padded to P steps (a power of two
    >= 16, covering the longest, to bound compilations): obs, action, next_obs (*shape, P, dim),
    mask and ω, the aggregate's step weights (*shape, P), label s·R(B) and length (*shape)."""
    length = table.length[pick]
    padded = max(16, 1 << (int(length.max()) - 1).bit_length())
    offsets = np.arange(padded)
    mask = offsets < length[:, None]
    rows = buffer.rows(table.start[pick, None] + np.minimum(offsets, length[:, None] - 1))
    rows = rows.reshape(*shape, padded)
    weight = np.where(mask, bag_reward.weights(0, np.broadcast_to(offsets, mask.shape)), 0.0)
    label = bag_reward.label_scale(length) * table.reward[pick]
    return {"obs": buffer.obs[rows], "action": buffer.action[rows],
            "next_obs": buffer.next_obs[rows], "mask": mask.reshape(*shape, padded),
            "weight": weight.astype(np.float32).reshape(*shape, padded),
            "label": label.astype(np.float32).reshape(shape),
            "length": length.astype(np.int32).reshape(shape)}


def predict_steps(learner, buffer: ReplayBuffer, idx: np.ndarray,
                  chunk: int = 16384) -> np.ndarray:
    """r̂ of the live absolute steps `idx`, `chunk` at a time; a short call is padded to a power
    of two (>= 256) to bound compilations."""
    out = []
    for start in range(0, len(idx), chunk):
        part = idx[start : start + chunk]
        size = max(256, 1 << (len(part) - 1).bit_length())
        rows = buffer.rows(np.pad(part, (0, size - len(part)), mode="edge"))
        r = predict(learner, buffer.obs[rows], buffer.action[rows], buffer.next_obs[rows])
        out.append(np.asarray(r)[: len(part)])
    return np.concatenate(out) if out else np.zeros(0, np.float32)


# --------------------------------------------------------------------- the Method


class OnTheFlyReward(Method):
    """A method whose Markov reward model SAC reads on the fly (`update_sac`): the shared part of
    rrd, rrd-unbiased, lrr and diaster. A subclass sets `self.learner` (a pytree with `params`
    and a `net` called as net.apply(params, obs, action, next_obs)) and implements `fit`; its
    config section `settings` has `recovery_every`, `recovery_steps` and, for methods that train
    in every burst, `updates_per_agent_update`. Reads the run's `update_every` and
    `updates_per_step` (the SAC updates per burst, which set the reward steps per burst) and
    `seed`."""

    redistributes = True
    metric_names = sac.METRIC_NAMES + RECOVERY_METRICS

    def __init__(self, settings, run, obs_dim: int, act_dim: int):
        super().__init__(settings, run, obs_dim, act_dim)
        self.init_key = jax.random.fold_in(jax.random.PRNGKey(run.seed), INIT_STREAM)
        sac_updates = round(run.update_every * run.updates_per_step)
        per_update = getattr(settings, "updates_per_agent_update", None)
        self.steps_per_update = None if per_update is None else round(sac_updates * per_update)
        """Gradient steps per burst; None: the method's own schedule (`due`, `fit`'s default)."""
        self.next_recovery = 0  # env step from which the next diagnostic is due
        self.metrics: dict[str, float] = {}

    def due(self, env_step: int) -> bool:
        """Whether this burst trains the reward model (a settled bag exists)."""
        return self.steps_per_update != 0

    def update(self, buffer, key, env_step):
        table = settled_bags(buffer)
        if len(table.id) == 0 or not self.due(env_step):
            return dict(self.metrics)
        rng = np.random.default_rng(np.asarray(jax.random.key_data(key)))
        self.metrics.update(self.fit(buffer, table, rng, self.steps_per_update))
        if env_step >= self.next_recovery:
            self.metrics.update(self.recovery(buffer, table))
            self.next_recovery = env_step + self.settings.recovery_every
        return dict(self.metrics)

    def fit(self, buffer: ReplayBuffer, table: BagTable, rng: np.random.Generator,
            steps: int | None) -> dict[str, float]:
        """`steps` gradient steps on bags of `table` (None: the method's own count); returns
        the mean losses. Also used offline."""
        raise NotImplementedError

    def fit_bags(self, buffer, rng, steps):
        return self.fit(buffer, settled_bags(buffer), rng, steps)

    def recovery(self, buffer: ReplayBuffer, table: BagTable) -> dict[str, float]:
        """The diagnostics on the latest `recovery_steps` settled steps: recent steps that the
        model has trained on, a running check, not a held-out score."""
        lo = max(buffer.oldest, buffer.settled - self.settings.recovery_steps)
        idx = np.arange(lo, buffer.settled)
        predicted = predict_steps(self.learner, buffer, idx)
        return recovery(predicted, buffer.step_reward[buffer.rows(idx)], table, lo)

    def predict(self, buffer, lo, hi):
        return predict_steps(self.learner, buffer, np.arange(lo, hi))

    def update_agent(self, agent, mirror, buffer, num_updates):
        scale, shift = self.reward_affine()
        return update_sac(agent, self.learner, mirror.arrays, mirror.oldest, mirror.settled,
                          mirror.capacity, num_updates, reward_scale=scale, reward_shift=shift)

    def state_dict(self):
        return {"learner": serialization.to_state_dict(self.learner),
                "next_recovery": self.next_recovery, "metrics": dict(self.metrics)}

    def load_state_dict(self, state):
        self.learner = restore_pytree(self.learner, state["learner"])
        self.next_recovery = int(state["next_recovery"])
        self.metrics = {k: float(v) for k, v in state["metrics"].items()}

