"""RRD, randomized return decomposition (Ren et al. 2022; methods.md §7.2), each bag a trajectory.

An MLP reward model r̂(s, a, s') is trained so that the mean of r̂ over K steps drawn from a bag
matches the bag's mean reward: per bag, (mean_{t∈I} r̂_t − R(B)/|B|)², averaged over the bags of
a step (RLBR: "each reward bag treated as an individual trajectory"). SAC then trains on r̂
computed on the fly for every batch it samples, as the RRD code does (rlbr.methods.onthefly, the
part rrd shares with lrr and diaster): nothing is written to the buffer.

Choices, with sources ([C] RRD code, github.com/Stilwell-Git/Randomized-Return-Decomposition;
[P] the RLBR paper; [I] ours):
- input concat(s, a, s − s'): [C]'s sign (s minus the next state), Xavier-uniform kernels, zero
  biases, linear output;
- only settled live bags (end < settled) are targets, so a partial bag never is; a bag is drawn
  with probability ∝ |B| by default, [C]'s effect of picking a trajectory through a random
  transition ([I] for bags, which may overlap or leave gaps), or uniformly;
- the K indices of a bag are distinct when K <= |B| and i.i.d. when K > |B| ([C]); a step in two
  overlapping bags can be drawn for both, gap steps get r̂ and never a target;
- the reward steps of a burst run in `update`, before the loop's SAC burst, and as many of them
  as SAC updates ([C] fuses one reward step into every critic step). So a whole SAC burst sees
  the reward model as it is after this burst's reward steps, where in [C] each critic step sees
  it one reward step older: a lag of at most one burst (`update_every` env steps) [I];
- SAC itself is rlbr's JaxRL SAC (methods.md §7.2 recommends the port), not [C]'s variant;
- linear --bag-reward aggregates (methods-new.md §4.2) [I]: the loss is RRD's on
  x_t = ω_t·r̂_t against s·R(B)/|B|, ω_t the aggregate's step weight (G^(t−b) for discounted:G)
  and s its label scale (|B| for mean), so `mean` on label R is exactly `sum` on label |B|·R;
  max and min are refused (a subset maximum estimates nothing of the bag's).

`rrd-unbiased` (RRDUnbiased, methods-new.md §1) is the same model with the bias correction always
on and, by default, `sampling="subset"`: a bag shorter than K gives all its steps once (K_eff =
|B|, correction 0, the exact loss), a longer one a uniform K-subset with coefficient 1 − K/|B|;
so its expected loss over the draws is exactly the decomposition loss ((Σ ω r̂ − s·R)/|B|)².
Batch losses may be negative (the correction is subtracted); `rrd_loss` logs the uncorrected
squared error.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rlbr.agents import sac
from rlbr.bags import SUM, BagReward
from rlbr.buffer import BagTable, ReplayBuffer
from rlbr.errors import RlbrError
from rlbr.methods.diagnostics import RECOVERY_METRICS
from rlbr.methods.onthefly import OnTheFlyReward, pick_bags


@dataclasses.dataclass(frozen=True)
class RRDConfig:
    """RRD hyper-parameters; both profiles use these defaults, which are the RRD code's.
    Sources: [C] RRD code (common.py, rrd.py, rrd_buffer.py), [I] ours."""

    hidden_dims: tuple[int, ...] = (256, 256)
    """Reward MLP hidden layers, ReLU ([C])."""
    lr: float = 3e-4
    """Adam learning rate ([C] r_lr)."""
    sample_size: int = 64
    """K, steps drawn per bag ([C] rrd_sample_size)."""
    bags_per_step: int = 4
    """Bags per gradient step ([C] rrd_batch_size / rrd_sample_size = 256 / 64)."""
    length_weighted: bool = True
    """Draw bags with probability ∝ |B| ([C], through a random transition), else uniformly."""
    bias_correction: bool = False
    """Subtract coef·Var̂_I(r̂)/K from each bag's loss ([C] rrd_bias_correction, off by default);
    coef = 1 − K/|B| for distinct indices, 1 for i.i.d. ones (see `variance_coef`)."""
    sampling: Literal["code", "subset"] | None = None
    """How a bag shorter than K is drawn: `code` K i.i.d. steps, coefficient 1 ([C]); `subset`
    each of its |B| steps once (K_eff = |B|, coefficient 0: the exact loss). None: code for rrd,
    subset for rrd-unbiased (methods-new.md §1.6) [I]. Bags of at least K steps always give a
    uniform K-subset."""
    updates_per_agent_update: float = 1.0
    """Reward-model steps per SAC update in a burst ([C]: one per critic step)."""
    scan_steps: int = 100
    """Most gradient steps per device call; bounds the host batch ([I])."""
    recovery_every: int = 1000
    """Env steps between reward-recovery diagnostics ([I])."""
    recovery_steps: int = 5000
    """The diagnostic scores the latest settled steps, this many ([I])."""


# --------------------------------------------------------------------- learner (pure JAX)


class RewardNet(nn.Module):
    """r̂(s, a, s') as an MLP on concat(s, a, s − s') ([C]'s sign and Xavier init)."""

    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action, obs - next_obs], axis=-1)
        dense = functools.partial(nn.Dense, kernel_init=nn.initializers.xavier_uniform())
        for features in self.hidden_dims:
            x = nn.relu(dense(features)(x))
        return dense(1)(x)[..., 0]


