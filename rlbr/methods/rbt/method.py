"""The RBT Method (`rbt`) and its three ablations (`rbt-nobidir`, `rbt-nostate`, `rbt-none`).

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

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from rlbr.agents import sac
from rlbr.buffer import ReplayBuffer, Windows
from rlbr.errors import RlbrError
from rlbr.methods.diagnostics import pearson, recovery
from rlbr.methods.rbt.config import PACK_BELOW, RBTConfig
from rlbr.methods.rbt.learner import TRAIN_METRICS, RBTLearner, as_batch, update
from rlbr.methods.rbt.readout import solve_readout
from rlbr.methods.rbt.windows import predict_windows, relabel, tiles
from rlbr.methods.simple import Uniform
from rlbr.pytrees import restore_pytree

INIT_STREAM = 5
"""Folded into the run seed for the model's initial key, apart from the agent's key."""

RECOVERY_METRICS = ("recovery_pearson", "recovery_pearson_uniform", "recovery_bag_error")
"""The held-out diagnostics `update` adds once the model has been trained."""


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
            self.learner, metrics = update(self.learner, as_batch(windows, (n, rows), c))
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

    def prepare(self, buffer):
        self._fit_window(buffer)  # a window that holds the longest of these bags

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
        # a checkpoint without them gets a solve at the next fit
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
