"""Shaping: **our variant** of BiPaRS (Hu et al. 2020; methods.md §7.5), "our BiPaRS-MGL on SAC".

BiPaRS learns how much of a given shaping reward f to use: the lower level trains the policy on
r̃ = r + z_φ(s, a)·f, the upper level moves the weight function z_φ to raise the true return.
BiPaRS has no code, runs on PPO, and RLBR's shaping function for its tasks cannot be recovered,
so everything below is our adaptation to SAC and bags ([I] unless marked):

- r is the bag reward, R(B) on the bag's last step and 0 elsewhere (the `sac` label); the
  task-generic f is R(B)/|B| on every step of B (the `uniform` label; overlapping bags add, gap
  steps get 0). Both live in a (capacity, 2) column of our own, mirrored to the device, so that
  every SAC batch gets r̃ with the current z_φ and nothing is relabelled;
- z_φ(s, a) is an MLP with a sigmoid output in [0, 1] (§7.5), starting near `init_weight`;
- a true critic Q_true (one Q network with a Polyak target) learns Q^π of r alone, without
  SAC's entropy term: the upper objective is the true return;
- upper level (MGL, §7.5): read the policy as one gradient step on the shaped return,
  θ' = θ + α Σ_i ∇_θ log π(a_i|s_i) Q̃_i with Q̃_i = Σ_{t≥i} γ^{t−i} r̃_t along the stored episode,
  so ∇_φ J = α Σ_i w_i Σ_{t≥i} γ^{t−i} f_t ∇_φ z_φ(s_t, a_t), w_i = ⟨g_true, ∇_θ log π(a_i|s_i)⟩.
  g_true = ∇_θ E_s Q_true(s, ã_θ(s)) is taken by reparameterisation (§7.5 writes the score-
  function form of the same gradient, which has far more variance), and all w_i come from one
  Jacobian-vector product. Summing over t first, the φ-loss is −Σ_t f_t z_t W_t with
  W_t = Σ_{i≤t} γ^{t−i} w_i, on whole stored episodes (cut at the oldest live and the newest
  settled step), so no Q̃_i is truncated by a window (for episodes up to `horizon` steps);
- the stored actions are off-policy for π_θ: the MGL step treats the replayed episodes as if
  the current policy had produced them (MGL itself is on-policy);
- upper steps run every `upper_every` env steps, the first one that long after the first burst
  (Q_true has learnt something by then), on episodes drawn by a generator seeded by (run seed,
  upper step), so a resumed run draws what an uninterrupted one does.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rlbr.agents import sac
from rlbr.agents.networks import MLP, QNetwork, sample_tanh_normal
from rlbr.buffer import DeviceMirror, ReplayBuffer, device_scatter
from rlbr.errors import RlbrError
from rlbr.methods.base import Method

RNG_STREAM = 8
"""Seeds the episode sampling of the upper level, apart from every other stream of the run."""
METRICS = ("true_critic_loss", "shaping_weight", "upper_loss")


@dataclasses.dataclass(frozen=True)
class ShapingConfig:
    """Our BiPaRS-MGL hyper-parameters. BiPaRS publishes none for this setting (§7.5, §9), so all
    are ours ([I]); `PAPER` holds the values §7.5 proposes. SAC and Q_true use the run's `--sac.*`."""

    hidden_dims: tuple[int, ...] = (256, 256)
    """Weight network z_φ, ReLU, sigmoid output ([I] §7.5)."""
    init_weight: float = 0.5
    """z_φ at initialisation (a near-zero last layer with this logit as bias) ([I]: the middle
    of [0, 1], where the sigmoid is steepest and either direction is open)."""
    lr: float = 3e-4
    """Adam learning rate of z_φ ([I]; §7.5 proposes 1e-4, with 5x fewer upper steps)."""
    upper_every: int = 200
    """Env steps between upper-level steps ([I]; §7.5 proposes 1000)."""
    episodes: int = 4
    """Stored episodes per upper step ([I]: with 1000-step episodes an upper step then costs
    about 7 SAC updates, under 4% of the lower level at one every 200 env steps)."""
    horizon: int = 1000
    """Longest episode an upper step reads (later steps are cut); 1000 covers MuJoCo and DMC
    ([I]). Windows are the longest episode seen so far, rounded up to a power of two."""


PAPER = ShapingConfig(lr=1e-4, upper_every=1000)
"""§7.5's proposal: one φ-step every 1000 env steps with Adam at 1e-4 ([I], not BiPaRS's)."""


# --------------------------------------------------------------------- learner (pure JAX)


