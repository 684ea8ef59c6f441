"""PPO's building blocks (Schulman et al. 2017) as OpenAI baselines' ppo2 writes them: tanh MLPs
with orthogonal initialisation, a Gaussian policy with a state-independent log σ, running
normalisers (VecNormalize), GAE as a parallel reverse recurrence, and the clipped policy and value
losses. LIRPG (rlbr/methods/lirpg.py) builds its learner from them."""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from rlbr.agents.networks import dense

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class TanhMLP(nn.Module):
    """ppo2's MLP: tanh hidden layers (orthogonal, gain √2), linear output of gain `out_gain`."""

    hidden_dims: tuple[int, ...]
    out_dim: int
    out_gain: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for features in self.hidden_dims:
            x = jnp.tanh(dense(features)(x))
        return dense(self.out_dim, self.out_gain)(x)


class GaussianPolicy(nn.Module):
    """Mean from a tanh MLP (output gain 0.01), state-independent log σ starting at 0; no tanh
    squash (ppo2)."""

    hidden_dims: tuple[int, ...]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        log_std = self.param("log_std", nn.initializers.zeros, (self.act_dim,))
        return TanhMLP(self.hidden_dims, self.act_dim, 0.01)(obs), log_std


class ValueNet(nn.Module):
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return TanhMLP(self.hidden_dims, 1)(obs)[..., 0]


def log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    return jnp.sum(-0.5 * jnp.square((action - mean) / jnp.exp(log_std)) - log_std
                   - _HALF_LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    return jnp.sum(log_std + 0.5 + _HALF_LOG_2PI)


class RunningStats(struct.PyTreeNode):
    """Running mean and variance, merged a batch at a time (VecNormalize's RunningMeanStd)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, shape: tuple[int, ...]) -> RunningStats:
        return cls(jnp.zeros(shape), jnp.ones(shape), jnp.full((), 1e-4, jnp.float32))

    def update(self, x: jax.Array) -> RunningStats:
        mean, var, n = x.mean(0), x.var(0), x.shape[0]
        delta, total = mean - self.mean, self.count + n
        m2 = self.var * self.count + var * n + jnp.square(delta) * self.count * n / total
        return RunningStats(self.mean + delta * n / total, m2 / total, total)


def reverse_recurrence(x: jax.Array, trace: jax.Array) -> jax.Array:
    """A_t = x_t + trace_t·A_{t+1}, A_N = 0, for all t at once (GAE when x is the TD error and
    trace γλ·(1 − done)), as a parallel scan over the affine maps A ↦ x_t + trace_t·A."""

    def compose(later, earlier):
        (d_later, x_later), (d_earlier, x_earlier) = later, earlier
        return d_earlier * d_later, x_earlier + d_earlier * x_later

    return jax.lax.associative_scan(compose, (trace, x), reverse=True)[1]


def standardize(x: jax.Array) -> jax.Array:
    return (x - x.mean()) / (x.std() + 1e-8)


def clipped_surrogate(logp: jax.Array, old_logp: jax.Array, adv: jax.Array, clip: float):
    ratio = jnp.exp(logp - old_logp)
    return jnp.maximum(-adv * ratio, -adv * jnp.clip(ratio, 1.0 - clip, 1.0 + clip)).mean()


def clipped_value_loss(v: jax.Array, v_old: jax.Array, ret: jax.Array, clip: float):
    v_clipped = v_old + jnp.clip(v - v_old, -clip, clip)
    return 0.5 * jnp.maximum(jnp.square(v - ret), jnp.square(v_clipped - ret)).mean()


def clip_global_norm(grads, max_norm: float):
    norm = optax.tree.norm(grads)
    return jax.tree.map(lambda g: g * max_norm / jnp.maximum(norm, max_norm), grads)
