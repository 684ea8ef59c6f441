"""RBT, the Reward Bag Transformer (methods.md §3), and its three ablations.

A transformer reads a bag-aligned window of (s_t, a_t) pairs and gives every step a reward r̂_t;
it is trained so that the r̂ of each whole bag in the window sum to the bag's reward (plus a
next-state loss), and SAC trains on r̂. Departures from the authors' code, all from §6:

- targets are whole bags only (the buffer's bag-aligned windows), never partial bags and never
  step rewards; overlapping bags each give their own term, gap steps get no target;
- the same windows (bag-aligned, within one episode, episode timesteps, padded and masked) serve
  training and relabelling, and relabelling uses every output of one forward pass per window;
- tokens are s_t then a_t, and both heads read the two outputs of step t, which have seen
  s_0..s_t and a_0..a_t (see rlbr.methods.transformer);
- the bidirectional layer scales q·k by 1/sqrt(d), as the paper writes;
- weight decay skips biases and LayerNorm scales;
- ours, not in §6: no timestep embedding by default (`time_embedding`; the paper profile has
  it), as with fixed bags the timestep tells a step's place in its bag.

Window length W: at least `min_window` (several short bags share a window) and at least the
longest bag the protocol can produce (fixed: L, range and arbitrary: HI). Whole-episode bags
(`traj`) have no such bound: W grows, in multiples of `min_window`, to the longest settled bag
seen so far, up to `max_episode_steps` (each new W costs one compilation). A settled bag longer
than `max_episode_steps` raises RlbrError instead of silently never being a target.

Schedule (`update`): nothing until a bag has settled; the first call pre-trains for
`pretrain_steps` and relabels every live settled step. Then every `train_every` env steps:
`train_steps` gradient steps, a relabel of the steps that settled since the previous round, and
the next `refresh_steps` of a rolling refresh that sweeps over every live settled step (so the
refresh costs the same per round at any buffer size; a sweep takes size / refresh_steps rounds).
The steps that settled since the previous round were labelled by the previous model as they
settled; relabelling them at once gives the newest data the new model's r̂ rather than waiting
for the sweep, at a small cost per round (benchmarks/results/speed/).
`label` gives new steps the uniform share R(B)/|B| until the model is first trained and the
model's r̂ afterwards, so SAC never sees unlabelled steps.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

from rlbr.agents import sac
from rlbr.buffer import ReplayBuffer, Windows, lay_windows, next_fit
from rlbr.errors import RlbrError
from rlbr.methods.diagnostics import pearson, recovery
from rlbr.methods.simple import Uniform
from rlbr.methods.transformer import RewardBagTransformer, with_readout
from rlbr.pytrees import restore_pytree

INIT_STREAM = 5
"""Folded into the run seed for the model's initial key, apart from the agent's key."""


@dataclasses.dataclass(frozen=True)
class RBTConfig:
    """RBT hyper-parameters. The defaults are ours, sized for a 2-core CPU; `PAPER` holds the
    published ones. Sources: [P] paper, [C] authors' code, [I] ours."""

    layers: int = 2
    """Causal transformer blocks ([P][C]: 3)."""
    width: int = 64
    """Embedding width, also the q/k width of the bidirectional layer ([P][C]: 256)."""
    heads: int = 2
    """Causal attention heads ([P]: 4, [C]: 1)."""
    mlp_ratio: int = 4
    """MLP inner width / width ([C]: 1024 / 256)."""
    dropout: float = 0.0
    """Embedding, attention and residual dropout ([P][C]: 0.1). Ours is 0: it recovered the
    reward as well at less cost (benchmarks/results/rbt-ablations/)."""
    reward_temperature: float | None = None
    """q·k of the bidirectional layer is divided by this ([P]: sqrt(width); [C]: 1, unscaled);
    None: sqrt(width)."""
    self_bias: float = 10.0
    """Initial value of a learned logit on each step's attention to itself in the bidirectional
    layer (ours; [P][C]: none, i.e. 0). It breaks the layer's flat optimum (transformer.py);
    measured in benchmarks/results/rbt-ablations/."""
    time_embedding: bool = False
    """Add the episode-timestep embedding to the tokens ([P][C]: yes; ours: no). Fixed-length
    bags start at multiples of their length, so the timestep also tells a step's place in its
    bag, and a model that reads it can split a bag's reward by place rather than by what
    happened (benchmarks/results/rbt-ablations/). Runs saved before this field existed had it on
    (config.from_saved)."""
    step_inputs: bool = True
    """The reward head also reads step t's standardised s_t, a_t, s_{t+1}, an MLP embedding of
    s_{t+1} and Gymnasium's terminated flag (ours; [P][C]: no; the paper profile has it off):
    r̂(s_t, a_t, s_{t+1}) in the context of the window, as RRD's r̂(s, a, s'). MuJoCo rewards are
    functions of the step's motion, e.g. Hopper's forward velocity (x_{t+1} - x_t) / dt, which
    the causal outputs of step t can only predict through learned dynamics, and the step that
    ends an episode often differs (Hopper withholds its healthy bonus). r̂_t also gets a linear
    skip from step t's own inputs, which the bidirectional attention would mix with other steps'
    (rbt-nobidir and rbt-none keep it beside their MLP head). With `least_squares_readout` they
    let rbt recover rewards that are functions of the step's motion (benchmarks/results/
    reward-recovery/, rbt-ablations/). Runs saved before this field existed had it off
    (config.from_saved)."""
    beta: float = 1.0
    """Weight of the next-state loss ([C]: 1; [P]: unspecified)."""
    length_weighted: bool = False
    """Weight each bag's squared error by (mean bag length in the batch) / (its length) (ours;
    [P][C]: unweighted). Errors of independent steps add up, so a bag sum's error variance grows
    with its length and these are the least-squares weights; bags of one length keep weight 1.
    It helps with bags of many lengths, e.g. whole episodes (benchmarks/results/rbt-ablations/)."""
    least_squares_readout: bool = True
    """Set r̂'s last affine map (the value column of the bidirectional layer; rbt-nobidir: the
    MLP head's output layer) to the exact minimum of the bag loss over the bags of the newest
    `readout_steps` live settled steps, given the rest of the network, before the first gradient
    step and after each fit (ours; [P][C]: no; the paper profile has it off). That loss is
    quadratic in the map, a weighted least squares on the bags' summed readout inputs, which
    gradient steps approach slowly when bags are long and the reward varies little within them
    (without the solve rbt did not learn walker-walk: benchmarks/results/rbt-ablations/).
    Gradient steps train the rest with the map frozen, since Adam moves every weight by about lr
    a step however small its gradient, and the solved map multiplies that; see `lr` for the rate
    they need. Each solve is one forward pass over those steps, so `readout_interval` and
    `readout_growth` say when a fit solves again."""
    readout_steps: int | None = 100_000
    """How many of the newest live settled steps that least squares takes (None: all); it costs
    one forward pass over them per fit."""
    readout_ridge: float | None = None
    """Ridge of that least squares, relative to the mean diagonal of its normal matrix; None:
    chosen at each solve from 1e-6 ... 10 by the error on every fifth bag held out (ridge_solve),
    as early in a run the bags can be fewer than the inputs (438 on Hopper with `step_inputs`:
    the attended and the skipped ones)."""
    readout_interval: int = 200
    """Solve again after a fit once this many gradient steps have passed since the last solve,
    or when `readout_growth` says so: in the loop (rounds of `train_steps` = 20) at least every
    10th round; offline fits of 200 steps or more solve after each fit."""
    readout_growth: float = 0.1
    """Also solve again after a fit once the steps that settled since the last solve reach this
    fraction of the steps that solve took: often while the buffer is small and its data shift
    fast (a map solved on the random steps goes stale on the policy's data), rarely later."""
    lr: float = 3e-4
    """Peak learning rate, reached after the linear warm-up ([P]: 1e-4). Under the solved
    readout (`least_squares_readout`) a larger rate is unstable, since the solved map amplifies
    every step of the weights it reads (benchmarks/probe_readout.py; measured in
    benchmarks/results/rbt-ablations/)."""
    weight_decay: float = 1e-4
    """AdamW weight decay on kernels and the timestep table ([P][C]: 1e-4)."""
    warmup_steps: int = 100
    """Linear warm-up from 0 ([P]: 100, [C]: 800)."""
    decay_steps: int | None = None
    """Length of a cosine decay to `end_lr` counted from step 0 (then constant); None keeps the
    peak after warm-up, as the model must keep up with new data."""
    end_lr: float = 1e-5
    pack: bool | None = False
    """Lay training windows end to end, several to a row of W steps (ours;
    rlbr.buffer.pack_windows), so that short windows do not leave most of a row as padding: with
    whole-episode bags of episodes much shorter than the longest, a few packed rows hold the bags
    of many (benchmarks/results/rbt-ablations/). False (the default of training runs, whose
    measured results use it): windows alone. True: `batch_size` packed rows a step. None (the
    default of rlbr.offline): chosen at each fit, packing only when it pays, when windows alone
    would be less than `PACK_BELOW` real steps (buffer.window_fill; episodes much shorter than W, as in logged
    data of 20-1000-step episodes with fixed:1000 bags); then a step takes the fewest rows (a
    power of two) that hold about the real steps of `batch_size` windows alone, so it sees as
    many bags at a fraction of the cost (benchmarks/results/offline). Windows of fixed bags in
    episodes longer than W, or of whole episodes of one length, are nearly all real and stay
    unpacked. The windows that relabel, predict and solve the readout are packed by the same
    rule (`tiles`): each window's r̂ is the same, on fewer padded steps."""
    batch_size: int = 16
    """Windows per gradient step, or rows of packed windows with `pack` ([P][C]: 64). A step's cost
    is linear in it; 16 keeps the whole loop on a CPU within 1.5x of `uniform`'s
    (benchmarks/results/speed/)."""
    min_window: int = 100
    """Shortest window, in steps, and the unit W grows by for whole-episode bags ([C]: train 500,
    relabel 100)."""
    max_episode_steps: int = 1000
    """Episode-length cap: the longest window and the timestep table (this + 1 rows)."""
    pretrain_steps: int = 500
    """Gradient steps of the first fit."""
    train_every: int = 1000
    """Env steps between training rounds."""
    train_steps: int = 20
    """Gradient steps per round (one jitted lax.scan): twice the paper's count, on windows of a
    quarter its batch."""
    refresh_steps: int | None = 10_000
    """Live settled steps the rolling refresh relabels per round (None: all of them, as [C]): a
    fixed cost per round at any buffer size; a 100k buffer is swept every 10 rounds, 1M every
    100."""
    relabel_batch: int = 8
    """Windows per forward pass when relabelling and solving the readout. On a CPU small batches
    run faster per window (benchmarks/results/speed/); the paper profile, meant for a GPU, keeps
    64."""
    micro_batches: int = 1
    """Each gradient step's windows go through the model in this many sequential slices whose
    gradients add up to the whole batch's (ours): activation memory falls n-fold, which the paper
    profile's step needs on a machine with less than ~24 GB (benchmarks/results/speed/)."""


