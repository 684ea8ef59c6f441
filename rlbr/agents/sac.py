"""Soft Actor-Critic as in JaxRL (methods.md §5), as a pure pytree with jitted functions around it.

The agent is one `flax.struct.PyTreeNode`: parameters, optimiser states, log-temperature, its own
PRNG key and a step counter are leaves (so it can be jitted, scanned and serialised whole); the
config and the network modules are static. `update` runs a burst of gradient steps in one
`lax.scan`, sampling every batch on device from a full-capacity replay mirror, so a burst of 1000
updates costs one dispatch.

Episode ends: `discount` is 1 - terminated and is the caller's to provide. A time-limit
truncation keeps discount 1 and still bootstraps; nothing here infers it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rlbr.agents.networks import Actor, DoubleCritic, sample_tanh_normal

BATCH_KEYS = ("obs", "action", "reward", "next_obs", "discount")
METRIC_NAMES = ("critic_loss", "actor_loss", "temperature", "entropy", "q")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters; the defaults are JaxRL's."""

    hidden_dims: tuple[int, ...] = (256, 256)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    temp_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256
    init_temperature: float = 1.0
    target_entropy: float | None = None
    """None: -act_dim / 2, as in JaxRL."""
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    backup_entropy: bool = True
    """Subtract alpha * log pi(a'|s') in the critic target."""
    reward_scale: float = 1.0
    """Multiplies the reward in the critic target (after any method's own normalisation), as the
    SAC paper's reward scale: it sets the reward's weight against the entropy bonus."""


class SAC(struct.PyTreeNode):
    """The whole learner state. Build it with `SAC.create`."""

    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: jax.Array
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    temp_opt_state: optax.OptState
    key: jax.Array
    step: jax.Array
    config: SACConfig = struct.field(pytree_node=False)
    actor: Actor = struct.field(pytree_node=False)
    critic: DoubleCritic = struct.field(pytree_node=False)

    @classmethod
    @functools.partial(jax.jit, static_argnums=(0, 2, 3, 4))  # one program, not dozens of eager ops
    def create(
        cls, key: jax.Array, obs_dim: int, act_dim: int, config: SACConfig = SACConfig()
    ) -> SAC:
        """Fresh networks, target critic = critic, alpha = init_temperature, Adam states at zero."""
        actor = Actor(config.hidden_dims, act_dim, config.log_std_min, config.log_std_max)
        critic = DoubleCritic(config.hidden_dims)
        key, actor_key, critic_key = jax.random.split(key, 3)
        obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
        actor_params = actor.init(actor_key, obs)
        critic_params = critic.init(critic_key, obs, action)
        log_alpha = jnp.log(jnp.asarray(config.init_temperature, jnp.float32))
        agent = cls(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            log_alpha=log_alpha,
            actor_opt_state=None,
            critic_opt_state=None,
            temp_opt_state=None,
            key=key,
            step=jnp.zeros((), jnp.int32),
            config=config,
            actor=actor,
            critic=critic,
        )
        return agent.replace(
            actor_opt_state=agent.actor_tx.init(actor_params),
            critic_opt_state=agent.critic_tx.init(critic_params),
            temp_opt_state=agent.temp_tx.init(log_alpha),
        )

    # Optimisers are rebuilt from the config rather than stored: optax closures compare by
    # identity, and as static fields they would force a recompilation for every new agent.
    @property
    def actor_tx(self) -> optax.GradientTransformation:
        return optax.adam(self.config.actor_lr)

    @property
    def critic_tx(self) -> optax.GradientTransformation:
        return optax.adam(self.config.critic_lr)

    @property
    def temp_tx(self) -> optax.GradientTransformation:
        return optax.adam(self.config.temp_lr)

    @property
    def target_entropy(self) -> float:
        if self.config.target_entropy is None:
            return -self.actor.act_dim / 2
        return self.config.target_entropy


def step_keys(agent: SAC) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The keys of one `update_step`: the agent's next key, the critic target's, the actor's."""
    return tuple(jax.random.split(agent.key, 3))


def soft_value(agent: SAC, next_obs: jax.Array, key: jax.Array) -> jax.Array:
    """min_k Q̄_k(s', a') − α log π(a'|s') (the log-term only with backup_entropy), a' ~ π(s')
    drawn with `key`: the bootstrap of the critic target (methods that add to the target, as
    HC, compute it with the same key and get the same a')."""
    mean, log_std = agent.actor.apply(agent.actor_params, next_obs)
    action, log_prob = sample_tanh_normal(mean, log_std, key)
    value = agent.critic.apply(agent.target_critic_params, next_obs, action).min(axis=0)
    if agent.config.backup_entropy:
        value = value - jnp.exp(agent.log_alpha) * log_prob
    return value


