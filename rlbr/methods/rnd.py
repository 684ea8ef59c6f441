"""RND, random network distillation (Burda et al. 2019; methods.md §7.6), as an exploration bonus
for SAC on the raw bag reward.

A fixed random target network f and a predictor f̂ read the normalised next observation s'; the
bonus ‖f̂(s') − f(s')‖² is large on states unlike those f̂ has been trained on. SAC trains on
r = r_bag + beta_int · bonus / σ_bonus, where r_bag is the `sac` method's label (R(B) on the bag's
last step, 0 elsewhere). Nothing is written to the buffer: the bonus of every sampled batch is
computed on the fly inside the jitted SAC scan, with the predictor as it is at that step, and the
predictor takes one gradient step on the same batch.

Choices, with sources ([C] RND code, github.com/openai/random-network-distillation; [I] ours):
- observations are normalised by a running mean/std of every stored next observation, clipped
  to [−5, 5] ([C]); the statistics start from the random warm-up steps, which are all in the
  buffer at the first update ([C] initialises them from random-agent steps), and grow with the
  data, refreshed before each burst ([I]);
- the bonus is the mean over the outputs of (f̂ − f)² ([C]): methods.md's squared norm divided
  by the output width, a factor the normalisation cancels;
- σ_bonus is a running std of the bonus itself over every batch so far, not [C]'s std of the
  discounted intrinsic return: SAC's batches are i.i.d. replay transitions with no return to
  discount ([I]); as in [C] the bonus is divided by it, not centred;
- one critic learns the sum of both rewards, so the bonus is cut at terminations like the task
  reward ([C] keeps a separate non-episodic intrinsic value head; SAC has one critic) [I];
- the predictor trains on the whole batch ([C] update_proportion = 1.0).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

from rlbr.agents import sac
from rlbr.agents.networks import MLP
from rlbr.methods.simple import BagEnd
from rlbr.pytrees import restore_pytree

INIT_STREAM = 7
"""Folded into the run seed for the RND networks' initial key, apart from the agent's key."""
METRICS = ("rnd_loss", "rnd_intrinsic")


@dataclasses.dataclass(frozen=True)
class RNDConfig:
    """RND hyper-parameters; both profiles use these defaults (no published values for RND under
    bagged rewards exist). Sources: [C] RND code, [I] ours (methods.md §7.6)."""

    dims: tuple[int, ...] = (256, 256, 128)
    """Target and predictor MLP, ReLU, orthogonal init, linear last layer ([I] §7.6; [C] uses
    convolutions for Atari, with the same orthogonal init)."""
    lr: float = 1e-4
    """Predictor Adam learning rate ([C])."""
    beta_int: float = 0.1
    """Weight of the normalised bonus ([I], from §7.6's {0.1, 1}): the normalised bonus is of
    order 1 on every step, while the task reward of a bag arrives on one step, so beta_int = 1
    would rival a Hopper step's own reward; 0.1 keeps the bonus an aid to SAC's own entropy-driven
    exploration. [C] weighs intrinsic 1 to extrinsic 2, on clipped rewards."""
    obs_clip: float = 5.0
    """Normalised observations are clipped to [-obs_clip, obs_clip] ([C])."""


# --------------------------------------------------------------------- running moments


def moments(x) -> tuple:
    """(count, mean, M2) of x along its first axis, numpy or JAX."""
    mean = x.mean(0)
    return x.shape[0], mean, ((x - mean) ** 2).sum(0)


def merge_moments(a: tuple, b: tuple) -> tuple:
    """Chan et al.'s merge of two (count, mean, M2) summaries, numpy or JAX; a zero count in
    `a` gives `b`, so a summary can start from (0, 0, 0)."""
    (na, ma, sa), (nb, mb, sb) = a, b
    n = na + nb
    delta = mb - ma
    return n, ma + delta * nb / n, sa + sb + delta**2 * na * nb / n


# --------------------------------------------------------------------- learner (pure JAX)


class RNDLearner(struct.PyTreeNode):
    """The predictor's training state, the fixed target and the bonus moments; build it with
    `RNDLearner.create`."""

    predictor_params: Any
    target_params: Any
    opt_state: optax.OptState
    bonus_moments: tuple[jax.Array, jax.Array, jax.Array]
    """(count, mean, M2) of every bonus computed so far, for σ_bonus."""
    net: MLP = struct.field(pytree_node=False)
    config: RNDConfig = struct.field(pytree_node=False)

    @classmethod
    @functools.partial(jax.jit, static_argnums=(0, 2, 3))
    def create(cls, key: jax.Array, obs_dim: int, config: RNDConfig) -> RNDLearner:
        net = MLP(config.dims)
        predictor_key, target_key = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim))
        predictor_params = net.init(predictor_key, obs)
        zero = jnp.zeros((), jnp.float32)
        learner = cls(predictor_params=predictor_params, target_params=net.init(target_key, obs),
                      opt_state=None, bonus_moments=(zero, zero, zero), net=net, config=config)
        return learner.replace(opt_state=learner.tx.init(predictor_params))

    # Rebuilt from the config, not stored: optax closures compare by identity (see sac.SAC).
    @property
    def tx(self) -> optax.GradientTransformation:
        return optax.adam(self.config.lr)


def normalise(next_obs: jax.Array, mean: jax.Array, std: jax.Array, clip: float) -> jax.Array:
    return jnp.clip((next_obs - mean) / std, -clip, clip)


def loss_fn(params, learner: RNDLearner, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The predictor's MSE on normalised next observations x, and each row's bonus."""
    target = jax.lax.stop_gradient(learner.net.apply(learner.target_params, x))
    bonus = jnp.square(learner.net.apply(params, x) - target).mean(-1)
    return bonus.mean(), bonus


def predictor_step(learner: RNDLearner, x: jax.Array) -> tuple[RNDLearner, jax.Array, jax.Array]:
    """One predictor step on x; returns the learner, the loss and the bonus of x before the
    step (the bonus the batch is rewarded with), its moments merged into the learner."""
    (loss, bonus), grads = jax.value_and_grad(loss_fn, has_aux=True)(learner.predictor_params,
                                                                     learner, x)
    updates, opt_state = learner.tx.update(grads, learner.opt_state)
    learner = learner.replace(
        predictor_params=optax.apply_updates(learner.predictor_params, updates),
        opt_state=opt_state, bonus_moments=merge_moments(learner.bonus_moments, moments(bonus)))
    return learner, loss, bonus


@jax.jit
def bonus(learner: RNDLearner, x: jax.Array) -> jax.Array:
    """The raw bonus of normalised next observations x (diagnostics and tests)."""
    return loss_fn(learner.predictor_params, learner, x)[1]


@functools.partial(jax.jit, static_argnames="num_updates")
def update_sac(agent: sac.SAC, learner: RNDLearner, data: dict[str, jax.Array],
               oldest: int | jax.Array, settled: int | jax.Array, capacity: int | jax.Array,
               obs_mean: jax.Array, obs_std: jax.Array,
               num_updates: int) -> tuple[sac.SAC, RNDLearner, dict[str, jax.Array]]:
    """sac.update with beta_int · bonus / σ_bonus added to the reward of every sampled batch,
    and one predictor step on each batch, in the same scan. Returns both learners and the mean
    of each metric over the burst."""
    c = learner.config

    def body(carry, _):
        agent, learner = carry
        key, batch_key = jax.random.split(agent.key)
        batch = sac.sample_batch(batch_key, data, oldest, settled, capacity,
                                 agent.config.batch_size)
        x = normalise(batch["next_obs"], obs_mean, obs_std, c.obs_clip)
        learner, loss, raw = predictor_step(learner, x)
        count, _, m2 = learner.bonus_moments
        intrinsic = raw / jnp.maximum(jnp.sqrt(m2 / count), 1e-8)
        batch["reward"] = batch["reward"] + c.beta_int * intrinsic
        agent, metrics = sac.update_step(agent.replace(key=key), batch)
        return (agent, learner), {**metrics, "rnd_loss": loss, "rnd_intrinsic": intrinsic.mean()}

    (agent, learner), metrics = jax.lax.scan(body, (agent, learner), length=num_updates)
    return agent, learner, jax.tree.map(jnp.mean, metrics)


# --------------------------------------------------------------------- the Method


class RND(BagEnd):
    """SAC on the `sac` method's labels plus the RND bonus. Its settings are an RNDConfig
    (`--rnd.*`); reads the run's seed."""

    name = "rnd"
    section = "rnd"
    normalisable = False  # its agent is not SAC on per-step labels
    metric_names = sac.METRIC_NAMES + METRICS

    def __init__(self, settings: RNDConfig, run, obs_dim: int, act_dim: int):
        super().__init__(settings, run, obs_dim, act_dim)
        key = jax.random.fold_in(jax.random.PRNGKey(run.seed), INIT_STREAM)
        self.learner = RNDLearner.create(key, obs_dim, settings)
        self.obs_moments = (0, np.zeros(obs_dim), np.zeros(obs_dim))  # float64, of next_obs
        self.obs_seen = 0  # absolute: stored steps before this are in obs_moments

    def update(self, buffer, key, env_step):
        """Fold the next observations stored since the last call into the statistics (the
        first call sees the whole random warm-up)."""
        lo = max(self.obs_seen, buffer.oldest)
        if buffer.total > lo:
            x = buffer.next_obs[buffer.rows(np.arange(lo, buffer.total))].astype(np.float64)
            self.obs_moments = merge_moments(self.obs_moments, moments(x))
        self.obs_seen = buffer.total
        return {}

    def obs_normaliser(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) of the next observations seen, float32; std floored at 1e-8."""
        count, mean, m2 = self.obs_moments
        std = np.sqrt(m2 / max(count, 1))
        return mean.astype(np.float32), np.maximum(std, 1e-8).astype(np.float32)

    def update_agent(self, agent, mirror, buffer, num_updates):
        mean, std = self.obs_normaliser()
        agent, self.learner, metrics = update_sac(agent, self.learner, mirror.arrays,
                                                  mirror.oldest, mirror.settled, mirror.capacity,
                                                  mean, std, num_updates)
        return agent, metrics

    def state_dict(self):
        count, mean, m2 = self.obs_moments
        return {"learner": serialization.to_state_dict(self.learner), "obs_count": count,
                "obs_mean": mean, "obs_m2": m2, "obs_seen": self.obs_seen}

    def load_state_dict(self, state):
        self.learner = restore_pytree(self.learner, state["learner"])
        self.obs_moments = (int(state["obs_count"]), np.asarray(state["obs_mean"], np.float64),
                            np.asarray(state["obs_m2"], np.float64))
        self.obs_seen = int(state["obs_seen"])