PAPER = RBTConfig(
    layers=3, width=256, heads=4, dropout=0.1, lr=1e-4, warmup_steps=100, batch_size=64,
    min_window=500, pretrain_steps=100, train_every=1000, train_steps=10, refresh_steps=None,
    self_bias=0.0, time_embedding=True, step_inputs=False, least_squares_readout=False,
    relabel_batch=64, pack=False,
)
"""[P]: 3 x 256, 4 heads ([C] has 1), dropout 0.1, batch 64, lr 1e-4 (constant after the 100-step
warm-up: the paper names no decay; [C] warms up 1e-4 -> 1e-3 over 800 steps, then cosine to
1e-4), 500-step training windows. "100 pre-training iterations, then 10 after each new
trajectory" and "10,000 total gradient steps" agree when an iteration is one gradient step and a
trajectory is 1000 env steps: 100 + 10 x 990 = 10,000 over a 1e6-step run ([C] takes 400 + 40 per
1000 steps, about 40,000). Every live step is relabelled every 1000 env steps, as in [C], 64
windows per forward pass (a size for a GPU); windows are never packed."""

PACK_BELOW = 0.5
"""RBTConfig.pack = None packs when the mean real fraction of lone windows is below this."""

BATCH_FIELDS = ("obs", "action", "next_obs", "terminated", "timestep", "mask", "segment",
                "bag_lo", "bag_hi", "bag_reward", "bag_mask")
