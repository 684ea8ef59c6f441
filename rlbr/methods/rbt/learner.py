"""RBT's learner, pure JAX: the training state, the bag and next-state losses, the jitted
gradient update and the forward pass that gives r̂.

A batch is a dict of window arrays (`as_batch` of rlbr.buffer.Windows): every whole bag in a
window is a target, its r̂ summed over the bag (`bag_sums`, or `discounted_bag_sums` for
--bag-reward discounted:G) against its reward.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rlbr.buffer import Windows
from rlbr.methods.rbt.block_attention import balance_rows, bucket, open_tiles, padded
from rlbr.methods.rbt.config import BLOCK_BELOW, RBTConfig
from rlbr.methods.rbt.transformer import RewardBagTransformer, with_readout

BATCH_FIELDS = ("obs", "action", "next_obs", "terminated", "timestep", "mask", "segment",
                "bag_lo", "bag_hi", "bag_reward", "bag_mask")
"""The Windows fields the model reads."""
TRAIN_METRICS = ("rbt_loss", "rbt_bag_loss", "rbt_state_loss", "rbt_lr")
"""The metrics `update` returns."""


def as_batch(windows: Windows, leading: tuple[int, ...] | None = None,
             config: RBTConfig | None = None) -> dict[str, np.ndarray]:
    """The arrays the model trains on, with the window axis optionally split into `leading`
    (the last of them the rows of one forward pass); with `config`, also block attention's
    tile list where it pays (`with_pairs`)."""
    batch = {f: getattr(windows, f) for f in BATCH_FIELDS}
    if leading is not None:
        batch = {k: v.reshape(*leading, *v.shape[1:]) for k, v in batch.items()}
    return batch if config is None else with_pairs(batch, config)


def with_pairs(batch: dict[str, np.ndarray], config: RBTConfig,
               force: bool = False) -> dict[str, np.ndarray]:
    """`batch` with "pairs", the open tiles of each forward pass's rows (one padded list per
    leading index, all of one length), when block attention applies (no dropout, one
    micro-batch, rows of two tiles or more) and its scores are under BLOCK_BELOW of the dense
    ones (rows x tokens²), or where it applies with `force` (to measure it); else `batch`.
    With leading indices (gradient steps), the rows are first dealt out among them to balance
    their tile counts (balance_rows): each step still takes `rows` of the batch's rows."""
    tile = config.attention_tile
    segment = batch["segment"]
    leading, (rows, length) = segment.shape[:-2], segment.shape[-2:]
    under_two_tiles = length < tile  # 2 tokens a step
    if not tile or config.dropout > 0 or config.micro_batches > 1 or (
            under_two_tiles and not force):
        return batch
    flat = {k: v.reshape(-1, *v.shape[len(leading):][1:]) for k, v in batch.items()}
    found = open_tiles(flat["segment"], flat["mask"], tile)
    steps = len(flat["segment"]) // rows
    order = balance_rows(np.bincount(found[:, 0], minlength=steps * rows), steps)
    where = np.argsort(order)[found[:, 0]]  # each found row's place after the deal
    step, found = where // rows, np.concatenate([where[:, None] % rows, found[:, 1:]], 1)
    size = bucket(int(np.bincount(step, minlength=steps).max()))
    if not force and size * tile ** 2 >= BLOCK_BELOW * rows * (2 * length) ** 2:
        return batch
    pairs = np.stack([padded(found[step == k], size) for k in range(steps)])
    dealt = {k: v[order].reshape(*leading, rows, *v.shape[1:]) for k, v in flat.items()}
    return {**dealt, "pairs": pairs.reshape(*leading, size, 4)}


