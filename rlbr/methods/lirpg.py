"""LIRPG, learning intrinsic rewards for policy gradient (Zheng, Oh, Singh 2018; methods.md §7.4).

An on-policy PPO learner, not SAC. The policy π_θ and its value v_mix train with PPO on the mixed
reward r_mix = c_in·r_in(s, a) + c_ex·r_ex; the intrinsic parameters η (the reward net r_in and an
extrinsic value v_ex) are trained through one policy update: θ' = one Adam step of the mixed PPO
loss, written out so that θ' is a function of η, and η minimises the extrinsic clipped PPO loss of
π_θ' plus the v_ex loss. Sources: [C] the LIRPG code (Hwhitetooth/lirpg, baselines/ppo2), [P] the
LIRPG paper, [I] ours.

- r_ex is the `sac` label, R(B) on the bag's last step and 0 elsewhere ([I]; [C]'s reward_freq is
  the fixed-length case), scaled by the running std of its discounted return, as [C]'s
  VecNormalize does; observations are normalised by running mean and std ([C] VecNormalize);
- the mixed advantage is GAE over the whole rollout, built in-graph from r_in of every rollout
  step, so each minibatch's mixed loss depends on η through all later steps of its episodes ([C]
  COEF_MAT; here a reverse linear recurrence, cut at episode ends and at the rollout's end);
- the policy update is the very Adam step the lookahead forms (same moments, same clipped
  gradient), so the η-step differentiates the real update ([C]); both steps of a minibatch start
  from the same parameters, as [C]'s one session run does;
- `mix`: "intrinsic" is [C]'s default (c_ex = 0: the policy sees only r_in, and r_ex reaches it
  through η), and it is our default because RLBR says it ran the LIRPG code as provided;
  "combined" is [P]'s description, r_in + r_ex (weights ours, [I]: r_ex is return-normalised and
  r_in lies in [−1, 1], so they are of a size);
- rollouts [I]: the loop calls `update_agent` every `update_every` env steps; each full rollout of
  `rollout_steps` steps acted by this policy (raw Gaussian actions and their log-probabilities are
  kept here; the env gets them clipped to [−1, 1]) gets one PPO iteration there, and steps acted
  after it filled begin the next rollout, so none is wasted (PPO's ratio to their stored
  log-probability corrects for the few acted by the previous policy). The loop's `start_steps`
  random steps would come from no policy, which PPO cannot use, so LIRPG opts out of them
  (`random_warmup = False`) and acts on-policy from step 0;
- the values in the GAE are recomputed with the current parameters at the update ([I]; [C] keeps
  the acting-time values, the same ones for a step acted by the current policy); a truncated
  episode bootstraps from v(s') ([I]; [C] treats it as terminal).
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rlbr.agents.ppo import (GaussianPolicy, RunningStats, TanhMLP, ValueNet, clip_global_norm,
                             clipped_surrogate, clipped_value_loss, gaussian_entropy, log_prob,
                             reverse_recurrence, standardize)
from rlbr.buffer import ReplayBuffer
from rlbr.errors import RlbrError
from rlbr.methods.simple import BagEnd

METRICS = ("critic_loss", "actor_loss", "extrinsic_critic_loss", "meta_loss", "intrinsic_reward",
           "approx_kl")
"""critic_loss is v_mix's PPO value loss; meta_loss the extrinsic PPO loss of π_θ'."""


@dataclasses.dataclass(frozen=True)
class LIRPGConfig:
    """LIRPG hyper-parameters; both profiles use these defaults, [C]'s run_mujoco.py and ppo2.py
    (RLBR ran that code; [P]'s only deviation, the combined mix, is `mix`)."""

    mix: typing.Literal["intrinsic", "combined"] = "intrinsic"
    """Reward of the policy: r_in alone ([C] r_ex_coef 0) or r_in + r_ex ([P] "combined")."""
    r_in_coef: float = 1.0
    """c_in ([C] r_in_coef)."""
    hidden_dims: tuple[int, ...] = (64, 64)
    """Every network's tanh MLP: π, v_mix, v_ex, r_in ([C])."""
    rollout_steps: int = 2048
    """Env steps per PPO iteration ([C] nsteps)."""
    num_minibatches: int = 32
    """([C] nminibatches); must divide rollout_steps."""
    epochs: int = 10
    """Passes over a rollout ([C] noptepochs)."""
    gamma: float = 0.99
    """([C])"""
    gae_lambda: float = 0.95
    """([C] lam)"""
    clip: float = 0.2
    """PPO ratio and value clip ([C] cliprange)."""
    ent_coef: float = 0.0
    """([C])"""
    vf_coef: float = 0.5
    """([C])"""
    max_grad_norm: float = 0.5
    """Global-norm clip of both gradients ([C])."""
    policy_lr: float = 3e-4
    """Adam of θ = (π, v_mix), constant ([C] lr_alpha)."""
    intrinsic_lr: float = 1e-4
    """Adam of η = (r_in, v_ex), constant ([C] lr_beta)."""
    adam_eps: float = 1e-5
    """Both Adams ([C])."""

    @property
    def r_ex_coef(self) -> float:
        return 0.0 if self.mix == "intrinsic" else 1.0


# --------------------------------------------------------------------- networks


class IntrinsicReward(nn.Module):
    """r_in(s, a) = tanh(linear(MLP(concat(s, a)))) in [−1, 1] ([C])."""

    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return jnp.tanh(TanhMLP(self.hidden_dims, 1)(jnp.concatenate([obs, action], -1))[..., 0])


# --------------------------------------------------------------------- state


class LIRPGAgent(struct.PyTreeNode):
    """θ = {pi, v} with its hand-written Adam moments, η = {r_in, v_ex} with its optax state, the
    normalisers, the key of the minibatch shuffles and the latest iteration's metrics."""

    theta: Any
    adam_m: Any
    adam_v: Any
    adam_t: jax.Array
    eta: Any
    eta_opt_state: optax.OptState
    obs_stats: RunningStats
    ret_stats: RunningStats
    ret: jax.Array
    """The running discounted r_ex return whose std scales r_ex."""
    key: jax.Array
    metrics: jax.Array
    """METRICS of the latest PPO iteration (NaN before the first)."""
    config: LIRPGConfig = struct.field(pytree_node=False)
    policy: GaussianPolicy = struct.field(pytree_node=False)
    value: ValueNet = struct.field(pytree_node=False)
    reward: IntrinsicReward = struct.field(pytree_node=False)

    @classmethod
    @functools.partial(jax.jit, static_argnums=(0, 2, 3, 4))  # one program, not dozens of eager ops
    def create(cls, key: jax.Array, obs_dim: int, act_dim: int, config: LIRPGConfig) -> LIRPGAgent:
        keys = jax.random.split(key, 5)
        policy, value = GaussianPolicy(config.hidden_dims, act_dim), ValueNet(config.hidden_dims)
        reward = IntrinsicReward(config.hidden_dims)
        obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
        theta = {"pi": policy.init(keys[0], obs), "v": value.init(keys[1], obs)}
        eta = {"r_in": reward.init(keys[2], obs, action), "v_ex": value.init(keys[3], obs)}
        zeros = jax.tree.map(jnp.zeros_like, theta)
        agent = cls(theta=theta, adam_m=zeros, adam_v=zeros, adam_t=jnp.zeros((), jnp.int32),
                    eta=eta, eta_opt_state=None, obs_stats=RunningStats.create((obs_dim,)),
                    ret_stats=RunningStats.create(()), ret=jnp.zeros((), jnp.float32),
                    key=keys[4], metrics=jnp.full(len(METRICS), jnp.nan, jnp.float32),
                    config=config, policy=policy, value=value, reward=reward)
        return agent.replace(eta_opt_state=agent.eta_tx.init(eta))

    # Rebuilt from the config, not stored: optax closures compare by identity (see sac.SAC).
    @property
    def eta_tx(self) -> optax.GradientTransformation:
        c = self.config
        return optax.chain(optax.clip_by_global_norm(c.max_grad_norm),
                           optax.adam(c.intrinsic_lr, eps=c.adam_eps))

    def normalize(self, obs: jax.Array) -> jax.Array:
        s = self.obs_stats
        return jnp.clip((obs - s.mean) / jnp.sqrt(s.var + 1e-8), -10.0, 10.0)


class Rollout(struct.PyTreeNode):
    """One rollout, prepared for the minibatch steps: everything that does not depend on θ or η."""

    obs: jax.Array  # normalised
    action: jax.Array  # raw Gaussian samples
    logp: jax.Array  # at acting time
    r_ex: jax.Array  # scaled
    td_mix: jax.Array  # γ·(1 − terminated)·v_mix(s') − v_mix(s)
    trace: jax.Array  # γλ·(1 − done): how much of A_{t+1} enters A_t
    v_mix: jax.Array
    v_ex: jax.Array
    adv_ex: jax.Array
    ret_ex: jax.Array


# --------------------------------------------------------------------- learner (pure JAX)


def mixed_advantage(r_in: jax.Array, rollout: Rollout, c_in: float, c_ex: float) -> jax.Array:
    """GAE of r_mix = c_in·r_in + c_ex·r_ex with v_mix, over the whole rollout ([C] adv_mix)."""
    return reverse_recurrence(c_in * r_in + c_ex * rollout.r_ex + rollout.td_mix, rollout.trace)


def adam_step(agent: LIRPGAgent, grads):
    """[C]'s lookahead: the Adam step θ' = θ − lr_t·m'/(√v' + ε) as a differentiable function of
    the gradient, with the gradient stopped inside v'. Returns (θ', m', v')."""
    c, t = agent.config, agent.adam_t + 1
    lr = c.policy_lr * jnp.sqrt(1.0 - 0.999 ** t) / (1.0 - 0.9 ** t)
    m = jax.tree.map(lambda m, g: m + (g - m) * 0.1, agent.adam_m, grads)
    v = jax.tree.map(lambda v, g: v + (jnp.square(jax.lax.stop_gradient(g)) - v) * 0.001,
                     agent.adam_v, grads)
    theta = jax.tree.map(lambda p, m, v: p - lr * m / (jnp.sqrt(v) + c.adam_eps), agent.theta, m, v)
    return theta, m, v


def minibatch_step(agent: LIRPGAgent, rollout: Rollout, idx: jax.Array):
    """One policy step on the mixed loss and one η step through it, on minibatch `idx`."""
    c = agent.config
    obs, action, old_logp = rollout.obs[idx], rollout.action[idx], rollout.logp[idx]

    def policy_loss(theta, adv_all):
        adv = adv_all[idx]
        mean, log_std = agent.policy.apply(theta["pi"], obs)
        logp = log_prob(mean, log_std, action)
        actor = clipped_surrogate(logp, old_logp, standardize(adv), c.clip)
        critic = clipped_value_loss(agent.value.apply(theta["v"], obs), rollout.v_mix[idx],
                                    adv + rollout.v_mix[idx], c.clip)
        entropy = gaussian_entropy(log_std)
        kl = 0.5 * jnp.square(logp - old_logp).mean()
        return actor - c.ent_coef * entropy + c.vf_coef * critic, (actor, critic, kl)

    def meta_loss(eta):
        r_in = agent.reward.apply(eta["r_in"], rollout.obs, rollout.action)
        adv_all = mixed_advantage(r_in, rollout, c.r_in_coef, c.r_ex_coef)
        grads, aux = jax.grad(policy_loss, has_aux=True)(agent.theta, adv_all)
        theta, m, v = adam_step(agent, clip_global_norm(grads, c.max_grad_norm))
        mean, log_std = agent.policy.apply(theta["pi"], obs)
        pg_ex = clipped_surrogate(log_prob(mean, log_std, action), old_logp,
                                  standardize(rollout.adv_ex[idx]), c.clip)
        v_ex = clipped_value_loss(agent.value.apply(eta["v_ex"], obs), rollout.v_ex[idx],
                                  rollout.ret_ex[idx], c.clip)
        return pg_ex + c.vf_coef * v_ex, (theta, m, v, (*aux, v_ex, pg_ex, r_in.mean()))

    (_, (theta, m, v, aux)), grads = jax.value_and_grad(meta_loss, has_aux=True)(agent.eta)
    updates, opt_state = agent.eta_tx.update(grads, agent.eta_opt_state, agent.eta)
    actor, critic, kl, v_ex, pg_ex, r_in = aux
    agent = agent.replace(theta=theta, adam_m=m, adam_v=v, adam_t=agent.adam_t + 1,
                          eta=optax.apply_updates(agent.eta, updates), eta_opt_state=opt_state)
    return agent, jnp.stack([critic, actor, v_ex, pg_ex, r_in, kl])


def prepare(agent: LIRPGAgent, batch: dict[str, jax.Array]) -> tuple[LIRPGAgent, Rollout]:
    """Normalise, scale r_ex (updating its return statistics) and compute the old values, the
    extrinsic GAE and the mixed TD terms; returns the agent with new reward statistics."""
    c = agent.config
    done = jnp.logical_or(batch["terminated"], batch["truncated"])

    def discounted(ret, step):
        reward, end = step
        ret = ret * c.gamma + reward
        return jnp.where(end, 0.0, ret), ret

    ret, returns = jax.lax.scan(discounted, agent.ret, (batch["reward"], done))
    ret_stats = agent.ret_stats.update(returns)
    r_ex = jnp.clip(batch["reward"] / jnp.sqrt(ret_stats.var + 1e-8), -10.0, 10.0)
    obs, next_obs = agent.normalize(batch["obs"]), agent.normalize(batch["next_obs"])
    both = jnp.stack([obs, next_obs])
    v_mix, next_v_mix = agent.value.apply(agent.theta["v"], both)
    v_ex, next_v_ex = agent.value.apply(agent.eta["v_ex"], both)
    bootstrap = c.gamma * (1.0 - batch["terminated"])
    trace = c.gamma * c.gae_lambda * (1.0 - done)
    adv_ex = reverse_recurrence(r_ex + bootstrap * next_v_ex - v_ex, trace)
    rollout = Rollout(obs=obs, action=batch["action"], logp=batch["logp"], r_ex=r_ex,
                      td_mix=bootstrap * next_v_mix - v_mix, trace=trace, v_mix=v_mix, v_ex=v_ex,
                      adv_ex=adv_ex, ret_ex=adv_ex + v_ex)
    return agent.replace(ret_stats=ret_stats, ret=ret), rollout


@jax.jit
def update(agent: LIRPGAgent, batch: dict[str, jax.Array]) -> tuple[LIRPGAgent, jax.Array]:
    """One LIRPG iteration on a rollout (`batch`: raw obs, next_obs, action, logp, reward,
    terminated, truncated): `epochs` shuffled passes of minibatch steps, then the observation
    statistics take in the rollout. Returns the agent and the mean of each metric."""
    c = agent.config
    agent, rollout = prepare(agent, batch)
    n = batch["reward"].shape[0]

    def epoch(agent, _):
        key, perm_key = jax.random.split(agent.key)
        order = jax.random.permutation(perm_key, n).reshape(c.num_minibatches, -1)
        agent, metrics = jax.lax.scan(lambda a, idx: minibatch_step(a, rollout, idx),
                                      agent.replace(key=key), order)
        return agent, metrics

    agent, metrics = jax.lax.scan(epoch, agent, length=c.epochs)
    metrics = metrics.mean((0, 1))
    return agent.replace(obs_stats=agent.obs_stats.update(batch["obs"]), metrics=metrics), metrics


@jax.jit
def sample(agent: LIRPGAgent, obs: jax.Array, key: jax.Array):
    """A raw Gaussian action, its log-probability and the next key, in one jitted call."""
    key, noise_key = jax.random.split(key)
    mean, log_std = agent.policy.apply(agent.theta["pi"], agent.normalize(obs))
    action = mean + jnp.exp(log_std) * jax.random.normal(noise_key, mean.shape)
    return action, log_prob(mean, log_std, action), key


@jax.jit
def mean_action(agent: LIRPGAgent, obs: jax.Array) -> jax.Array:
    return jnp.clip(agent.policy.apply(agent.theta["pi"], agent.normalize(obs))[0], -1.0, 1.0)


# --------------------------------------------------------------------- numpy side


class LIRPG(BagEnd):
    """LIRPG with the `sac` label as r_ex. Its settings are an LIRPGConfig (`--lirpg.*`); reads the
    run's buffer size and update interval. `num_updates`
    (SAC's measure) is ignored: a PPO iteration's size is the rollout's."""

    name = "lirpg"
    section = "lirpg"
    normalisable = False  # its agent is not SAC on per-step labels
    metric_names = METRICS
    random_warmup = False

    def __init__(self, settings: LIRPGConfig, run, obs_dim: int, act_dim: int):
        super().__init__(settings, run, obs_dim, act_dim)
        self.lirpg: LIRPGConfig = settings
        n, m = self.lirpg.rollout_steps, self.lirpg.num_minibatches
        if n <= 0 or m <= 0 or n % m:
            raise RlbrError(f"lirpg.num_minibatches ({m}) must divide lirpg.rollout_steps ({n})")
        if run.buffer_size < n + run.update_every:  # else the ring may evict a rollout
            raise RlbrError(f"--buffer-size must hold a rollout and an update interval "
                            f"({n} + {run.update_every} steps) for lirpg")
        capacity = n + run.update_every  # a full rollout waits at most update_every steps
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.logp = np.zeros(capacity, np.float32)
        self.start = 0  # absolute index of the pending rollout's first step
        self.count = 0  # steps acted since then
        self.buffer: ReplayBuffer | None = None

    def attach(self, buffer):
        self.buffer = buffer

    def create_agent(self, key):
        return LIRPGAgent.create(key, self.obs_dim, self.act_dim, self.lirpg)

    def update_agent(self, agent, mirror, buffer, num_updates):
        n = self.lirpg.rollout_steps
        while self.count >= n:
            rows = buffer.rows(np.arange(self.start, self.start + n))
            # copies: a CPU device array may alias numpy memory, read after the shift below
            batch = {"obs": buffer.obs[rows], "next_obs": buffer.next_obs[rows],
                     "action": self.actions[:n].copy(), "logp": self.logp[:n].copy(),
                     "reward": buffer.reward[rows], "terminated": buffer.terminated[rows],
                     "truncated": buffer.truncated[rows]}
            agent, _ = update(agent, batch)
            rest = self.count - n
            self.actions[:rest] = self.actions[n:self.count]
            self.logp[:rest] = self.logp[n:self.count]
            self.start, self.count = self.start + n, rest
        return agent, dict(zip(METRICS, agent.metrics))

    def act(self, agent, obs, key):
        action, logp, key = sample(agent, obs, key)
        action, logp = jax.device_get((action, logp))
        if self.count == 0:
            self.start = self.buffer.total
        index = self.buffer.total - self.start  # the step this action will be stored as
        self.actions[index], self.logp[index], self.count = action, logp, index + 1
        return np.clip(action, -1.0, 1.0), key

    def act_deterministic(self, agent, obs):
        return np.asarray(mean_action(agent, obs))

    def state_dict(self):
        return {"actions": self.actions[:self.count], "logp": self.logp[:self.count],
                "start": self.start, "count": self.count}

    def load_state_dict(self, state):
        self.start, self.count = int(state["start"]), int(state["count"])
        self.actions[:self.count] = state["actions"]
        self.logp[:self.count] = state["logp"]