class RRDLearner(struct.PyTreeNode):
    """The reward model's training state; build it with `RRDLearner.create`. It holds no PRNG
    key: its only randomness is the bag sampling, done in numpy from the key `update` gets."""

    params: Any
    opt_state: optax.OptState
    step: jax.Array
    net: RewardNet = struct.field(pytree_node=False)
    config: RRDConfig = struct.field(pytree_node=False)

    @classmethod
    @functools.partial(jax.jit, static_argnums=(0, 2, 3, 4))
    def create(cls, key: jax.Array, obs_dim: int, act_dim: int, config: RRDConfig) -> RRDLearner:
        net = RewardNet(config.hidden_dims)
        obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
        params = net.init(key, obs, action, obs)
        learner = cls(params=params, opt_state=None, step=jnp.zeros((), jnp.int32), net=net,
                      config=config)
        return learner.replace(opt_state=learner.tx.init(params))

    # Rebuilt from the config, not stored: optax closures compare by identity (see sac.SAC).
    @property
    def tx(self) -> optax.GradientTransformation:
        return optax.adam(self.config.lr)


def bag_loss(predicted: jax.Array, target: jax.Array, var_coef: jax.Array,
             bias_correction: bool) -> tuple[jax.Array, jax.Array]:
    """RRD's loss on r̂ of K drawn steps per bag, (..., K), against R(B)/|B|, (...): the mean
    over bags of (mean_I r̂ − R(B)/|B|)², minus, with `bias_correction`, the mean of
    var_coef · Var̂_I(r̂) / K (sample variance, ddof 1), the estimate of the variance that the
    sampled mean adds to the squared error. Returns (loss, uncorrected squared error)."""
    error = jnp.square(predicted.mean(-1) - target).mean()
    if not bias_correction:
        return error, error
    k = predicted.shape[-1]
    return error - (var_coef * predicted.var(-1, ddof=1)).mean() / k, error


def weighted_bag_loss(predicted: jax.Array, weight: jax.Array, mask: jax.Array,
                      target: jax.Array, var_coef: jax.Array,
                      bias_correction: bool) -> tuple[jax.Array, jax.Array]:
    """`bag_loss` on x = weight·r̂ over the drawn steps where `mask` holds (K_eff of them per
    bag): the mean over bags of (mean_I x − target)², minus, with `bias_correction`, the mean
    of var_coef · Var̂_I(x) / K_eff (ddof 1; 0 when K_eff = 1). Returns (loss, squared error)."""
    x = weight * predicted
    k = jnp.maximum(mask.sum(-1), 1)
    mean = jnp.where(mask, x, 0.0).sum(-1) / k
    error = jnp.square(mean - target).mean()
    if not bias_correction:
        return error, error
    var = jnp.where(mask, jnp.square(x - mean[..., None]), 0.0).sum(-1) / jnp.maximum(k - 1, 1)
    return error - (var_coef * var / k).mean(), error


