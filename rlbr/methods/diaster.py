"""Diaster, difference of implicitly assigned sub-trajectory reward (Lin et al. 2024;
methods-new.md §2), each bag a trajectory.

A GRU S_ψ reads a stretch of steps from a zero hidden state and outputs the stretch's reward (a
Gaussian sample, or its mean in deterministic mode). It is trained so that, for a cut c drawn
uniformly in the bag, prefix and suffix add up to the bag's scaled label ρ = s·R(B)/κ:
(S(τ_b..c) + 1[c < e]·ω_(c+1)·S(τ_c+1..e) − ρ)². Per-step targets are then the differences of S
along the bag, d_t = (y_t − y_(t−1))/ω_t with y_(b−1) = 0 and y_e := ρ, so Σ_t ω_t d_t = ρ exactly
(telescoping), and a Markov MLP r̂_φ(s, a) is regressed on them. SAC trains on κ·r̂_φ computed on
the fly for each batch it samples, as rrd does.

Choices ([D] the Diaster code, github.com/HxLyn3/Diaster; [I] ours, methods-new.md §2.6):
- S: a one-layer GRU on concat(s, a) with a linear head to (μ, log σ²), log σ² soft-clamped
  between two learnable bounds initialised at −10 and 0.5 ([D]); the suffix is the same GRU with
  its hidden state reset to zero at c+1, so one pass gives both halves;
- r̂_φ: MLP on concat(s, a), ReLU, linear output ([D]); Adam for both ([D] 3e-4);
- per bag its own cut c ~ U{b..e} (not one shared by the batch as in [D]); c = e is the whole-bag
  fit S(τ_B) ≈ ρ; padded steps enter neither loss and are never drawn for φ;
- schedule ([D]): every `interval` env steps, draw `bags` bags ∝ |B| with replacement, take
  `psi_steps` gradient steps on ψ (None: the longest bag's length, [D]'s L) each with new cuts,
  compute the targets once (sampled outputs in the default `sample=True`, [D]), then `phi_steps`
  steps on φ, each on `phi_batch` valid steps drawn without replacement;
- scale ([D]): κ = `return_scale` = 10; SAC gets κ·r̂_φ (environment units) unless
  `agent_scaled` (paper profile: SAC gets r̂_φ in label units as in [D]);
- the default profile is sized for a CPU: a GRU of 128 units, 32 bags and at most 100 ψ and φ
  steps per round, where [D] has 256 units, 64 episodes and L (up to 1000) steps;
- linear --bag-reward aggregates through ω (G^(t−b) for discounted:G) and the label scale (|B|
  for mean); steps with ω_t < 1e-3 get no φ target; max and min are refused.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rlbr.agents import sac
from rlbr.buffer import BagTable, ReplayBuffer
from rlbr.methods.diagnostics import RECOVERY_METRICS
from rlbr.methods.onthefly import OnTheFlyReward, pick_bags, whole_bags

MIN_WEIGHT = 1e-3
"""Steps whose aggregate weight is below this get no φ target (their d_t would blow up)."""


@dataclasses.dataclass(frozen=True)
class DiasterConfig:
    """Diaster hyper-parameters: [D] the Diaster code, [I] ours (sized for a CPU)."""

    gru_dim: int = 128
    """S_ψ's GRU width ([D] 256)."""
    hidden_dims: tuple[int, ...] = (256, 256)
    """r̂_φ's MLP hidden layers, ReLU ([D])."""
    lr: float = 3e-4
    """Adam learning rate of ψ and φ ([D])."""
    return_scale: float = 10.0
    """κ: S and r̂_φ learn ρ = R/κ ([D])."""
    agent_scaled: bool = False
    """SAC gets r̂_φ in label units (R/κ, [D]); else κ·r̂_φ, environment units [I]."""
    sample: bool = True
    """S's outputs are reparameterised samples ([D]); False: their means (deterministic)."""
    interval: int = 1000
    """Env steps between training rounds ([D] epired_interval)."""
    bags: int = 32
    """Bags drawn per round, ∝ |B| with replacement ([D] 64 episodes)."""
    psi_steps: int | None = 100
    """ψ gradient steps per round; None: the longest drawn bag's length ([D])."""
    phi_steps: int | None = 100
    """φ gradient steps per round; None: as psi_steps ([D])."""
    phi_batch: int = 64
    """Valid steps per φ gradient step, drawn without replacement ([D])."""
    recovery_every: int = 1000
    """Env steps between reward-recovery diagnostics."""
    recovery_steps: int = 5000
    """The diagnostic scores the latest settled steps, this many."""


PAPER = DiasterConfig(gru_dim=256, bags=64, psi_steps=None, phi_steps=None, agent_scaled=True)
"""The Diaster code's settings, for --profile paper."""


