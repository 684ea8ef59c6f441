"""SAC networks (methods.md §5): a tanh-squashed Gaussian actor and a vmapped pair of Q networks.

Initialisation follows JaxRL: orthogonal with gain sqrt(2) and zero bias on every layer, except
the actor's mean and log-std heads (gain 1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

_SQRT2 = math.sqrt(2.0)
_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def dense(features: int, gain: float = _SQRT2) -> nn.Dense:
    """A Dense layer with orthogonal weights of gain `gain` and zero biases."""
    init = nn.initializers
    return nn.Dense(features, kernel_init=init.orthogonal(gain), bias_init=init.zeros)


class MLP(nn.Module):
    """ReLU MLP; the last layer stays linear unless `activate_final`."""

    dims: Sequence[int]
    activate_final: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, features in enumerate(self.dims):
            x = dense(features)(x)
            if i + 1 < len(self.dims) or self.activate_final:
                x = nn.relu(x)
        return x


class Actor(nn.Module):
    """State-dependent diagonal Gaussian before the tanh: returns (mean, log_std)."""

    hidden_dims: Sequence[int]
    act_dim: int
    log_std_min: float = -10.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = MLP(self.hidden_dims, activate_final=True)(obs)
        mean = dense(self.act_dim, gain=1.0)(x)
        log_std = jnp.clip(dense(self.act_dim, gain=1.0)(x), self.log_std_min, self.log_std_max)
        return mean, log_std


class QNetwork(nn.Module):
    """Q(s, a) as an MLP on concat(s, a); gain sqrt(2) also on the output layer, as in JaxRL."""

    hidden_dims: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP((*self.hidden_dims, 1))(x)[..., 0]


class DoubleCritic(nn.Module):
    """`num_qs` independent Q networks with stacked parameters: output shape (num_qs, *batch)."""

    hidden_dims: Sequence[int]
    num_qs: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_qs,
        )
        return ensemble(self.hidden_dims)(obs, action)


def sample_tanh_normal(
    mean: jax.Array, log_std: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised a = tanh(mean + std * eps) and its log-density (summed over the last axis).

    The tanh Jacobian uses log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), which stays finite
    where tanh saturates and 1 - tanh^2 would round to zero.
    """
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + jnp.exp(log_std) * eps
    log_prob_u = -0.5 * jnp.square(eps) - log_std - _HALF_LOG_2PI
    log_det = 2.0 * (_LOG2 - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(log_prob_u - log_det, axis=-1)
