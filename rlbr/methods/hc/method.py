"""The HC Method (`hc`), the host side of our HC port; the agent is rlbr.methods.hc.agent.

It labels like `sac` and keeps two columns per stored step beside the buffer, each final once the
step is stored: the step's position in its interval (the steps since the interval's start, the
step after the last bag end before it in its episode) and whether a bag ends at it. Their device
copies (IntervalMirror) are what the agent's batches lay intervals out by.

Positions. Online, the position is the steps since the last reveal in the episode, from the
buffer the loop handed over last (`attach`); the same rule gives the stored per-step column, so
the policy sees in training what it saw when acting. Evaluation runs on dense rewards, where
every step is revealed, so `act_deterministic` uses position 0: it scores π(·|s, 0).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rlbr.agents import sac
from rlbr.bags import BagSpec
from rlbr.buffer import DeviceMirror, ReplayBuffer, device_scatter
from rlbr.errors import RlbrError
from rlbr.methods.hc.agent import METRICS, HCAgent, HCConfig, Layout, update
from rlbr.methods.simple import BagEnd


# --------------------------------------------------------------------- numpy side: intervals


def longest_interval(spec: BagSpec) -> int | None:
    """The longest interval a bag spec can make, None for whole-episode bags: a bag, plus the
    gap before it where gaps are allowed (gap steps join the next interval)."""
    return None if spec.hi is None else spec.hi + max(spec.gap_hi, 0)


def interval_columns(buffer: ReplayBuffer, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    """For the live absolute steps [lo, hi): the steps since their interval's start, which is
    the step after the last bag end before them in their episode (or the episode's start), and
    whether a bag ends at them. Both are final once the step is stored."""
    idx = np.arange(lo, hi)
    ends = buffer.bags().end
    k = np.searchsorted(ends, idx)  # bags ending before idx
    padded = np.concatenate([[-1], ends, [-1]])
    start = np.maximum(idx - buffer.step[buffer.rows(idx)], padded[k] + 1)
    return (idx - start).astype(np.int32), padded[k + 1] == idx


def next_position(buffer: ReplayBuffer) -> int:
    """The position of the step about to be taken, after the last stored one: 0 after an
    episode's end or a bag end, else one more than the last step's (interval_columns' rule)."""
    t = buffer.total
    if t == 0:
        return 0
    row = (t - 1) % buffer.capacity
    if buffer.terminated[row] or buffer.truncated[row]:
        return 0
    start = t - 1 - int(buffer.step[row])
    if buffer.num_bags:
        start = max(start, int(buffer.bags(buffer.bags_total - 1, buffer.bags_total).end[0]) + 1)
    return t - start


class IntervalMirror:
    """Device copies of HC's per-step columns, position and end, kept in step like DeviceMirror:
    each sync uploads only the steps labelled since the last, padded as DeviceMirror pads."""

    _rows = DeviceMirror._rows  # rows of absolute [lo, hi), padded to a power of two

    def __init__(self, buffer: ReplayBuffer):
        self.capacity = buffer.capacity
        self.position = jnp.zeros(buffer.capacity, jnp.int32)
        self.end = jnp.zeros(buffer.capacity, bool)
        self._synced = 0  # absolute index up to which columns are uploaded

    def sync(self, buffer: ReplayBuffer, position: np.ndarray, end: np.ndarray,
             labelled: int) -> None:
        lo = max(self._synced, buffer.oldest)
        if labelled > lo:
            row = self._rows(lo, labelled)
            self.position, self.end = device_scatter()((self.position, self.end), row,
                                                 (position[row], end[row]))
        self._synced = max(self._synced, labelled)

    @property
    def arrays(self) -> dict:
        return {"position": self.position, "end": self.end}


# --------------------------------------------------------------------- the Method


class HC(BagEnd):
    """Our HC port. Its settings are an HCConfig (`--hc.*`); reads the run's SAC config and bag
    spec. Labels like
    `sac` (R(B) on the bag's last step) and keeps the interval columns beside the buffer."""

    name = "hc"
    section = "hc"
    bag_rewards = ("sum", "mean", "discounted", "max", "min")
    """Its Σ b_φ regulariser weighs the steps as the aggregate does (mean, discounted) and is
    off for max and min (rlbr.methods.hc.agent, interval_error)."""
    normalisable = False  # its agent is not SAC on per-step labels
    metric_names = sac.METRIC_NAMES + METRICS

    def __init__(self, settings: HCConfig, run, obs_dim: int, act_dim: int):
        super().__init__(settings, run, obs_dim, act_dim)
        self.hc: HCConfig = settings
        self.bound = longest_interval(run.bags)  # None: whole-episode bags
        self.norm = float(self.bound or self.hc.max_interval)
        self.longest = 1  # longest labelled interval (sets the layout of whole-episode bags)
        self.position: np.ndarray | None = None  # per ring row, allocated with the first label
        self.end: np.ndarray | None = None
        self.labelled = 0  # absolute: columns are final before this
        self.buffer: ReplayBuffer | None = None
        self.mirror: IntervalMirror | None = None

    def attach(self, buffer: ReplayBuffer) -> None:
        """Keep the loop's buffer: acting reads the current position from it. A new one (after a
        restore) gets a fresh mirror."""
        if buffer is not self.buffer:
            self.buffer, self.mirror = buffer, None

    def label(self, buffer, bags, lo, hi):
        super().label(buffer, bags, lo, hi)
        if self.position is None:
            self.position = np.zeros(buffer.capacity, np.int32)
            self.end = np.zeros(buffer.capacity, bool)
        if hi <= lo:
            return
        position, end = interval_columns(buffer, lo, hi)
        longest = int(position.max()) + 1
        if longest > (self.bound or self.hc.max_interval):
            raise RlbrError(f"hc: an interval of {longest} steps is longer than the longest one "
                            f"this run can lay out, {self.bound or self.hc.max_interval} "
                            "(hc.max_interval for whole-episode bags); raise it")
        self.longest = max(self.longest, longest)
        rows = buffer.rows(np.arange(lo, hi))
        self.position[rows], self.end[rows] = position, end
        self.labelled = hi

    def layout(self) -> Layout:
        """Bounded specs use their bounds; whole-episode bags the longest interval so far,
        rounded up to a power of two (each new length costs one compilation)."""
        c = self.hc
        length = self.bound or min(1 << (self.longest - 1).bit_length(), c.max_interval)
        return Layout(max(1, c.interval_steps // length), length, self.norm)

    # --- agent ---------------------------------------------------------------------------
    def create_agent(self, key):
        return HCAgent.create(key, self.obs_dim, self.act_dim, self.run.sac, self.hc,
                              (self.bag_reward.kind, float(self.bag_reward.gamma)))

    def update_agent(self, agent, mirror, buffer, num_updates):
        self.attach(buffer)
        if self.mirror is None:
            self.mirror = IntervalMirror(buffer)
        self.mirror.sync(buffer, self.position, self.end, self.labelled)
        return update(agent, mirror.arrays, self.mirror.arrays, mirror.oldest, mirror.settled,
                      mirror.capacity, self.layout(), num_updates)

    def act(self, agent, obs, key):
        obs = np.append(obs, np.float32(next_position(self.buffer) / self.norm))
        action, key = sac.act(agent.sac, obs, key)
        return np.asarray(action), key

    def act_deterministic(self, agent, obs):
        obs = np.concatenate([obs, np.zeros((*obs.shape[:-1], 1), obs.dtype)], axis=-1)
        return np.asarray(sac.act_deterministic(agent.sac, obs))

    # --- checkpointing -------------------------------------------------------------------
    def state_dict(self):
        empty = np.zeros(0, np.int32)
        return {"position": empty if self.position is None else self.position,
                "end": empty.astype(bool) if self.end is None else self.end,
                "labelled": self.labelled, "longest": self.longest}

    def load_state_dict(self, state):
        position, end = np.asarray(state["position"]), np.asarray(state["end"])
        self.position, self.end = (position.copy(), end.copy()) if len(position) else (None, None)
        self.labelled, self.longest = int(state["labelled"]), int(state["longest"])
        self.mirror = None