TRAIN_METRICS = ("rbt_loss", "rbt_bag_loss", "rbt_state_loss", "rbt_lr")
RECOVERY_METRICS = ("recovery_pearson", "recovery_pearson_uniform", "recovery_bag_error")


def as_batch(windows: Windows, leading: tuple[int, ...] | None = None) -> dict[str, np.ndarray]:
    """The arrays the model trains on, with the window axis optionally split into `leading`."""
    batch = {f: getattr(windows, f) for f in BATCH_FIELDS}
    if leading is not None:
        batch = {k: v.reshape(*leading, *v.shape[1:]) for k, v in batch.items()}
    return batch


# --------------------------------------------------------------------- learner (pure JAX)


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
        """Eager, not jitted: a jitted init inlines one PRNG program per parameter, which took
        longer to compile than the eager ops (shared by every variant) take to run."""
        model = RewardBagTransformer(
            obs_dim=obs_dim, width=config.width, layers=config.layers, heads=config.heads,
            mlp_ratio=config.mlp_ratio, dropout=config.dropout,
            max_timestep=config.max_episode_steps, bidirectional=bidirectional,
            state_head=state_head, reward_temperature=config.reward_temperature,
            self_bias=config.self_bias, time_embedding=config.time_embedding,
            step_inputs=config.step_inputs)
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
                               terminated=batch["terminated"], **kwargs)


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