class WeightNet(nn.Module):
    """z_φ(s, a) in [0, 1]: an MLP on concat(s, a) whose last layer starts near zero, so that
    z starts at sigmoid(bias) = init_weight everywhere."""

    hidden_dims: tuple[int, ...]
    init_weight: float

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = MLP(self.hidden_dims, activate_final=True)(jnp.concatenate([obs, action], -1))
        logit = math.log(self.init_weight / (1.0 - self.init_weight))
        head = nn.Dense(1, kernel_init=nn.initializers.orthogonal(1e-2),
                        bias_init=nn.initializers.constant(logit))
        return jax.nn.sigmoid(head(x)[..., 0])


class ShapingAgent(struct.PyTreeNode):
    """SAC on the shaped reward, the true critic and the weight network; `ShapingAgent.create`.
    Its randomness is the SAC agent's key."""

    sac: sac.SAC
    true_params: Any
    true_target_params: Any
    true_opt_state: optax.OptState
    weight_params: Any
    weight_opt_state: optax.OptState
    config: ShapingConfig = struct.field(pytree_node=False)
    true_critic: QNetwork = struct.field(pytree_node=False)
    weight_net: WeightNet = struct.field(pytree_node=False)

    @classmethod
    @functools.partial(jax.jit, static_argnums=(0, 2, 3, 4, 5))
    def create(cls, key: jax.Array, obs_dim: int, act_dim: int, sac_config: sac.SACConfig,
               config: ShapingConfig) -> ShapingAgent:
        sac_key, true_key, weight_key = jax.random.split(key, 3)
        true_critic = QNetwork(sac_config.hidden_dims)
        weight_net = WeightNet(config.hidden_dims, config.init_weight)
        obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
        true_params = true_critic.init(true_key, obs, action)
        weight_params = weight_net.init(weight_key, obs, action)
        agent = cls(sac=sac.SAC.create(sac_key, obs_dim, act_dim, sac_config),
                    true_params=true_params, true_target_params=true_params,
                    true_opt_state=None, weight_params=weight_params, weight_opt_state=None,
                    config=config, true_critic=true_critic, weight_net=weight_net)
        return agent.replace(true_opt_state=agent.true_tx.init(true_params),
                             weight_opt_state=agent.weight_tx.init(weight_params))

    # Rebuilt from the configs, not stored: optax closures compare by identity (see sac.SAC).
    @property
    def true_tx(self) -> optax.GradientTransformation:
        return optax.adam(self.sac.config.critic_lr)

    @property
    def weight_tx(self) -> optax.GradientTransformation:
        return optax.adam(self.config.lr)


def true_critic_step(agent: ShapingAgent, batch: dict, key: jax.Array):
    """One TD step of Q_true on the bag reward (no entropy term), target action from the current
    actor; returns the new (params, target params, optimiser state) and the loss."""
    s = agent.sac
    mean, log_std = s.actor.apply(s.actor_params, batch["next_obs"])
    next_action, _ = sample_tanh_normal(mean, log_std, key)
    next_q = agent.true_critic.apply(agent.true_target_params, batch["next_obs"], next_action)
    target = batch["bag_reward"] + s.config.gamma * batch["discount"] * next_q

    def loss_fn(params):
        return jnp.square(agent.true_critic.apply(params, batch["obs"], batch["action"])
                          - target).mean()

    loss, grads = jax.value_and_grad(loss_fn)(agent.true_params)
    updates, opt_state = agent.true_tx.update(grads, agent.true_opt_state)
    params = optax.apply_updates(agent.true_params, updates)
    target_params = optax.incremental_update(params, agent.true_target_params, s.config.tau)
    return params, target_params, opt_state, loss


@functools.partial(jax.jit, static_argnames="num_updates")
def update(agent: ShapingAgent, data: dict[str, jax.Array], rewards: jax.Array,
           oldest: int | jax.Array, settled: int | jax.Array, capacity: int | jax.Array,
           num_updates: int) -> tuple[ShapingAgent, dict[str, jax.Array]]:
    """`num_updates` lower-level steps: SAC on r + z_φ(s, a)·f of each batch (z_φ frozen), then
    Q_true on r. `rewards` holds (r, f) per ring row and stands in for the mirror's reward
    column, which is never read. Returns the agent and the mean of each metric."""
    data = {**data, "reward": rewards}

    def body(agent: ShapingAgent, _):
        key, batch_key, true_key = jax.random.split(agent.sac.key, 3)
        batch = sac.sample_batch(batch_key, data, oldest, settled, capacity,
                                 agent.sac.config.batch_size)
        bag_reward, shaping = batch["reward"][:, 0], batch["reward"][:, 1]
        z = agent.weight_net.apply(agent.weight_params, batch["obs"], batch["action"])
        new_sac, metrics = sac.update_step(agent.sac.replace(key=key),
                                           {**batch, "reward": bag_reward + z * shaping})
        agent = agent.replace(sac=new_sac)
        params, target_params, opt_state, loss = true_critic_step(
            agent, {**batch, "bag_reward": bag_reward}, true_key)
        agent = agent.replace(true_params=params, true_target_params=target_params,
                              true_opt_state=opt_state)
        return agent, {**metrics, "true_critic_loss": loss, "shaping_weight": z.mean()}

    agent, metrics = jax.lax.scan(body, agent, length=num_updates)
    return agent, jax.tree.map(jnp.mean, metrics)


