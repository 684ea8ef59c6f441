"""The pure-JAX agent of our HC port (HC-decomposition, Han et al. 2022; methods.md §7.3):
HCConfig, the H networks (Singleton or GRU), HCAgent, batches of whole intervals and the joint
H + SAC step.

SAC whose critic is Q = H + C. Intervals are the stretches between bag reward reveals: an interval
ends at every bag end, and gap steps join the next interval (so overlap steps belong to the
earlier one), §7.3 "Bag adaptation for our SAC". For step t of an interval that started at t_i:

- H is the sum h_t = Σ_{j=t_i}^{t−1} b_φ(s_j, a_j) over the interval so far (zero at its start),
  or with `history="gru"` a GRU read over (s_j, a_j), j = t_i..t−1, and (t − t_i) x a linear
  head on its last state (HC's RNN form; zero at the start too, where there is nothing to read);
  C(s⁺_t, a_t) is SAC's twin critic, where s⁺ is s with the position in the interval appended,
  (t − t_i) / `norm`, the Π_s policy input; the actor reads s⁺ too;
- TD target y = r_t + γ·discount·[H̄' + C̄(s⁺', a') − α log π(a'|s⁺')], a' ~ π(·|s⁺'),
  with H̄' = 0 if t ends its interval, else H̄ of the interval through t (h̄_t + b̄(s_t, a_t)
  for the singleton), from Polyak-averaged target nets;
  r_t is the `sac` method's label, R(B) on the bag's last step, 0 elsewhere;
- critic loss Σ_k (h_t + C_k(s⁺_t, a_t) − y)² + λ·mean over complete intervals I of
  (H(I) − R_I)², H(I) = Σ_{j∈I} b_φ(s_j, a_j) (or the GRU's read of all of I), R_I the reward
  revealed at I's end;
- the actor loss uses C only: mean(α log π(ã|s⁺) − min_k C_k(s⁺, ã)).

The regulariser is over intervals, the sums H is made of: for every tiling spec (fixed, range,
traj, dense) intervals are exactly the bags and it is §7.3's (Σ_{j∈B} b_φ − R(B))². With gaps
or overlaps (arbitrary) a bag's sum is not one that H forms, so we tie H to what each interval
reveals, as HC ties H to its signal intervals' rewards; that also runs on the intervals of the
batch below, with no second pass of H.

Under a non-sum `--bag-reward` (methods-new.md §4.2-4.3) the regulariser compares the
interval's weighted sum with the label on the sum's scale, (Σ_k ω_k b_φ(s_k, a_k) − s·R_I)²:
`mean` is H(I) against n·R_I (n the interval's steps), `discounted:G` weighs slot k by G^k (the
GRU form's read of I is matched to R_I itself: it can weigh the steps as it likes), and `max`
and `min`, which no weighted sum gives, turn the regulariser off (λ = 0, a heuristic: the
Q-over-history part holds for any interval reward).

C, the actor and α are updated by SAC's own `update_step`, on the reward
r_t + γ·discount·H̄' − h_t, which makes SAC's target y − h_t and so its critic loss the TD part of
HC's; H takes its own step on the same loss (same batch, same a'), both from the same parameters,
as one joint step.

Batches. h_t needs H's network on every earlier step of t's interval, and it changes at every step,
so nothing can be cached. Gathering each batch step's own history costs |interval| evaluations per
step (about 50 per step on fixed:100, 25x the b_φ work below); instead each batch samples
`interval_steps` worth of whole intervals (each through a uniformly drawn step, so ∝ its length),
runs H once along each of them (b_φ and prefix sums, or one GRU pass), and draws SAC's batch_size
TD steps from them, an interval uniformly and then a step uniformly within it: every step equally
likely, as in SAC, but several per interval (fewer intervals per batch for long bags: fixed:100
with the defaults gives 5). The regulariser averages over the complete ones among these intervals
(so intervals count ∝ their length). Intervals are exact at any length, with no history cap;
whole-episode bags (`traj`) make one interval per episode, where the paper finds HC collapses.

Choices beyond §7.3, all ours ([I]): b_φ is 128-128, not the critic's 256-256 (for speed, see
HCConfig.hidden_dims), the GRU 64 wide, and both train with the critic's Adam settings and τ; a
partially evicted interval at the ring's oldest edge keeps its live steps, whose h misses the
evicted prefix (at most one interval in the buffer), and is never complete.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from rlbr.agents import sac
from rlbr.agents.networks import QNetwork

METRICS = ("hc_h", "hc_reg")


@dataclasses.dataclass(frozen=True)
class HCConfig:
    """Our HC port's hyper-parameters; both profiles use these defaults (the HC paper's are not
    recoverable, methods.md §9). Sources: [I] ours, (3rd) the drmdp port."""

    history: Literal["singleton", "gru"] = "singleton"
    """H's form: a sum of per-step b_φ ("singleton", the default: cheap and exact at any
    interval length) or a GRU over the interval so far ("gru", HC's RNN form; (3rd) has both).
    The GRU's passes step through an interval's slots in sequence, so it costs more, and it did
    not learn better (benchmarks/results/hc-history/)."""
    hidden_dims: tuple[int, ...] = (128, 128)
    """b_φ MLP on concat(s, a), ReLU ([I]). §7.3 suggests the critic's 256-256; b_φ is a per-step
    reward, a simpler function than a value, and it runs on `interval_steps` slots per batch, so
    its width sets much of an HC update's cost (benchmarks/results/hc-history/)."""
    gru_width: int = 64
    """GRU state width of `history="gru"` ([I])."""
    reg_coef: float = 1.0
    """λ of the regulariser ([I] §7.3, swept over {0.1, 1, 5}; (3rd): 5 for the RNN H)."""
    interval_steps: int = 512
    """Steps of whole intervals per batch on which H runs ([I]): max(1, this // longest
    interval) intervals; SAC's batch_size TD steps are drawn from them. More intervals make the
    TD steps less correlated and cost more (H runs on 2x SAC's batch by default)."""
    max_interval: int = 1000
    """Longest interval of whole-episode bags (`traj`), which no spec bounds; also their
    position normaliser ([I]; 1000 covers Gymnasium MuJoCo and DMC time limits)."""


class Layout(NamedTuple):
    """The static shapes of one batch."""

    rows: int  # intervals per batch
    length: int  # slots per interval: the longest interval
    norm: float  # position normaliser


# --------------------------------------------------------------------- H networks


class SingletonH(nn.Module):
    """H through each slot p of a row of interval slots: Σ_{j≤p} b_φ(s_j, a_j) over its valid
    slots. (rows, L, ·) inputs and a (rows, L) `valid` mask in, (rows, L) out."""

    hidden_dims: Sequence[int]

    def setup(self):
        self.b = QNetwork(self.hidden_dims)

    def __call__(self, obs, action, valid):
        return jnp.cumsum(jnp.where(valid, self.b(obs, action), 0.0), axis=1)


class MaskedGRU(nn.Module):
    """One GRU step that leaves the state unchanged on an invalid slot."""

    width: int

    @nn.compact
    def __call__(self, state, inputs):
        x, valid = inputs
        new, _ = nn.GRUCell(self.width)(state, x)
        state = jnp.where(valid[:, None], new, state)
        return state, state


class RecurrentH(nn.Module):
    """H through each slot p of a row: n_p x a linear head on the GRU state after reading the n_p
    valid slots up to p, (s_j, a_j) each, from a zero state. Same shapes as SingletonH.

    The head reads out the mean reward of the steps read and n_p scales it to their sum, as the
    singleton's sum scales, so H can reach bag rewards of any size from a tanh-bounded state."""

    width: int

    @nn.compact
    def __call__(self, obs, action, valid):
        gru = nn.scan(MaskedGRU, variable_broadcast="params", split_rngs={"params": False},
                      in_axes=1, out_axes=1)(self.width)
        x = jnp.concatenate([obs, action], axis=-1)
        _, states = gru(jnp.zeros((x.shape[0], self.width), x.dtype), (x, valid))
        return jnp.cumsum(valid, axis=1) * nn.Dense(1)(states)[..., 0]


def history_network(config: HCConfig) -> nn.Module:
    if config.history == "gru":
        return RecurrentH(config.gru_width)
    return SingletonH(config.hidden_dims)


# --------------------------------------------------------------------- agent (pure JAX)


class HCAgent(struct.PyTreeNode):
    """SAC on the position-augmented observation (its critic is C) plus H and its target."""

    sac: sac.SAC
    h_params: Any
    target_h_params: Any
    h_opt_state: optax.OptState
    h: nn.Module = struct.field(pytree_node=False)
    config: HCConfig = struct.field(pytree_node=False)
    bag_reward: tuple[str, float] = struct.field(pytree_node=False, default=("sum", 1.0))
    """(kind, G) of the run's --bag-reward: what `interval_error` compares H(I) with."""

    @classmethod
    @functools.partial(jax.jit, static_argnums=(0, 2, 3, 4, 5, 6))
    def create(cls, key: jax.Array, obs_dim: int, act_dim: int, sac_config: sac.SACConfig,
               config: HCConfig, bag_reward: tuple[str, float] = ("sum", 1.0)) -> HCAgent:
        sac_key, h_key = jax.random.split(key)
        agent = sac.SAC.create(sac_key, obs_dim + 1, act_dim, sac_config)
        h = history_network(config)
        h_params = h.init(h_key, jnp.zeros((1, 1, obs_dim)), jnp.zeros((1, 1, act_dim)),
                          jnp.ones((1, 1), bool))
        return cls(sac=agent, h_params=h_params, target_h_params=h_params,
                   h_opt_state=agent.critic_tx.init(h_params), h=h, config=config,
                   bag_reward=bag_reward)


def with_position(obs: jax.Array, position: jax.Array, norm: float) -> jax.Array:
    """s⁺ = concat(s, position / norm)."""
    return jnp.concatenate([obs, (position / norm)[..., None].astype(obs.dtype)], axis=-1)


def sample_batch(key: jax.Array, data: dict, cols: dict, oldest: int | jax.Array,
                 settled: int | jax.Array, capacity: int | jax.Array, layout: Layout,
                 batch_size: int) -> dict[str, jax.Array]:
    """Whole intervals, and SAC's TD steps drawn from them, inside jit.

    The intervals are those of `layout.rows` uniformly drawn settled steps, laid out from their
    start on `layout.length` slots: slot p of a row holds step start + p if it is live, settled
    and in the interval (its stored position is p). A row is complete if its interval starts
    live and its last valid slot ends it (a bag ends there, revealing `row_reward`). `row` and
    `slot` locate the TD steps; `index` is their absolute index."""
    anchor_key, row_key, slot_key = jax.random.split(key, 3)
    anchors = oldest + jax.random.randint(anchor_key, (layout.rows,), 0, settled - oldest)
    start = anchors - cols["position"][anchors % capacity]
    offset = jnp.arange(layout.length)
    index = start[:, None] + offset
    grid = index % capacity
    valid = (index >= oldest) & (index < settled) & (cols["position"][grid] == offset)
    # Valid slots are contiguous; draw a row uniformly, then a slot uniformly among its valid ones.
    first, count = jnp.argmax(valid, axis=1), valid.sum(1)
    last = grid[jnp.arange(layout.rows), first + count - 1]
    row = jax.random.randint(row_key, (batch_size,), 0, layout.rows)
    slot = first[row] + jax.random.randint(slot_key, (batch_size,), 0, count[row])
    at = grid[row, slot]
    return {
        "grid_obs": data["obs"][grid], "grid_action": data["action"][grid], "valid": valid,
        "complete": (first == 0) & cols["end"][last], "row_reward": data["reward"][last],
        "row": row, "slot": slot, "index": index[row, slot],
        "obs": data["obs"][at], "action": data["action"][at], "reward": data["reward"][at],
        "next_obs": data["next_obs"][at], "discount": data["discount"][at],
        "end": cols["end"][at],
    }


def through_slots(h: nn.Module, params, batch: dict) -> jax.Array:
    """H of each row's interval through each of its slots (that slot included): (rows, length).
    Both forms give exactly 0 before a row's first valid slot (a sum of nothing, or 0 steps
    read), so H before a slot is the previous slot's value."""
    return h.apply(params, batch["grid_obs"], batch["grid_action"], batch["valid"])


def history(through: jax.Array, batch: dict) -> jax.Array:
    """h_t of the TD steps from `through_slots`: H of the earlier slots of their interval, exactly
    0 at an interval start (where no valid slot comes before)."""
    before = jnp.pad(through[:, :-1], ((0, 0), (1, 0)))
    return before[batch["row"], batch["slot"]]


def next_history(through: jax.Array, batch: dict) -> jax.Array:
    """H of the next context: 0 where the TD step ends its interval, else H through its slot."""
    return jnp.where(batch["end"], 0.0, through[batch["row"], batch["slot"]])


def interval_error(through: jax.Array, batch: dict, bag_reward: tuple[str, float] = ("sum", 1.0),
                   additive: bool = True) -> jax.Array:
    """The regulariser from `through_slots`: the mean over the complete intervals of the batch of
    (H_ω(I) − s·R_I)²; 0 if none is complete, or for `max`/`min` (see the module docstring).
    H stays put after a row's last valid slot, so the last slot holds H(I); `additive` H (the
    singleton's Σ b_φ) gives each slot's b_φ as the step of H, which `discounted` weighs."""
    kind, gamma = bag_reward
    if kind in ("max", "min"):
        return jnp.zeros(())
    total, target = through[:, -1], batch["row_reward"]
    if kind == "mean":
        target = target * batch["valid"].sum(1)
    elif kind == "discounted" and gamma != 1.0 and additive:
        step = jnp.diff(through, axis=1, prepend=0.0)  # b_φ of each slot, 0 off the interval
        total = (step * gamma ** jnp.arange(through.shape[1], dtype=through.dtype)).sum(1)
    error = jnp.square(total - target)
    return jnp.where(batch["complete"], error, 0.0).sum() / jnp.maximum(batch["complete"].sum(), 1)


def update_step(agent: HCAgent, batch: dict, norm: float) -> tuple[HCAgent, dict[str, jax.Array]]:
    """One HC step (see the module docstring): H's step, then SAC's on C, the actor and α, both
    from the parameters before the step."""
    s, cfg = agent.sac, agent.sac.config
    position = batch["slot"]
    next_position = jnp.where(batch["end"], 0, position + 1)
    obs = with_position(batch["obs"], position, norm)
    next_obs = with_position(batch["next_obs"], next_position, norm)
    next_h = next_history(through_slots(agent.h, agent.target_h_params, batch), batch)
    _, critic_key, _ = sac.step_keys(s)  # the a' that sac.update_step draws for its target
    target = batch["reward"] + cfg.gamma * batch["discount"] * (
        next_h + sac.soft_value(s, next_obs, critic_key))
    c = s.critic.apply(s.critic_params, obs, batch["action"])

    def h_loss_fn(params):
        through = through_slots(agent.h, params, batch)
        h = history(through, batch)
        reg = interval_error(through, batch, agent.bag_reward, agent.config.history == "singleton")
        return jnp.square(h + c - target).sum(axis=0).mean() + agent.config.reg_coef * reg, (h, reg)

    (_, (h, reg)), grads = jax.value_and_grad(h_loss_fn, has_aux=True)(agent.h_params)
    updates, h_opt_state = s.critic_tx.update(grads, agent.h_opt_state)
    h_params = optax.apply_updates(agent.h_params, updates)
    target_h_params = optax.incremental_update(h_params, agent.target_h_params, cfg.tau)

    shifted = batch["reward"] + cfg.gamma * batch["discount"] * next_h - h
    s, metrics = sac.update_step(s, {"obs": obs, "action": batch["action"],
                                     "reward": jax.lax.stop_gradient(shifted),
                                     "next_obs": next_obs, "discount": batch["discount"]})
    agent = agent.replace(sac=s, h_params=h_params, target_h_params=target_h_params,
                          h_opt_state=h_opt_state)
    return agent, {**metrics, "hc_h": h.mean(), "hc_reg": reg}


@functools.partial(jax.jit, static_argnames=("layout", "num_updates"))
def update(agent: HCAgent, data: dict, cols: dict, oldest: int | jax.Array,
           settled: int | jax.Array, capacity: int | jax.Array, layout: Layout,
           num_updates: int) -> tuple[HCAgent, dict[str, jax.Array]]:
    """`num_updates` HC steps in one lax.scan, each on its own `sample_batch`; returns the agent
    and the mean of each metric over the burst. `data` is the replay mirror, `cols` the
    IntervalMirror's arrays; the ring bounds are sac.update's."""

    def body(agent: HCAgent, _):
        key, batch_key = jax.random.split(agent.sac.key)
        batch = sample_batch(batch_key, data, cols, oldest, settled, capacity, layout,
                             agent.sac.config.batch_size)
        agent = agent.replace(sac=agent.sac.replace(key=key))
        return update_step(agent, batch, layout.norm)

    agent, metrics = jax.lax.scan(body, agent, length=num_updates)
    return agent, jax.tree.map(jnp.mean, metrics)