# --------------------------------------------------------------------- numpy side: windows in, rewards out


def _window_chunks(windows: Windows, batch: int, whole: bool = False):
    """(slice, padded fields) for `batch` windows at a time; the last chunk is padded with empty
    windows to a power of two to bound compilations (a new bag is labelled with one window), or
    with `whole` to `batch` (one compilation, for passes over many windows, where a part-empty
    chunk costs little)."""
    n = len(windows.index)
    for start in range(0, n, batch):
        m = min(batch, n - start)
        size = batch if whole else min(batch, 1 << (m - 1).bit_length())
        part = slice(start, start + m)
        pad = lambda x: np.concatenate([x, np.zeros((size - m, *x.shape[1:]), x.dtype)])
        yield part, {f: pad(getattr(windows, f)[part]) for f in BATCH_FIELDS}


def predict_windows(learner: RBTLearner, windows: Windows,
                    batch: int = RBTConfig.relabel_batch) -> np.ndarray:
    """r̂ (B, W) of any number of windows, one forward pass per window, `batch` windows per
    call."""
    out = np.zeros(windows.mask.shape, np.float32)
    for part, b in _window_chunks(windows, batch):
        out[part] = np.asarray(predict(learner, b))[:part.stop - part.start]
    return out


@jax.jit
def readout_sums(learner: RBTLearner, batch: dict) -> jax.Array:
    """Each candidate bag's Σ_B [x_t, 1] (B, K, F + 1), x_t the readout inputs: Σ_B r̂ is this
    times [w, b]."""
    _, _, x = forward(learner, learner.params, batch, readout_input=True)
    x = jnp.concatenate([x, jnp.ones_like(x[..., :1])], axis=-1)
    return learner_bag_sums(learner, x, batch)


