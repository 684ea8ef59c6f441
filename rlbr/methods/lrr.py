"""LRR, likelihood reward redistribution (Xiao and Jiao 2025; methods-new.md §3), on bags.

Each step's reward is a Gaussian N(μ(s, a), σ²(s, a)) from one MLP with two heads. A bag B with
label R is scored by its leave-one-out likelihood: step i's observation is
r̃_i = (R − Σ_{t≠i} ω_t μ_t)/ω_i, held fixed (stop-gradient), and the bag's loss is
Σ_i −log N(r̃_i; μ_i, σ_i²) = Σ_i [δ²/(2ω_i²σ_i²) + ½ log σ_i² + ½ log 2π], δ = R − Σ_t ω_t μ_t.
The μ-gradient of step j is −δ/(ω_j σ_j²): every step moves to close the bag residual, confident
steps most; with σ fixed at 1 it is the gradient of ½ δ², so fixed-σ LRR is least-squares return
decomposition on whole bags. For fixed μ each σ_i² is driven to δ²/ω_i², so σ(s, a) learns how
well the bags containing (s, a) are fitted: a confidence score, exported as `reward_std`
(`predict_std`), never sampled for SAC. SAC trains on μ, computed on the fly for each batch
it samples (as for rrd).

Choices, the paper's body being unreadable ([I] ours, methods-new.md §3.4-§3.6):
- one MLP on concat(s, a) (2 x 256 ReLU) with a μ head and a log σ² head, log σ² soft-clamped
  (softplus) into [logvar_min, logvar_max] = [−10, 10] in label units, so that a perfectly fitted
  bag (δ = 0) has a finite loss;
- Adam 3e-4, 4 whole bags per gradient step drawn ∝ |B|, one gradient step per SAC update
  (rrd's cadence, so the two compare like for like); a bag is padded to a power of two, masked;
- `sigma="fixed"` (σ ≡ 1) is the MSE ablation; `likelihood="marginal"` scores the bag total
  instead, R ~ N(Σ ω μ, Σ ω² σ²) (not the paper's);
- one term per bag: a step in two overlapping bags enters both, gap steps none;
- linear --bag-reward aggregates enter through ω (G^(t−b) for discounted:G) and the label scale
  (|B|·R for mean, so mean on R is sum on |B|·R); LOO terms of steps with ω_i < min_weight are
  skipped (their r̃ would blow up as 1/ω_i) but those steps still enter δ; max and min refused.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from rlbr.agents import sac
from rlbr.buffer import BagTable, ReplayBuffer
from rlbr.methods.diagnostics import RECOVERY_METRICS
from rlbr.methods.onthefly import OnTheFlyReward, pick_bags, whole_bags
from rlbr.methods.rrd import RRDLearner

HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


@dataclasses.dataclass(frozen=True)
class LRRConfig:
    """LRR hyper-parameters (methods-new.md §3.4's proposal; both profiles)."""

    hidden_dims: tuple[int, ...] = (256, 256)
    """MLP hidden layers, ReLU, shared by the μ and log σ² heads."""
    lr: float = 3e-4
    """Adam learning rate."""
    bags_per_step: int = 4
    """Whole bags per gradient step."""
    length_weighted: bool = True
    """Draw bags with probability ∝ |B| (as rrd), else uniformly."""
    sigma: Literal["learned", "fixed"] = "learned"
    """learned: the log σ² head; fixed: σ ≡ 1 (the MSE ablation)."""
    likelihood: Literal["loo", "marginal"] = "loo"
    """loo: the paper's leave-one-out likelihood; marginal: −log N(R; Σ ω μ, Σ ω² σ²)."""
    logvar_min: float = -10.0
    logvar_max: float = 10.0
    """Soft clamp of log σ², label units."""
    min_weight: float = 1e-3
    """Steps with aggregate weight ω below this get no LOO term (discounted:G on long bags)."""
    updates_per_agent_update: float = 1.0
    """Gradient steps per SAC update in a burst."""
    scan_steps: int = 100
    """Most gradient steps per device call."""
    recovery_every: int = 1000
    """Env steps between reward-recovery diagnostics."""
    recovery_steps: int = 5000
    """The diagnostic scores the latest settled steps, this many."""


def soft_clamp(x: jax.Array, low: float, high: float) -> jax.Array:
    """x squeezed smoothly into [low, high] by two softplus hinges (Diaster's clamp)."""
    x = high - nn.softplus(high - x)
    return low + nn.softplus(x - low)


class GaussianReward(nn.Module):
    """(μ, log σ²) of a step's reward from concat(s, a); called with (s, a, s') it gives μ, the
    reward SAC trains on (s' unused)."""

    hidden_dims: tuple[int, ...]
    logvar_min: float
    logvar_max: float
    fixed_sigma: bool

    def setup(self):
        self.trunk = [nn.Dense(f) for f in self.hidden_dims]
        self.head = nn.Dense(2)

    def distribution(self, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = jnp.concatenate([obs, action], axis=-1)
        for layer in self.trunk:
            x = nn.relu(layer(x))
        out = self.head(x)
        if self.fixed_sigma:
            return out[..., 0], jnp.zeros_like(out[..., 1])
        return out[..., 0], soft_clamp(out[..., 1], self.logvar_min, self.logvar_max)

    def __call__(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        return self.distribution(obs, action)[0]


class LRRLearner(RRDLearner):
    """RRDLearner's state (params, Adam, step) around a GaussianReward; `net` gives μ to SAC."""

    @classmethod
    @functools.partial(jax.jit, static_argnums=(0, 2, 3, 4))
    def create(cls, key: jax.Array, obs_dim: int, act_dim: int, config: LRRConfig) -> LRRLearner:
        net = GaussianReward(config.hidden_dims, config.logvar_min, config.logvar_max,
                             config.sigma == "fixed")
        obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
        params = net.init(key, obs, action, obs)
        learner = cls(params=params, opt_state=None, step=jnp.zeros((), jnp.int32), net=net,
                      config=config)
        return learner.replace(opt_state=learner.tx.init(params))


def loo_nll(mu: jax.Array, logvar: jax.Array, weight: jax.Array, mask: jax.Array,
            label: jax.Array, min_weight: float = 1e-3) -> tuple[jax.Array, jax.Array]:
    """The leave-one-out negative log-likelihood of each bag, (..., P) -> (...): Σ_i over real
    steps with ω_i >= min_weight of −log N(r̃_i; μ_i, σ_i²), r̃_i = sg((R − Σ_{t≠i} ω_t μ_t)/ω_i).
    Returns (nll, δ) with δ = R − Σ ω μ."""
    wmu = jnp.where(mask, weight * mu, 0.0)
    delta = label - wmu.sum(-1)
    scored = mask & (weight >= min_weight)
    safe = jnp.where(scored, weight, 1.0)
    loo = jax.lax.stop_gradient((label[..., None] - (wmu.sum(-1, keepdims=True) - wmu)) / safe)
    terms = 0.5 * jnp.square(loo - mu) * jnp.exp(-logvar) + 0.5 * logvar + HALF_LOG_2PI
    return jnp.where(scored, terms, 0.0).sum(-1), delta


def marginal_nll(mu: jax.Array, logvar: jax.Array, weight: jax.Array, mask: jax.Array,
                 label: jax.Array) -> tuple[jax.Array, jax.Array]:
    """−log N(R; Σ ω μ, Σ ω² σ²) of each bag; returns (nll, δ)."""
    delta = label - jnp.where(mask, weight * mu, 0.0).sum(-1)
    var = jnp.where(mask, jnp.square(weight) * jnp.exp(logvar), 0.0).sum(-1)
    return 0.5 * jnp.square(delta) / var + 0.5 * jnp.log(var) + HALF_LOG_2PI, delta


def loss_fn(params, learner: LRRLearner, batch: dict) -> tuple[jax.Array, dict]:
    mu, logvar = learner.net.apply(params, batch["obs"], batch["action"],
                                   method=GaussianReward.distribution)
    if learner.config.likelihood == "marginal":
        nll, delta = marginal_nll(mu, logvar, batch["weight"], batch["mask"], batch["label"])
    else:
        nll, delta = loo_nll(mu, logvar, batch["weight"], batch["mask"], batch["label"],
                             learner.config.min_weight)
    return nll.mean(), {"lrr_loss": nll.mean(), "lrr_residual": jnp.square(delta).mean()}


def update_step(learner: LRRLearner, batch: dict) -> tuple[LRRLearner, dict]:
    grads, metrics = jax.grad(loss_fn, has_aux=True)(learner.params, learner, batch)
    updates, opt_state = learner.tx.update(grads, learner.opt_state)
    learner = learner.replace(params=optax.apply_updates(learner.params, updates),
                              opt_state=opt_state, step=learner.step + 1)
    return learner, metrics


@jax.jit
def update(learner: LRRLearner, batches: dict) -> tuple[LRRLearner, dict]:
    """One gradient step per leading slice of `batches`, in one lax.scan; mean metrics."""
    learner, metrics = jax.lax.scan(update_step, learner, batches)
    return learner, jax.tree.map(jnp.mean, metrics)


@jax.jit
def distribution(learner: LRRLearner, obs: jax.Array, action: jax.Array):
    return learner.net.apply(learner.params, obs, action, method=GaussianReward.distribution)


def mean_std(learner: LRRLearner, buffer: ReplayBuffer, idx: np.ndarray,
             chunk: int = 16384) -> tuple[np.ndarray, np.ndarray]:
    """(μ, σ) of the live absolute steps `idx`, `chunk` at a time, padded like predict_steps."""
    means, stds = [np.zeros(0, np.float32)], [np.zeros(0, np.float32)]
    for start in range(0, len(idx), chunk):
        part = idx[start : start + chunk]
        size = max(256, 1 << (len(part) - 1).bit_length())
        rows = buffer.rows(np.pad(part, (0, size - len(part)), mode="edge"))
        mu, logvar = distribution(learner, buffer.obs[rows], buffer.action[rows])
        means.append(np.asarray(mu)[: len(part)])
        stds.append(np.exp(0.5 * np.asarray(logvar))[: len(part)])
    return np.concatenate(means), np.concatenate(stds)


class LRR(OnTheFlyReward):
    """LRR on bags. Its settings are an LRRConfig (`--lrr.*`); reads what OnTheFlyReward reads."""

    name = "lrr"
    section = "lrr"
    metric_names = sac.METRIC_NAMES + ("lrr_loss", "lrr_residual") + RECOVERY_METRICS
    bag_rewards = ("sum", "mean", "discounted")

    def __init__(self, settings: LRRConfig, run, obs_dim: int, act_dim: int):
        super().__init__(settings, run, obs_dim, act_dim)
        self.lrr: LRRConfig = settings
        self.learner = LRRLearner.create(self.init_key, obs_dim, act_dim, self.lrr)

    def fit(self, buffer: ReplayBuffer, table: BagTable, rng: np.random.Generator,
            steps: int) -> dict[str, float]:
        """`steps` gradient steps on whole bags of `table`, in scans of at most `scan_steps`;
        returns the mean loss and squared bag residual."""
        c, totals = self.lrr, {"lrr_loss": 0.0, "lrr_residual": 0.0}
        for done in range(0, steps, c.scan_steps):
            n = min(c.scan_steps, steps - done)
            pick = pick_bags(table, rng, n * c.bags_per_step, c.length_weighted)
            batches = whole_bags(buffer, table, pick, (n, c.bags_per_step), self.bag_reward)
            self.learner, metrics = update(self.learner, batches)
            for name in totals:
                totals[name] += float(metrics[name]) * n
        return {name: total / steps for name, total in totals.items()}

    def predict_std(self, buffer, lo, hi):
        """σ of the live settled absolute steps [lo, hi): `reward_std` of rlbr redistribute."""
        return mean_std(self.learner, buffer, np.arange(lo, hi))[1]