def loss_fn(params, learner: RRDLearner, batch: dict) -> tuple[jax.Array, jax.Array]:
    predicted = learner.net.apply(params, batch["obs"], batch["action"], batch["next_obs"])
    if "weight" in batch:  # a linear aggregate or subset draws of short bags
        return weighted_bag_loss(predicted, batch["weight"], batch["mask"], batch["target"],
                                 batch["var_coef"], learner.config.bias_correction)
    return bag_loss(predicted, batch["target"], batch["var_coef"], learner.config.bias_correction)


def update_step(learner: RRDLearner, batch: dict) -> tuple[RRDLearner, dict]:
    grads, error = jax.grad(loss_fn, has_aux=True)(learner.params, learner, batch)
    updates, opt_state = learner.tx.update(grads, learner.opt_state)
    learner = learner.replace(params=optax.apply_updates(learner.params, updates),
                              opt_state=opt_state, step=learner.step + 1)
    return learner, {"rrd_loss": error}


@jax.jit
def update(learner: RRDLearner, batches: dict) -> tuple[RRDLearner, dict]:
    """One gradient step per leading slice of `batches` (see `sample_bags`), in one lax.scan;
    returns the learner and the mean uncorrected squared error over the steps."""
    learner, metrics = jax.lax.scan(update_step, learner, batches)
    return learner, jax.tree.map(jnp.mean, metrics)


# --------------------------------------------------------------------- numpy side: sampling


def bag_offsets(rng: np.random.Generator, length: np.ndarray, k: int) -> np.ndarray:
    """(len(length), k) offsets into bags of `length` steps: k distinct ones (a uniform k-subset,
    from the k smallest of i.i.d. keys) where k <= length, k i.i.d. ones elsewhere ([C])."""
    offsets = np.empty((len(length), k), np.int64)
    distinct = k <= length
    short = length[~distinct]
    offsets[~distinct] = rng.integers(0, short[:, None], (len(short), k))
    if distinct.any():
        long = length[distinct]
        keys = rng.random((len(long), int(long.max())))
        keys[np.arange(keys.shape[1]) >= long[:, None]] = np.inf
        offsets[distinct] = np.argpartition(keys, k - 1, axis=1)[:, :k]
    return offsets


def variance_coef(length: np.ndarray, k: int) -> np.ndarray:
    """The factor that makes coef·Var̂_I/K unbiased for the variance of the sampled mean: the
    finite-population 1 − K/|B| for distinct indices, and 1 for i.i.d. ones (K > |B|), where
    1 − K/|B| would go negative ([C] does the same)."""
    return np.where(k <= length, 1.0 - k / length, 1.0).astype(np.float32)


def subset_offsets(rng: np.random.Generator, length: np.ndarray,
                   k: int) -> tuple[np.ndarray, np.ndarray]:
    """(offsets, mask), (len(length), k): a uniform k-subset of each bag of at least k steps,
    and every step once (then padding, masked out) of each shorter one."""
    offsets = np.minimum(np.arange(k), length[:, None] - 1)
    mask = np.arange(k) < length[:, None]
    long = length >= k
    if long.any():
        offsets[long] = bag_offsets(rng, length[long], k)
    return offsets, mask