RIDGE_GRID = 10.0 ** np.arange(-6, 2)
"""Relative ridges the readout's least squares chooses from (RBTConfig.readout_ridge = None)."""


def _normal_equations(phi: np.ndarray, target: np.ndarray, weight: np.ndarray):
    weighted = phi * weight[:, None]
    return weighted.T @ phi, weighted.T @ target


def _ridge(gram: np.ndarray, rhs: np.ndarray, ridge: float) -> np.ndarray:
    scale = max(np.trace(gram) / len(gram), 1e-12)
    return np.linalg.solve(gram + ridge * scale * np.eye(len(gram)), rhs)


def ridge_solve(phi: np.ndarray, target: np.ndarray, weight: np.ndarray,
                ridge: float | None) -> np.ndarray:
    """argmin_x Σ_i weight_i (phi_i·x - target_i)² + ridge · (mean diagonal of the normal
    matrix) · |x|²; ridge None: the RIDGE_GRID value with the lowest weighted error on every
    fifth row when solved on the others (the largest when there are too few rows to hold out)."""
    if ridge is None:
        held = np.arange(len(phi)) % 5 == 0
        if held.all() or not held.any():
            ridge = RIDGE_GRID[-1]
        else:
            fit = _normal_equations(phi[~held], target[~held], weight[~held])  # formed once
            errors = [np.sum(weight[held] * np.square(phi[held] @ _ridge(*fit, r) - target[held]))
                      for r in RIDGE_GRID]
            ridge = RIDGE_GRID[int(np.argmin(errors))]
    return _ridge(*_normal_equations(phi, target, weight), ridge)


def solve_readout(learner: RBTLearner, windows: Windows,
                  batch: int = RBTConfig.relabel_batch) -> RBTLearner:
    """The learner with r̂'s last affine map set to the ridge least-squares minimum of its bag
    loss over the target bags of `windows` (RBTConfig.least_squares_readout)."""
    c = learner.config
    phi = np.concatenate([np.asarray(readout_sums(learner, b), np.float64)[:part.stop - part.start]
                          [windows.bag_mask[part]]
                          for part, b in _window_chunks(windows, batch, whole=True)])
    target = windows.bag_reward[windows.bag_mask].astype(np.float64)
    length = (windows.bag_hi - windows.bag_lo + 1)[windows.bag_mask]
    weight = 1.0 / length if c.length_weighted else np.ones(len(phi))
    solution = ridge_solve(phi, target, weight, c.readout_ridge)
    params = with_readout(learner.params, learner.model.bidirectional,
                          jnp.asarray(solution[:-1], jnp.float32),
                          jnp.asarray(solution[-1], jnp.float32))
    return learner.replace(params=params)


def tiles(buffer: ReplayBuffer, lo: int, hi: int, length: int,
          pack: bool | None = None) -> tuple[Windows, np.ndarray]:
    """buffer.tile_windows(lo, hi, length): the windows and the mask of their positions in
    [lo, hi); with `pack`, laid end to end into as few rows as hold them (next_fit), so that one
    forward pass gives each window the outputs it has alone on fewer padded steps. None packs
    when the windows alone are less than PACK_BELOW real (short episodes against W)."""
    windows, output = buffer.tile_windows(lo, hi, length)
    if pack is None:
        pack = len(windows.index) > 1 and windows.mask.mean() < PACK_BELOW
    if not pack or len(windows.index) == 0:
        return windows, output
    row, offset = next_fit(windows.mask.sum(1), length)
    packed = lay_windows(windows, row, offset, int(row[-1]) + 1)
    packed_output = np.zeros(packed.mask.shape, bool)
    window, position = np.nonzero(output)
    packed_output[row[window], offset[window] + position] = True
    return packed, packed_output