class RBTLearner(struct.PyTreeNode):
    """The reward model's whole training state; build it with `RBTLearner.create`."""

    params: Any
    opt_state: optax.OptState
    key: jax.Array
    step: jax.Array
    obs_shift: jax.Array
    obs_scale: jax.Array
    """Observations (and next-state targets) enter the model as (obs - shift) / scale: raw MuJoCo
    velocities span orders of magnitude. Set from the data before the first gradient step."""
    model: RewardBagTransformer = struct.field(pytree_node=False)
    config: RBTConfig = struct.field(pytree_node=False)
    bag_gamma: float = struct.field(pytree_node=False, default=1.0)
    """G of --bag-reward discounted:G: a bag's Σ_B r̂ becomes Σ_B G^(t−b) r̂_t (1: the sum)."""

    @classmethod
    def create(cls, key: jax.Array, obs_dim: int, act_dim: int, config: RBTConfig,
               bidirectional: bool = True, state_head: bool = True) -> RBTLearner:
        """Eager, not jitted: a jitted init inlines one PRNG program per parameter, which takes
        longer to compile than the eager ops (shared by every variant) take to run."""
        # chunked attention goes row by row: it pays on a CPU's cache, and would idle a GPU
        model = RewardBagTransformer(
            obs_dim=obs_dim, width=config.width, layers=config.layers, heads=config.heads,
            mlp_ratio=config.mlp_ratio, dropout=config.dropout,
            max_timestep=config.max_episode_steps, bidirectional=bidirectional,
            state_head=state_head, reward_temperature=config.reward_temperature,
            self_bias=config.self_bias, time_embedding=config.time_embedding,
            step_inputs=config.step_inputs, attention_tile=config.attention_tile,
            attention_chunk=config.attention_chunk if jax.default_backend() == "cpu" else 0)
        key, init_key = jax.random.split(key)
        params = model.init(init_key, jnp.zeros((1, 1, obs_dim)), jnp.zeros((1, 1, act_dim)),
                            jnp.zeros((1, 1), jnp.int32), jnp.ones((1, 1), bool),
                            next_obs=jnp.zeros((1, 1, obs_dim)),
                            terminated=jnp.zeros((1, 1), bool))
        learner = cls(params=params, opt_state=None, key=key, step=jnp.zeros((), jnp.int32),
                      obs_shift=jnp.zeros(obs_dim), obs_scale=jnp.ones(obs_dim), model=model,
                      config=config)
        return learner.replace(opt_state=learner.tx.init(params))

    def normalize(self, obs: jax.Array) -> jax.Array:
        return (obs - self.obs_shift) / self.obs_scale

    # Rebuilt from the config, not stored: optax closures compare by identity (see sac.SAC).
    @property
    def schedule(self) -> optax.Schedule:
        c = self.config
        if c.decay_steps is None:
            return optax.linear_schedule(0.0, c.lr, c.warmup_steps)
        return optax.warmup_cosine_decay_schedule(0.0, c.lr, c.warmup_steps, c.decay_steps,
                                                  c.end_lr)

    @property
    def tx(self) -> optax.GradientTransformation:
        decay = lambda params: jax.tree.map(lambda p: p.ndim >= 2, params)
        return optax.adamw(self.schedule, weight_decay=self.config.weight_decay, mask=decay)