def soft_clamp(x: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    x = high - nn.softplus(high - x)
    return low + nn.softplus(x - low)


class SubTrajectory(nn.Module):
    """S_ψ over padded stretches (..., P, dim) with a reset before position `restart` (...):
    positions up to restart − 1 read the stretch from its first step, later ones from
    `restart`. Returns (μ, log σ²), (..., P)."""

    gru_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, restart: jax.Array):
        x = jnp.concatenate([obs, action], axis=-1)
        lead, steps = x.shape[:-2], x.shape[-2]
        x = x.reshape(-1, steps, x.shape[-1])
        restart = restart.reshape(-1)
        cell = nn.GRUCell(self.gru_dim)
        carry = jnp.zeros((x.shape[0], self.gru_dim))

        def body(cell, carry, inputs):
            xt, t = inputs
            carry = jnp.where((t == restart)[:, None], 0.0, carry)
            carry, out = cell(carry, xt)
            return carry, out

        scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False},
                       in_axes=0, out_axes=1)
        _, h = scan(cell, carry, (jnp.swapaxes(x, 0, 1), jnp.arange(steps)))
        out = nn.Dense(2)(h)
        low = self.param("logvar_low", lambda _: jnp.array(-10.0))
        high = self.param("logvar_high", lambda _: jnp.array(0.5))
        mu, logvar = out[..., 0], soft_clamp(out[..., 1], low, high)
        return mu.reshape(*lead, steps), logvar.reshape(*lead, steps)


class MarkovReward(nn.Module):
    """r̂_φ(s, a) times `scale` (the factor SAC sees); s' is unused."""

    hidden_dims: tuple[int, ...]
    scale: float = 1.0

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array | None = None):
        x = jnp.concatenate([obs, action], axis=-1)
        for f in self.hidden_dims:
            x = nn.relu(nn.Dense(f)(x))
        return self.scale * nn.Dense(1)(x)[..., 0]


class DiasterLearner(struct.PyTreeNode):
    """ψ and φ with their optimisers. `params` / `net` are φ's, scaled for SAC (`update_sac`,
    `predict_steps`); φ trains in label units through `phi_net`."""

    params: Any
    phi_opt: optax.OptState
    psi: Any
    psi_opt: optax.OptState
    net: MarkovReward = struct.field(pytree_node=False)
    phi_net: MarkovReward = struct.field(pytree_node=False)
    s_net: SubTrajectory = struct.field(pytree_node=False)
    config: DiasterConfig = struct.field(pytree_node=False)

    @classmethod
    @functools.partial(jax.jit, static_argnums=(0, 2, 3, 4))
    def create(cls, key, obs_dim: int, act_dim: int, config: DiasterConfig) -> DiasterLearner:
        phi_key, psi_key = jax.random.split(key)
        scale = 1.0 if config.agent_scaled else config.return_scale
        net, phi_net = MarkovReward(config.hidden_dims, scale), MarkovReward(config.hidden_dims)
        s_net = SubTrajectory(config.gru_dim)
        obs, action = jnp.zeros((1, 1, obs_dim)), jnp.zeros((1, 1, act_dim))
        params = phi_net.init(phi_key, obs[0], action[0])
        psi = s_net.init(psi_key, obs, action, jnp.zeros((1,), jnp.int32))
        tx = optax.adam(config.lr)
        return cls(params=params, phi_opt=tx.init(params), psi=psi, psi_opt=tx.init(psi),
                   net=net, phi_net=phi_net, s_net=s_net, config=config)

    @property
    def tx(self) -> optax.GradientTransformation:
        return optax.adam(self.config.lr)


def outputs(learner: DiasterLearner, psi, batch: dict, restart: jax.Array, key: jax.Array):
    """S's outputs y (..., P) with a reset at `restart`: samples, or means without `sample`."""
    mu, logvar = learner.s_net.apply(psi, batch["obs"], batch["action"], restart)
    if not learner.config.sample:
        return mu
    return mu + jax.random.normal(key, mu.shape) * jnp.exp(0.5 * logvar)


def cut_loss(y: jax.Array, cut: jax.Array, length: jax.Array, weight: jax.Array,
             rho: jax.Array) -> jax.Array:
    """Mean over bags of (y_c + 1[c < n−1]·ω_(c+1)·y_(n−1) − ρ)², y from a pass reset at c+1:
    y_c is the prefix 0..c, y_(n−1) the suffix c+1..n−1 (offsets within each bag)."""
    take = lambda a, i: jnp.take_along_axis(a, i[..., None], axis=-1)[..., 0]  # noqa: E731
    prefix, suffix = take(y, cut), take(y, length - 1)
    w_next = take(weight, jnp.minimum(cut + 1, y.shape[-1] - 1))
    total = prefix + jnp.where(cut < length - 1, w_next * suffix, 0.0)
    return jnp.square(total - rho).mean()


def step_targets(y: jax.Array, length: jax.Array, weight: jax.Array, mask: jax.Array,
                 rho: jax.Array) -> jax.Array:
    """d_t = (y_t − y_(t−1))/ω_t over each bag, y_(−1) = 0 and y_(n−1) := ρ: Σ ω_t d_t = ρ.
    Steps outside the bag (and those with ω_t < MIN_WEIGHT) get 0."""
    last = jnp.arange(y.shape[-1]) == (length - 1)[..., None]
    y = jnp.where(last, rho[..., None], y)
    d = jnp.diff(y, axis=-1, prepend=0.0)
    ok = mask & (weight >= MIN_WEIGHT)
    return jnp.where(ok, d / jnp.where(ok, weight, 1.0), 0.0)