def sample_bags(buffer: ReplayBuffer, table: BagTable, rng: np.random.Generator,
                shape: tuple[int, ...], k: int, length_weighted: bool, sampling: str = "code",
                bag_reward: BagReward = SUM) -> dict[str, np.ndarray]:
    """Bags of `table` (settled ones) drawn i.i.d. into `shape`, with K steps each: obs, action,
    next_obs (*shape, K, dim), target s·R(B)/|B| and var_coef (*shape); with subset `sampling`
    or a non-sum `bag_reward`, also the steps' aggregate weights ω and the mask of real draws
    (*shape, K). Only bag rewards enter."""
    size = int(np.prod(shape))
    pick = pick_bags(table, rng, size, length_weighted)
    length = table.length[pick]
    if sampling == "code" and bag_reward.kind == "sum":  # RRD as [C] has it
        rows = buffer.rows(table.start[pick, None] + bag_offsets(rng, length, k)).reshape(*shape, k)
        return {"obs": buffer.obs[rows], "action": buffer.action[rows],
                "next_obs": buffer.next_obs[rows],
                "target": (table.reward[pick] / length).astype(np.float32).reshape(shape),
                "var_coef": variance_coef(length, k).reshape(shape)}
    if sampling == "code":
        offsets, mask = bag_offsets(rng, length, k), np.ones((size, k), bool)
        coef = variance_coef(length, k)
    else:
        offsets, mask = subset_offsets(rng, length, k)
        coef = (1.0 - mask.sum(1) / length).astype(np.float32)
    rows = buffer.rows(table.start[pick, None] + offsets).reshape(*shape, k)
    target = bag_reward.label_scale(length) * table.reward[pick] / length
    return {"obs": buffer.obs[rows], "action": buffer.action[rows],
            "next_obs": buffer.next_obs[rows],
            "target": target.astype(np.float32).reshape(shape), "var_coef": coef.reshape(shape),
            "weight": bag_reward.weights(0, offsets).astype(np.float32).reshape(*shape, k),
            "mask": mask.reshape(*shape, k)}


# --------------------------------------------------------------------- the Method


class RRD(OnTheFlyReward):
    """RRD on bags. Its settings are an RRDConfig (`--rrd.*`); reads what OnTheFlyReward reads."""

    name = "rrd"
    section = "rrd"
    metric_names = sac.METRIC_NAMES + ("rrd_loss",) + RECOVERY_METRICS
    bag_rewards = ("sum", "mean", "discounted")

    def __init__(self, settings: RRDConfig, run, obs_dim: int, act_dim: int):
        self.rrd: RRDConfig = self.resolve(settings)
        super().__init__(self.rrd, run, obs_dim, act_dim)
        if self.rrd.bias_correction and self.rrd.sample_size < 2:
            raise RlbrError(f"{self.name}: bias_correction needs sample_size >= 2 "
                            "(a sample variance)")
        self.learner = RRDLearner.create(self.init_key, obs_dim, act_dim, self.rrd)

    @staticmethod
    def resolve(rrd: RRDConfig) -> RRDConfig:
        """The RRDConfig this variant runs: `--rrd.*` with its sampling resolved."""
        return dataclasses.replace(rrd, sampling=rrd.sampling or "code")

    def fit(self, buffer: ReplayBuffer, table: BagTable, rng: np.random.Generator,
            steps: int) -> dict[str, float]:
        """`steps` gradient steps on bags of `table`, in scans of at most `scan_steps` (also
        offline: benchmarks/reward_recovery.py); returns the mean loss."""
        c, total = self.rrd, 0.0
        for done in range(0, steps, c.scan_steps):
            n = min(c.scan_steps, steps - done)
            batches = sample_bags(buffer, table, rng, (n, c.bags_per_step), c.sample_size,
                                  c.length_weighted, c.sampling, self.bag_reward)
            self.learner, metrics = update(self.learner, batches)
            total += float(metrics["rrd_loss"]) * n
        return {"rrd_loss": total / steps}


class RRDUnbiased(RRD):
    """RRD-unbiased (methods-new.md §1): RRD with the bias correction always on, reading
    `--rrd.*`; bags shorter than K are drawn whole unless `rrd.sampling` says `code`."""

    name = "rrd-unbiased"

    @staticmethod
    def resolve(rrd: RRDConfig) -> RRDConfig:
        return dataclasses.replace(rrd, bias_correction=True, sampling=rrd.sampling or "subset")