def relabel(learner: RBTLearner, buffer: ReplayBuffer, lo: int, hi: int, length: int,
            batch: int = RBTConfig.relabel_batch, pack: bool | None = False) -> int:
    """Write r̂ on every live settled step in absolute [lo, hi), each once, from one forward
    pass per tiled window (`pack`: see `tiles`); returns the number of steps written."""
    windows, output = tiles(buffer, lo, hi, length, pack)
    reward = predict_windows(learner, windows, batch)
    buffer.write_rewards(windows.index[output], reward[output])
    return int(output.sum())


def uniform_share(buffer: ReplayBuffer, idx: np.ndarray) -> np.ndarray:
    """R(B)/|B| summed over the live bags covering each of the (live, non-empty) steps `idx`:
    the label `uniform` writes."""
    lo, hi = int(idx.min()), int(idx.max()) + 1
    table = buffer.bags()
    near = (table.end >= lo) & (table.start < hi)
    steps, segment = buffer.bag_steps(table.id[near])
    share = table.rate[near][segment]
    inside = (steps >= lo) & (steps < hi)
    total = np.zeros(hi - lo)
    np.add.at(total, steps[inside] - lo, share[inside])
    return total[idx - lo]


# --------------------------------------------------------------------- the Method


class RBT(Uniform):
    """The Reward Bag Transformer; labels like `uniform` until its model is first trained.

    Its settings are an RBTConfig (`--rbt.*`); it reads the run's bag spec (the longest bag sets
    its window) and seed (which seeds the model).
    """

    name = "rbt"
    section = "rbt"
    bag_rewards = ("sum", "mean", "discounted")
    """Linear aggregates (methods-new.md §4.3): the bag loss (and the least-squares readout)
    becomes (Σ_B G^(t−b) r̂_t − R(B))² for discounted:G, and (Σ_B r̂ − |B|·R(B))² for mean;
    max and min are refused."""
    bidirectional = True
    state_head = True
    metric_names = sac.METRIC_NAMES + TRAIN_METRICS + RECOVERY_METRICS

    def __init__(self, settings: RBTConfig, run, obs_dim: int, act_dim: int):
        super().__init__(settings, run, obs_dim, act_dim)
        self.rbt: RBTConfig = settings
        if self.rbt.micro_batches < 1 or self.rbt.batch_size % self.rbt.micro_batches:
            raise RlbrError(f"rbt: micro_batches ({self.rbt.micro_batches}) must divide "
                            f"batch_size ({self.rbt.batch_size})")
        key = jax.random.fold_in(jax.random.PRNGKey(run.seed), INIT_STREAM)
        self.learner = RBTLearner.create(key, obs_dim, act_dim, self.rbt, self.bidirectional,
                                         self.state_head)
        if self.bag_reward.kind == "discounted":
            self.learner = self.learner.replace(bag_gamma=self.bag_reward.gamma)
        bound = run.bags.max_len or 1
        self.window = min(max(self.rbt.min_window, bound), self.rbt.max_episode_steps)
        self.trained = False
        self.last_train = 0  # env step of the last training round
        self.fresh_cursor = 0  # absolute: steps from here on settled after the last round
        self.refresh_cursor = 0  # absolute: where the rolling refresh goes on
        # the last readout solve: gradient step, settled steps, steps it took
        self.solved_step = self.solved_at = self.solved_steps = 0
        self.metrics: dict[str, float] = {}

    def label(self, buffer, bags, lo, hi):
        if not self.trained:
            return super().label(buffer, bags, lo, hi)
        self._relabel(buffer, lo, hi)

    def update(self, buffer, key, env_step):
        c = self.rbt
        if self.trained and env_step - self.last_train < c.train_every:
            return self.metrics
        if not self._fit_window(buffer):
            return self.metrics
        # Before the first fit there is no r̂ to score: the metrics are left out (blank in
        # train.csv, absent in tensorboard) rather than logged as nan.
        held_out = self.recovery(buffer, self.fresh_cursor, buffer.settled) if self.trained else {}
        rng = np.random.default_rng(np.asarray(jax.random.key_data(key)))
        metrics = self.fit(buffer, rng, c.train_steps if self.trained else c.pretrain_steps)
        if self.trained:
            self._relabel(buffer, self.fresh_cursor, buffer.settled)
            self._refresh(buffer)
        else:
            self._relabel(buffer, buffer.oldest, buffer.settled)
        self.trained, self.last_train, self.fresh_cursor = True, env_step, buffer.settled
        self.metrics = {**metrics, **held_out}
        return self.metrics

    def predict(self, buffer, lo, hi):
        windows, output = tiles(buffer, lo, hi, self.window, self.rbt.pack)
        reward = predict_windows(self.learner, windows, self.rbt.relabel_batch)
        out = np.zeros(hi - lo, np.float32)
        out[windows.index[output] - lo] = reward[output]
        return out

    def recovery(self, buffer: ReplayBuffer, lo: int, hi: int) -> dict[str, float]:
        """diagnostics.recovery of r̂ on the live settled steps [lo, hi), with the uniform share's
        Pearson r beside it for reference (empty when there are no such steps). The step reward
        is read here only, never in training."""
        if hi <= lo:
            return {}
        idx = np.arange(lo, hi)
        truth = buffer.step_reward[buffer.rows(idx)]
        return {**recovery(self.predict(buffer, lo, hi), truth, buffer.bags(), lo),
                "recovery_pearson_uniform": pearson(uniform_share(buffer, idx), truth)}

    def _fit_window(self, buffer: ReplayBuffer) -> bool:
        """Grow W to hold the longest settled bag (only whole-episode bags can need it); False
        when no bag has settled yet."""
        c, table = self.rbt, buffer.bags()
        settled = table.end < buffer.settled
        if not settled.any():
            return False
        longest = int(table.length[settled].max())
        if longest > c.max_episode_steps:
            raise RlbrError(f"rbt: a bag of {longest} steps is longer than the longest window, "
                            f"max_episode_steps = {c.max_episode_steps}; raise it")
        if longest > self.window:
            self.window = min(-(-longest // c.min_window) * c.min_window, c.max_episode_steps)
        return True

    def fit(self, buffer: ReplayBuffer, rng: np.random.Generator, steps: int) -> dict[str, float]:
        """`steps` gradient steps, in scans of at most `train_steps`, on freshly drawn windows
        (also offline: benchmarks/reward_recovery.py)."""
        if not self._fit_window(buffer):
            raise RlbrError("rbt: no settled bag to train on")
        c, sums, first = self.rbt, {}, int(self.learner.step)
        if first == 0:
            obs = buffer.obs[buffer.rows(np.arange(buffer.oldest, buffer.settled))]
            self.learner = self.learner.replace(obs_shift=jnp.asarray(obs.mean(0)),
                                                obs_scale=jnp.asarray(np.maximum(obs.std(0), 1e-2)))
        if c.least_squares_readout and first == 0:
            self._solve_readout(buffer)  # the readout is frozen under gradient steps
        rows = self._pack_rows(buffer)
        draw = buffer.sample_windows if rows is None else buffer.pack_windows
        rows = c.batch_size if rows is None else rows
        for done in range(0, steps, c.train_steps):
            n = min(c.train_steps, steps - done)
            windows = self._as_sums(draw(rng, n * rows, self.window))
            self.learner, metrics = update(self.learner, as_batch(windows, (n, rows)))
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
        stale = int(self.learner.step) - self.solved_step >= c.readout_interval
        grown = buffer.settled - self.solved_at >= c.readout_growth * self.solved_steps
        if c.least_squares_readout and (stale or grown):
            self._solve_readout(buffer)
        return {k: v / steps for k, v in sums.items()}

    def _as_sums(self, windows: Windows) -> Windows:
        """The windows with mean labels R(B) read as the sums |B|·R(B) (other aggregates as
        they are)."""
        if self.bag_reward.kind != "mean":
            return windows
        length = windows.bag_hi - windows.bag_lo + 1
        return dataclasses.replace(windows, bag_reward=(windows.bag_reward * length).astype(
            np.float32))

    def _pack_rows(self, buffer: ReplayBuffer) -> int | None:
        """Packed rows per gradient step, or None to draw windows alone (RBTConfig.pack)."""
        c = self.rbt
        if c.pack is not None:
            return c.batch_size if c.pack else None
        fill = buffer.window_fill(self.window)
        if fill >= PACK_BELOW:
            return None
        # 1.25: next-fit leaves part of each row empty (pack_windows)
        rows = 1 << max(int(np.ceil(np.log2(max(c.batch_size * fill * 1.25, 1.0)))), 0)
        rows = -(-rows // c.micro_batches) * c.micro_batches
        return min(rows, c.batch_size)

    def fit_bags(self, buffer, rng, steps):
        return self.fit(buffer, rng, steps)

    def _solve_readout(self, buffer: ReplayBuffer) -> None:
        c = self.rbt
        lo = buffer.oldest if c.readout_steps is None else buffer.settled - c.readout_steps
        lo = max(lo, buffer.oldest)
        windows, _ = tiles(buffer, lo, buffer.settled, self.window, c.pack)
        windows = self._as_sums(windows)
        self.learner = solve_readout(self.learner, windows, c.relabel_batch)
        self.solved_step, self.solved_at = int(self.learner.step), buffer.settled
        self.solved_steps = buffer.settled - lo

    def _relabel(self, buffer: ReplayBuffer, lo: int, hi: int) -> None:
        relabel(self.learner, buffer, lo, hi, self.window, self.rbt.relabel_batch, self.rbt.pack)

    def _refresh(self, buffer: ReplayBuffer) -> None:
        """Relabel the next `refresh_steps` live settled steps (all of them when None); a sweep
        that reaches the newest settled step restarts at the oldest in the next round, since
        every round settles new steps and a cursor waiting to pass `settled` never would."""
        n = buffer.size if self.rbt.refresh_steps is None else self.rbt.refresh_steps
        lo = max(self.refresh_cursor, buffer.oldest)
        hi = min(lo + n, buffer.settled)
        self._relabel(buffer, lo, hi)
        self.refresh_cursor = hi if hi < buffer.settled else buffer.oldest

    def state_dict(self):
        return {"learner": serialization.to_state_dict(self.learner), "window": self.window,
                "trained": self.trained, "last_train": self.last_train,
                "fresh_cursor": self.fresh_cursor, "refresh_cursor": self.refresh_cursor,
                "solved_step": self.solved_step, "solved_at": self.solved_at,
                "solved_steps": self.solved_steps,
                "metrics": dict(self.metrics)}

    def load_state_dict(self, state):
        # as device arrays, like a fresh learner's: the readout solve writes into params with .at
        self.learner = jax.tree.map(jnp.asarray,
                                    restore_pytree(self.learner, state["learner"]))
        self.window, self.trained = int(state["window"]), bool(state["trained"])
        self.last_train, self.fresh_cursor = int(state["last_train"]), int(state["fresh_cursor"])
        self.refresh_cursor = int(state["refresh_cursor"])
        # absent from checkpoints written before readout_growth: solve at the next fit
        self.solved_step, self.solved_at, self.solved_steps = (
            int(state.get(k, 0)) for k in ("solved_step", "solved_at", "solved_steps"))
        self.metrics = {k: float(v) for k, v in state["metrics"].items()}


class RBTNoBidir(RBT):
    """Ablation: an MLP head on each step's output instead of the bidirectional layer."""

    name = "rbt-nobidir"
    bidirectional = False


class RBTNoState(RBT):
    """Ablation: no next-state head, so no next-state loss."""

    name = "rbt-nostate"
    state_head = False


class RBTNone(RBT):
    """Ablation: both of the above."""

    name = "rbt-none"
    bidirectional = False
    state_head = False