def update_step(agent: SAC, batch: dict[str, jax.Array]) -> tuple[SAC, dict[str, jax.Array]]:
    """One SAC step in JaxRL's order: critic, target, actor (on the new critic), temperature.

    `batch` holds obs (B, obs_dim), action (B, act_dim), reward (B,), next_obs, discount (B,).
    """
    cfg = agent.config
    key, critic_key, actor_key = step_keys(agent)
    alpha = jnp.exp(agent.log_alpha)

    # 1. Critic target from the current actor and the target critic.
    next_q = soft_value(agent, batch["next_obs"], critic_key)
    target_q = cfg.reward_scale * batch["reward"] + cfg.gamma * batch["discount"] * next_q

    # 2. Critic regression: sum over the Q heads, mean over the batch.
    def critic_loss_fn(params):
        q = agent.critic.apply(params, batch["obs"], batch["action"])
        return jnp.square(q - target_q).sum(axis=0).mean(), q.mean()

    critic_grad_fn = jax.value_and_grad(critic_loss_fn, has_aux=True)
    (critic_loss, q_mean), grads = critic_grad_fn(agent.critic_params)
    updates, critic_opt_state = agent.critic_tx.update(grads, agent.critic_opt_state)
    critic_params = optax.apply_updates(agent.critic_params, updates)

    # 3. Polyak averaging, every step.
    target_critic_params = optax.incremental_update(
        critic_params, agent.target_critic_params, cfg.tau
    )

    # 4. Actor against the freshly updated critic.
    def actor_loss_fn(params):
        mean, log_std = agent.actor.apply(params, batch["obs"])
        action, log_prob = sample_tanh_normal(mean, log_std, actor_key)
        q = agent.critic.apply(critic_params, batch["obs"], action).min(axis=0)
        return (alpha * log_prob - q).mean(), -log_prob.mean()

    actor_grad_fn = jax.value_and_grad(actor_loss_fn, has_aux=True)
    (actor_loss, entropy), grads = actor_grad_fn(agent.actor_params)
    updates, actor_opt_state = agent.actor_tx.update(grads, agent.actor_opt_state)
    actor_params = optax.apply_updates(agent.actor_params, updates)

    # 5. Temperature towards the target entropy; the actor's entropy is a constant here.
    def temp_loss_fn(log_alpha):
        return jnp.exp(log_alpha) * (entropy - agent.target_entropy)

    grad = jax.grad(temp_loss_fn)(agent.log_alpha)
    updates, temp_opt_state = agent.temp_tx.update(grad, agent.temp_opt_state)
    log_alpha = optax.apply_updates(agent.log_alpha, updates)

    agent = agent.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=target_critic_params,
        log_alpha=log_alpha,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        temp_opt_state=temp_opt_state,
        key=key,
        step=agent.step + 1,
    )
    metrics = {
        "critic_loss": critic_loss,
        "actor_loss": actor_loss,
        "temperature": alpha,
        "entropy": entropy,
        "q": q_mean,
    }
    return agent, metrics


def sample_batch(
    key: jax.Array,
    data: dict[str, jax.Array],
    oldest: int | jax.Array,
    settled: int | jax.Array,
    capacity: int | jax.Array,
    batch_size: int,
) -> dict[str, jax.Array]:
    """A uniform batch (BATCH_KEYS) of the ring rows oldest..settled-1, drawn inside jit: shared
    by `update` and the methods that run their own scan around `update_step`."""
    offsets = jax.random.randint(key, (batch_size,), 0, settled - oldest)
    rows = (oldest + offsets) % capacity
    return {k: data[k][rows] for k in BATCH_KEYS}


@functools.partial(jax.jit, static_argnames="num_updates")
def update(
    agent: SAC,
    data: dict[str, jax.Array],
    oldest: int | jax.Array,
    settled: int | jax.Array,
    capacity: int | jax.Array,
    num_updates: int,
    reward_scale: float | jax.Array = 1.0,
    reward_shift: float | jax.Array = 0.0,
) -> tuple[SAC, dict[str, jax.Array]]:
    """`num_updates` gradient steps, each on its own uniform batch of the rows oldest..settled-1.

    `data` is the replay mirror: arrays of `capacity` rows (extra columns are ignored); `oldest`
    and `settled` are absolute row counters (settled > oldest), taken modulo capacity, so the
    ring may wrap. The reward column is seen as reward_scale * r + reward_shift (a method's
    running normalisation, applied at sampling time). Returns the agent and each metric's mean
    over the burst.
    """

    def body(agent: SAC, _):
        key, batch_key = jax.random.split(agent.key)
        batch = sample_batch(batch_key, data, oldest, settled, capacity, agent.config.batch_size)
        batch["reward"] = reward_scale * batch["reward"] + reward_shift
        return update_step(agent.replace(key=key), batch)

    agent, metrics = jax.lax.scan(body, agent, length=num_updates)
    return agent, jax.tree.map(jnp.mean, metrics)


@jax.jit
def act(agent: SAC, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sample a ~ pi(.|obs) in [-1, 1]^act_dim (obs: one observation or a batch); returns the
    action and the next key, split inside the same jitted call (an eager split per env step
    would cost as much as the env step)."""
    key, sample_key = jax.random.split(key)
    mean, log_std = agent.actor.apply(agent.actor_params, obs)
    return sample_tanh_normal(mean, log_std, sample_key)[0], key


@jax.jit
def act_deterministic(agent: SAC, obs: jax.Array) -> jax.Array:
    """The evaluation action tanh(mean)."""
    return jnp.tanh(agent.actor.apply(agent.actor_params, obs)[0])


@jax.jit
def q_values(agent: SAC, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Both online Q heads: shape (2, *batch)."""
    return agent.critic.apply(agent.critic_params, obs, action)