def log_prob_of(agent: sac.SAC, actor_params, obs: jax.Array, action: jax.Array) -> jax.Array:
    """log π_θ(a|s) of given actions, without the tanh Jacobian, which does not depend on θ."""
    mean, log_std = agent.actor.apply(actor_params, obs)
    u = jnp.arctanh(jnp.clip(action, -1.0 + 1e-6, 1.0 - 1e-6))
    return jnp.sum(-0.5 * jnp.square((u - mean) / jnp.exp(log_std)) - log_std, axis=-1)


def mgl_loss(z: jax.Array, shaping: jax.Array, w: jax.Array, mask: jax.Array,
             gamma: float) -> jax.Array:
    """−Σ_i w_i Σ_{t≥i} γ^{t−i} f_t z_t over episodes (E, L) whose real steps are a `mask`
    prefix, per real step: computed as −Σ_t f_t z_t W_t, W_t = Σ_{i≤t} γ^{t−i} w_i."""
    lag = jnp.arange(z.shape[-1])[:, None] - jnp.arange(z.shape[-1])
    discount = jnp.where(lag >= 0, gamma ** jnp.maximum(lag, 0), 0.0)
    trace = jnp.einsum("ti,ei->et", discount, w * mask)
    return -(shaping * z * trace * mask).sum() / jnp.maximum(mask.sum(), 1)


@jax.jit
def upper_step(agent: ShapingAgent, data: dict[str, jax.Array], rewards: jax.Array,
               oldest: int | jax.Array, settled: int | jax.Array, capacity: int | jax.Array,
               rows: jax.Array, mask: jax.Array) -> tuple[ShapingAgent, jax.Array]:
    """One MGL step of z_φ on the episodes at ring `rows` (E, L), real where `mask`; g_true is
    taken on a uniform replay batch. Returns the agent and the loss."""
    s = agent.sac
    key, batch_key, noise_key = jax.random.split(s.key, 3)
    batch = sac.sample_batch(batch_key, {**data, "reward": rewards}, oldest, settled, capacity,
                             s.config.batch_size)

    def true_return(actor_params):
        mean, log_std = s.actor.apply(actor_params, batch["obs"])
        action, _ = sample_tanh_normal(mean, log_std, noise_key)
        return agent.true_critic.apply(agent.true_params, batch["obs"], action).mean()

    g_true = jax.grad(true_return)(s.actor_params)
    obs, action = data["obs"][rows], data["action"][rows]
    _, w = jax.jvp(lambda p: log_prob_of(s, p, obs, action), (s.actor_params,), (g_true,))

    def loss_fn(params):
        z = agent.weight_net.apply(params, obs, action)
        return mgl_loss(z, rewards[rows, 1], w, mask, s.config.gamma)

    loss, grads = jax.value_and_grad(loss_fn)(agent.weight_params)
    updates, opt_state = agent.weight_tx.update(grads, agent.weight_opt_state)
    agent = agent.replace(sac=s.replace(key=key), weight_opt_state=opt_state,
                          weight_params=optax.apply_updates(agent.weight_params, updates))
    return agent, loss


@jax.jit
def weight(agent: ShapingAgent, obs: jax.Array, action: jax.Array) -> jax.Array:
    """z_φ(s, a) (diagnostics and tests)."""
    return agent.weight_net.apply(agent.weight_params, obs, action)


# --------------------------------------------------------------------- numpy side


def episode_windows(buffer: ReplayBuffer, rng: np.random.Generator, count: int,
                    length: int) -> tuple[np.ndarray, np.ndarray]:
    """Ring rows (count, length) of the episodes of `count` uniform settled steps, each from its
    first live step, and the mask of the steps that are settled and in that episode."""
    idx = rng.integers(buffer.oldest, buffer.settled, count)
    start = np.maximum(idx - buffer.step[buffer.rows(idx)], buffer.oldest)
    index = start[:, None] + np.arange(length)
    clipped = np.minimum(index, buffer.settled - 1)
    episode = buffer.episode[buffer.rows(clipped)]
    mask = (index < buffer.settled) & (episode == episode[:, :1])
    return buffer.rows(clipped).astype(np.int32), mask