def bag_sums(values: jax.Array, mask: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """Σ values over window positions lo..hi (inclusive), (B, W, ...) x (B, K) -> (B, K, ...),
    from one masked cumulative sum: cs[hi + 1] - cs[lo]."""
    trailing = (1,) * (values.ndim - 2)
    mask, lo, hi = mask.reshape(*mask.shape, *trailing), lo.reshape(*lo.shape, *trailing), \
        hi.reshape(*hi.shape, *trailing)
    cs = jnp.cumsum(jnp.where(mask, values, 0.0), axis=1)
    cs = jnp.pad(cs, ((0, 0), (1, 0)) + ((0, 0),) * len(trailing))
    return jnp.take_along_axis(cs, hi + 1, axis=1) - jnp.take_along_axis(cs, lo, axis=1)


def discounted_bag_sums(values: jax.Array, mask: jax.Array, lo: jax.Array, hi: jax.Array,
                        gamma: float) -> jax.Array:
    """Σ_{t=lo..hi} gamma^(t−lo) values_t, shaped as bag_sums, from one masked reverse
    discounted cumulative sum Z_p = Σ_{t>=p} gamma^(t−p) v_t: Z[lo] − gamma^(hi−lo+1) Z[hi+1]
    (no division by small powers of gamma)."""
    trailing = (1,) * (values.ndim - 2)
    mask = mask.reshape(*mask.shape, *trailing)
    v = jnp.where(mask, values, 0.0)

    def back(z, x):
        z = x + gamma * z
        return z, z

    _, z = jax.lax.scan(back, jnp.zeros_like(v[:, 0]), jnp.swapaxes(v, 0, 1), reverse=True)
    z = jnp.pad(jnp.swapaxes(z, 0, 1), ((0, 0), (0, 1)) + ((0, 0),) * len(trailing))
    lo, hi = lo.reshape(*lo.shape, *trailing), hi.reshape(*hi.shape, *trailing)
    decay = jnp.power(gamma, (hi - lo + 1).astype(values.dtype))
    return jnp.take_along_axis(z, lo, axis=1) - decay * jnp.take_along_axis(z, hi + 1, axis=1)


def learner_bag_sums(learner: RBTLearner, values: jax.Array, batch: dict) -> jax.Array:
    """The bags' sums of `values` as the bag reward weighs them (learner.bag_gamma)."""
    if learner.bag_gamma == 1.0:
        return bag_sums(values, batch["mask"], batch["bag_lo"], batch["bag_hi"])
    return discounted_bag_sums(values, batch["mask"], batch["bag_lo"], batch["bag_hi"],
                               learner.bag_gamma)


def forward(learner: RBTLearner, params, batch: dict, **kwargs):
    """The model on a batch of windows (as_batch), observations standardised."""
    return learner.model.apply(params, learner.normalize(batch["obs"]), batch["action"],
                               batch["timestep"], batch["mask"], batch["segment"],
                               next_obs=learner.normalize(batch["next_obs"]),
                               terminated=batch["terminated"], pairs=batch.get("pairs"),
                               **kwargs)


def loss_fn(params, learner: RBTLearner, batch: dict, key: jax.Array, deterministic: bool = False,
            counts: tuple[jax.Array, jax.Array, jax.Array] | None = None):
    """Mean over real bags of (Σ_B r̂ - R(B))² (each weighted by mean length / |B| with
    `length_weighted`), plus beta x the next-state MSE over real steps. `counts` (real bags, real
    steps, steps in real bags) are the denominators when `batch` is one slice of a larger batch;
    by default the batch's own."""
    reward, next_obs = forward(learner, params, batch, deterministic=deterministic,
                               rngs={"dropout": key})
    bags, steps, bag_steps = real_counts(batch) if counts is None else counts
    errors = jnp.square(learner_bag_sums(learner, reward, batch) - batch["bag_reward"])
    if learner.config.length_weighted:
        errors = errors * (bag_steps / bags) / (batch["bag_hi"] - batch["bag_lo"] + 1)
    bag_loss = jnp.where(batch["bag_mask"], errors, 0.0).sum() / bags
    state_loss = jnp.zeros(())
    if next_obs is not None:
        se = jnp.square(next_obs - learner.normalize(batch["next_obs"])).mean(-1)
        state_loss = jnp.where(batch["mask"], se, 0.0).sum() / steps
    loss = bag_loss + learner.config.beta * state_loss
    return loss, {"rbt_loss": loss, "rbt_bag_loss": bag_loss, "rbt_state_loss": state_loss}


def real_counts(batch: dict) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Real bags, real steps, and the steps of the real bags (each bag's length summed)."""
    length = jnp.where(batch["bag_mask"], batch["bag_hi"] - batch["bag_lo"] + 1, 0)
    return (jnp.maximum(batch["bag_mask"].sum(), 1), jnp.maximum(batch["mask"].sum(), 1),
            jnp.maximum(length.sum(), 1))


def gradients(learner: RBTLearner, batch: dict, key: jax.Array) -> tuple[Any, dict]:
    """The batch loss's gradient, accumulated over `micro_batches` slices in a lax.scan (each
    slice's terms already divided by the whole batch's counts, so the slices simply add up)."""
    grad_fn = jax.grad(loss_fn, has_aux=True)
    n = learner.config.micro_batches
    if n == 1:
        return grad_fn(learner.params, learner, batch, key)
    counts = real_counts(batch)
    slices = jax.tree.map(lambda x: x.reshape(n, x.shape[0] // n, *x.shape[1:]), batch)

    def slice_grad(inputs):
        return grad_fn(learner.params, learner, *inputs, False, counts)

    def add_slice(total, inputs):
        return jax.tree.map(jnp.add, total, slice_grad(inputs)), None

    inputs = (slices, jax.random.split(key, n))
    first = jax.eval_shape(slice_grad, jax.tree.map(lambda x: x[0], inputs))
    return jax.lax.scan(add_slice, jax.tree.map(jnp.zeros_like, first), inputs)[0]


def update_step(learner: RBTLearner, batch: dict) -> tuple[RBTLearner, dict]:
    key, dropout_key = jax.random.split(learner.key)
    grads, metrics = gradients(learner, batch, dropout_key)
    updates, opt_state = learner.tx.update(grads, learner.opt_state, learner.params)
    if learner.config.least_squares_readout:  # solve_readout sets it; gradients train the rest
        updates = with_readout(updates, learner.model.bidirectional, 0.0, 0.0)
    metrics["rbt_lr"] = learner.schedule(learner.step)
    learner = learner.replace(params=optax.apply_updates(learner.params, updates),
                              opt_state=opt_state, key=key, step=learner.step + 1)
    return learner, metrics


@jax.jit
def update(learner: RBTLearner, batches: dict) -> tuple[RBTLearner, dict]:
    """One gradient step per leading slice of `batches` (as_batch of (steps, batch) windows),
    all in one lax.scan; returns the learner and each metric's mean over the steps."""
    learner, metrics = jax.lax.scan(update_step, learner, batches)
    return learner, jax.tree.map(jnp.mean, metrics)


@jax.jit
def predict(learner: RBTLearner, batch: dict) -> jax.Array:
    """r̂ (B, W) of a batch of windows (as_batch), dropout off."""
    return forward(learner, learner.params, batch)[0]