def psi_step(batch: dict, learner: DiasterLearner, inputs) -> tuple[DiasterLearner, jax.Array]:
    cut, key = inputs
    rho = batch["label"] / learner.config.return_scale

    def loss(psi):
        y = outputs(learner, psi, batch, cut + 1, key)
        return cut_loss(y, cut, batch["length"], batch["weight"], rho)

    value, grads = jax.value_and_grad(loss)(learner.psi)
    updates, opt = learner.tx.update(grads, learner.psi_opt)
    return learner.replace(psi=optax.apply_updates(learner.psi, updates), psi_opt=opt), value


def phi_step(learner: DiasterLearner, inputs) -> tuple[DiasterLearner, jax.Array]:
    obs, action, target = inputs

    def loss(params):
        return jnp.square(learner.phi_net.apply(params, obs, action) - target).mean()

    value, grads = jax.value_and_grad(loss)(learner.params)
    updates, opt = learner.tx.update(grads, learner.phi_opt)
    return learner.replace(params=optax.apply_updates(learner.params, updates), phi_opt=opt), value


@jax.jit
def train_psi(learner: DiasterLearner, batch: dict, cuts: jax.Array, key: jax.Array):
    """One ψ step per row of `cuts` (steps, bags) on the same bags, in a lax.scan."""
    keys = jax.random.split(key, cuts.shape[0])
    learner, losses = jax.lax.scan(functools.partial(psi_step, batch), learner, (cuts, keys))
    return learner, losses.mean()


@jax.jit
def targets(learner: DiasterLearner, batch: dict, key: jax.Array) -> jax.Array:
    """The step targets of each bag from one pass of S with no reset."""
    never = jnp.full(batch["length"].shape, -1, jnp.int32)
    y = outputs(learner, learner.psi, batch, never, key)
    rho = batch["label"] / learner.config.return_scale
    return step_targets(y, batch["length"], batch["weight"], batch["mask"], rho)


@jax.jit
def train_phi(learner: DiasterLearner, obs, action, target):
    learner, losses = jax.lax.scan(phi_step, learner, (obs, action, target))
    return learner, losses.mean()


class Diaster(OnTheFlyReward):
    """Diaster on bags. Its settings are a DiasterConfig (`--diaster.*`); reads what OnTheFlyReward
    reads."""

    name = "diaster"
    section = "diaster"
    metric_names = sac.METRIC_NAMES + ("diaster_psi_loss", "diaster_phi_loss") + RECOVERY_METRICS
    bag_rewards = ("sum", "mean", "discounted")

    def __init__(self, settings: DiasterConfig, run, obs_dim: int, act_dim: int):
        super().__init__(settings, run, obs_dim, act_dim)
        self.diaster: DiasterConfig = settings
        self.learner = DiasterLearner.create(self.init_key, obs_dim, act_dim, self.diaster)
        self.next_round = 0  # env step from which the next training round is due

    def due(self, env_step):
        """Every `interval` env steps a round is due (and the next one scheduled)."""
        if env_step < self.next_round:
            return False
        self.next_round = env_step + self.diaster.interval
        return True

    def fit(self, buffer: ReplayBuffer, table: BagTable, rng: np.random.Generator,
            steps: int | None = None) -> dict[str, float]:
        """One training round on bags of `table`: `steps` ψ and as many φ steps (None: the
        config's psi_steps and phi_steps); returns the mean losses."""
        c = self.diaster
        pick = pick_bags(table, rng, c.bags, length_weighted=True)
        batch = whole_bags(buffer, table, pick, (c.bags,), self.bag_reward)
        psi_steps = steps or c.psi_steps or int(batch["length"].max())
        phi_steps = steps or c.phi_steps or psi_steps
        cuts = rng.integers(0, batch["length"][None, :], (psi_steps, c.bags)).astype(np.int32)
        key = jax.random.PRNGKey(rng.integers(2**31))
        psi_key, target_key = jax.random.split(key)
        device = {k: v for k, v in batch.items() if k not in ("next_obs",)}
        self.learner, psi_loss = train_psi(self.learner, device, cuts, psi_key)
        target = np.asarray(targets(self.learner, device, target_key))
        valid = np.flatnonzero((batch["mask"] & (batch["weight"] >= MIN_WEIGHT)).reshape(-1))
        size = min(c.phi_batch, len(valid))
        draws = np.stack([rng.choice(valid, size, replace=False) for _ in range(phi_steps)])
        flat = lambda a: a.reshape(-1, *a.shape[2:])[draws]  # noqa: E731
        self.learner, phi_loss = train_phi(self.learner, flat(batch["obs"]),
                                           flat(batch["action"]), target.reshape(-1)[draws])
        return {"diaster_psi_loss": float(psi_loss), "diaster_phi_loss": float(phi_loss)}

    def state_dict(self):
        return {**super().state_dict(), "next_round": self.next_round}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.next_round = int(state["next_round"])