class Shaping(Method):
    """Our BiPaRS-MGL on SAC. Its settings are a ShapingConfig (`--shaping.*`); reads the run's
    SAC config and seed."""

    name = "shaping"
    section = "shaping"
    normalisable = False  # its agent is not SAC on per-step labels
    metric_names = sac.METRIC_NAMES + METRICS

    def __init__(self, settings: ShapingConfig, run, obs_dim: int, act_dim: int):
        super().__init__(settings, run, obs_dim, act_dim)
        self.shaping: ShapingConfig = settings
        if not 0.0 < self.shaping.init_weight < 1.0:
            raise RlbrError(f"shaping.init_weight must lie in (0, 1) (a sigmoid's output), got "
                            f"{self.shaping.init_weight}")
        self.rewards: np.ndarray | None = None  # (capacity, 2): r and f per ring row
        self.device: jax.Array | None = None  # its device copy
        self.seen = 0  # absolute: rows before this belong to stored transitions
        self.dirty = (0, 0)  # absolute [lo, hi) of rows changed since the last upload
        self.longest = 1  # longest episode seen (so far cut at horizon)
        self.next_upper: int | None = None  # env step of the next upper step
        self.upper_count = 0  # upper steps taken
        self.upper_loss = 0.0  # of the latest upper step

    def label(self, buffer, bags, lo, hi):
        if self.rewards is None:
            self.rewards = np.zeros((buffer.capacity, 2), np.float32)
        new = buffer.rows(np.arange(self.seen, buffer.total))
        self.rewards[new] = 0.0  # rows of new transitions: stale values of evicted ones go
        if len(new):
            self.longest = max(self.longest, int(buffer.step[new].max()) + 1)
        np.add.at(self.rewards[:, 0], buffer.rows(bags.end), bags.reward)
        idx, segment = buffer.bag_steps(bags.id)
        share = bags.rate.astype(np.float32)
        np.add.at(self.rewards[:, 1], buffer.rows(idx), share[segment])
        first = min(self.seen, int(bags.start.min())) if len(bags.id) else self.seen
        dlo, dhi = self.dirty
        self.dirty = (min(dlo, first) if dhi > dlo else first, buffer.total)
        self.seen = buffer.total

    def sync(self, buffer: ReplayBuffer) -> jax.Array:
        """The device copy of `rewards`: uploaded whole when missing (first use, after a
        restore), else only the rows changed since the last call."""
        if self.device is None:
            self.device = jnp.asarray(self.rewards)
        else:
            lo, hi = max(self.dirty[0], buffer.oldest), self.dirty[1]
            if hi > lo:
                row = self._rows(lo, hi)
                (self.device,) = device_scatter()((self.device,), row, (self.rewards[row],))
        self.dirty = (0, 0)
        return self.device

    _rows = DeviceMirror._rows  # rows of absolute [lo, hi), padded to a power of two

    @property
    def capacity(self) -> int:  # what _rows wraps by
        return len(self.rewards)

    def create_agent(self, key):
        return ShapingAgent.create(key, self.obs_dim, self.act_dim, self.run.sac, self.shaping)

    def update_agent(self, agent, mirror, buffer, num_updates):
        c = self.shaping
        rewards = self.sync(buffer)
        where = (mirror.oldest, mirror.settled, mirror.capacity)
        agent, metrics = update(agent, mirror.arrays, rewards, *where, num_updates)
        if self.next_upper is None:
            self.next_upper = buffer.total + c.upper_every
        elif buffer.total >= self.next_upper:
            length = min(c.horizon, 1 << (min(self.longest, c.horizon) - 1).bit_length())
            rng = np.random.default_rng([self.run.seed, RNG_STREAM, self.upper_count])
            rows, mask = episode_windows(buffer, rng, c.episodes, length)
            agent, loss = upper_step(agent, mirror.arrays, rewards, *where, rows, mask)
            self.upper_loss, self.upper_count = float(loss), self.upper_count + 1
            self.next_upper += c.upper_every
        if self.upper_count:  # no upper_loss before the first upper step
            metrics = {**metrics, "upper_loss": self.upper_loss}
        return agent, metrics

    def act(self, agent, obs, key):
        return super().act(agent.sac, obs, key)

    def act_deterministic(self, agent, obs):
        return super().act_deterministic(agent.sac, obs)

    def state_dict(self):
        return {"rewards": np.zeros((0, 2), np.float32) if self.rewards is None else self.rewards,
                "seen": self.seen, "longest": self.longest,
                "next_upper": -1 if self.next_upper is None else self.next_upper,
                "upper_count": self.upper_count, "upper_loss": self.upper_loss}

    def load_state_dict(self, state):
        rewards = np.asarray(state["rewards"], np.float32)
        self.rewards = rewards.copy() if len(rewards) else None
        self.device, self.dirty = None, (0, 0)
        self.seen, self.longest = int(state["seen"]), int(state["longest"])
        self.next_upper = None if int(state["next_upper"]) < 0 else int(state["next_upper"])
        self.upper_count, self.upper_loss = int(state["upper_count"]), float(state["upper_loss"])
