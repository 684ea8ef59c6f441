"""Replay buffer with a bag table, built for learning from bagged rewards.

Every transition ever added gets an absolute index `i` (it lives at row `i % capacity`); the live
transitions are `[oldest, total)`. Bags `(start, end, reward)` refer to absolute indices, get
absolute ids in the order added and live at row `id % bag_capacity`. Eviction is FIFO, and a bag
goes when its first step goes, so every live bag lies wholly in live transitions and `bag_count`
always counts the live bags covering a step.

Two invariants make every query a vectorised gather instead of a search:
- transitions of an episode are added consecutively (one environment; episode ids never fall);
- bags are added in order: starts strictly increase, ends never decrease (true of every
  protocol in rlbr.bags, where no overlap may swallow a whole bag).

Only `[oldest, settled)` has final bag labels: reward models train on it and SAC samples from it.
This module holds the rings and their counters; the windows reward models train on are laid in
rlbr.buffer.windows, the save and load in rlbr.buffer.persist.
"""

from __future__ import annotations

import os
import uuid

import numpy as np

from rlbr.buffer import persist, windows
from rlbr.buffer.bags import BagTable, ranges
from rlbr.buffer.windows import Windows


def _ring_search(column: np.ndarray, first: int, count: int, value, side: str = "left"):
    """np.searchsorted over the `count` ring rows from absolute `first` on (sorted along the
    ring): the offset of `value`, so the answer in absolute terms is `first + offset`."""
    row = first % len(column)
    head = column[row : row + count]
    offset = np.searchsorted(head, value, side)
    if len(head) == count:
        return offset
    tail = column[: count - len(head)]
    return np.where(offset < len(head), offset, len(head) + np.searchsorted(tail, value, side))


class ReplayBuffer:
    """Ring buffer of transitions plus a ring table of bags over them (see the module docstring).

    Columns are public numpy arrays indexed by row (`rows(abs_idx)`): obs, next_obs, action,
    step_reward (the hidden env reward: oracle and diagnostics only), reward (the redistributed
    reward that reward models write; 0 until then), terminated, truncated, episode, step (step in
    the episode) and bag_count (live bags covering the step; 0 on gap steps). The bag table's
    columns bag_start, bag_end (absolute steps, inclusive) and bag_reward are public numpy arrays
    indexed by bag row (`id % bag_capacity`); add_bag is their writer, `bags` their live view.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, bag_capacity: int | None = None):
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        self.bag_capacity = self.capacity if bag_capacity is None else int(bag_capacity)
        n = self.capacity
        self.obs = np.zeros((n, obs_dim), np.float32)
        self.next_obs = np.zeros((n, obs_dim), np.float32)
        self.action = np.zeros((n, act_dim), np.float32)
        self.step_reward = np.zeros(n, np.float32)
        self.reward = np.zeros(n, np.float32)
        self.terminated = np.zeros(n, bool)
        self.truncated = np.zeros(n, bool)
        self.episode = np.zeros(n, np.int64)
        self.step = np.zeros(n, np.int32)
        self.bag_count = np.zeros(n, np.int16)
        self.bag_start = np.zeros(self.bag_capacity, np.int64)
        self.bag_end = np.zeros(self.bag_capacity, np.int64)
        self.bag_reward = np.zeros(self.bag_capacity, np.float32)
        self._total = self._oldest = self._settled = 0
        self._bags_total = self._oldest_bag = 0
        self._dirty = (0, 0)  # absolute [lo, hi) of reward writes not yet taken by a mirror
        self.uuid = uuid.uuid4().hex  # lineage of saved blocks: see persist.save

    # ----------------------------------------------------------------- counters and views

    @property
    def total(self) -> int:
        """Transitions ever added: the next absolute index."""
        return self._total

    @property
    def oldest(self) -> int:
        """Absolute index of the oldest live transition."""
        return self._oldest

    @property
    def settled(self) -> int:
        """Transitions with absolute index < settled have final bag labels (monotone)."""
        return self._settled

    @property
    def size(self) -> int:
        return self._total - self._oldest

    @property
    def bags_total(self) -> int:
        """Bags ever added: the next bag id."""
        return self._bags_total

    @property
    def oldest_bag(self) -> int:
        """Id of the oldest live bag."""
        return self._oldest_bag

    @property
    def num_bags(self) -> int:
        return self._bags_total - self._oldest_bag

    def rows(self, abs_idx) -> np.ndarray:
        return np.asarray(abs_idx) % self.capacity

    def bags(self, lo: int | None = None, hi: int | None = None) -> BagTable:
        """The live bags with ids in [lo, hi) (default: all live bags), in id order."""
        lo = self._oldest_bag if lo is None else int(lo)
        hi = self._bags_total if hi is None else int(hi)
        if not self._oldest_bag <= lo <= hi <= self._bags_total:
            raise ValueError(f"bag ids [{lo}, {hi}) are not within live bags "
                             f"[{self._oldest_bag}, {self._bags_total})")
        ids = np.arange(lo, hi)
        row = ids % self.bag_capacity
        return BagTable(ids, self.bag_start[row], self.bag_end[row], self.bag_reward[row])

    def first_bag(self, column: np.ndarray, value) -> int:
        """First live bag id whose `column` (bag_start or bag_end, both sorted by id) is >= value;
        bags_total when there is none."""
        return int(self._oldest_bag + _ring_search(column, self._oldest_bag, self.num_bags, value))

    def first_step(self, episode, side: str = "left"):
        """First live absolute index whose episode id is >= `episode` (side "left": where that
        episode's live steps start) or > it ("right": one past where they end); vectorised over
        an array of episode ids."""
        return self._oldest + _ring_search(self.episode, self._oldest, self.size, episode, side)

    def restore_counters(self, total: int, oldest: int, settled: int, bags_total: int,
                         oldest_bag: int) -> None:
        """Set the counters of a buffer whose rows and bag rows are filled directly rather than
        added (persist.load, restoring a save); raises ValueError if they do not fit it."""
        if not (0 <= oldest <= settled <= total and total - oldest <= self.capacity
                and 0 <= oldest_bag <= bags_total and bags_total - oldest_bag <= self.bag_capacity):
            raise ValueError("inconsistent counters")
        self._total, self._oldest, self._settled = total, oldest, settled
        self._bags_total, self._oldest_bag = bags_total, oldest_bag

    # ----------------------------------------------------------------- adding

    def add(self, obs, action, next_obs, step_reward, terminated, truncated, episode, step) -> int:
        """Append one transition (evicting the oldest when full); returns its absolute index."""
        i = self._total
        if i and episode < self.episode[(i - 1) % self.capacity]:
            raise ValueError(f"episode ids must not decrease: got {episode} after "
                             f"{self.episode[(i - 1) % self.capacity]}")
        if i - self._oldest == self.capacity:
            self._evict_to(i - self.capacity + 1)
        self._put(i % self.capacity, obs, action, next_obs, step_reward, terminated, truncated,
                  episode, step)
        self._total = i + 1
        return i

    def add_batch(self, obs, action, next_obs, step_reward, terminated, truncated, episode,
                  step) -> np.ndarray:
        """Append n <= capacity transitions at once (offline data, benchmarks); returns their
        absolute indices."""
        episode = np.asarray(episode, np.int64)
        n, total = len(episode), self._total
        if n > self.capacity:
            raise ValueError(f"add_batch of {n} transitions exceeds the capacity {self.capacity}")
        previous = self.episode[(total - 1) % self.capacity] if total else episode[:1]
        if n and (np.any(np.diff(episode) < 0) or episode[0] < previous):
            raise ValueError("episode ids must not decrease")
        if total + n - self._oldest > self.capacity:
            self._evict_to(total + n - self.capacity)
        idx = np.arange(total, total + n)
        self._put(idx % self.capacity, obs, action, next_obs, step_reward, terminated, truncated,
                  episode, step)
        self._total = total + n
        return idx

    def _put(self, row, obs, action, next_obs, step_reward, terminated, truncated, episode, step):
        self.obs[row], self.action[row], self.next_obs[row] = obs, action, next_obs
        self.step_reward[row], self.terminated[row], self.truncated[row] = (
            step_reward, terminated, truncated)
        self.episode[row], self.step[row] = episode, step
        self.reward[row], self.bag_count[row] = 0, 0

    def add_bag(self, start: int, end: int, reward: float) -> int:
        """Store a bag over live absolute steps start..end (inclusive) of one episode; returns its
        id. When the bag table is full the oldest bag is dropped (its steps stay)."""
        start, end = int(start), int(end)
        if not self._oldest <= start <= end < self._total:
            raise ValueError(f"bag [{start}, {end}] is not within live transitions "
                             f"[{self._oldest}, {self._total})")
        if self.episode[start % self.capacity] != self.episode[end % self.capacity]:
            raise ValueError(f"bag [{start}, {end}] crosses an episode boundary")
        if self.num_bags:
            last = (self._bags_total - 1) % self.bag_capacity
            if start <= self.bag_start[last] or end < self.bag_end[last]:
                raise ValueError(f"bag [{start}, {end}] is out of order after "
                                 f"[{self.bag_start[last]}, {self.bag_end[last]}]: starts must "
                                 "increase strictly and ends must not decrease")
        if self.num_bags == self.bag_capacity:
            self._drop_bags(self._oldest_bag + 1, keep_from=self._oldest)
        bag, row = self._bags_total, self._bags_total % self.bag_capacity
        self.bag_start[row], self.bag_end[row], self.bag_reward[row] = start, end, reward
        self.bag_count[np.arange(start, end + 1) % self.capacity] += 1
        self._bags_total += 1
        return bag

    def mark_settled(self, abs_index: int) -> None:
        """Declare the bag labels of every transition before `abs_index` final (monotone)."""
        if abs_index > self._total:
            raise ValueError(f"cannot settle up to {abs_index}: {self._total} transitions added")
        self._settled = max(self._settled, int(abs_index))

    def _evict_to(self, new_oldest: int) -> None:
        """Advance `oldest`, dropping the bags whose first step goes with it."""
        if self.num_bags and self.bag_start[self._oldest_bag % self.bag_capacity] < new_oldest:
            hi_id = self.first_bag(self.bag_start, new_oldest)
            self._drop_bags(hi_id, keep_from=new_oldest)
        self._oldest = new_oldest
        self._settled = max(self._settled, new_oldest)

    def _drop_bags(self, hi_id: int, keep_from: int) -> None:
        """Forget bags [oldest_bag, hi_id), uncounting them on their steps from `keep_from` on
        (earlier steps are being overwritten)."""
        row = np.arange(self._oldest_bag, hi_id) % self.bag_capacity
        start = np.maximum(self.bag_start[row], keep_from)
        steps, _ = ranges(start, self.bag_end[row] - start + 1)
        np.subtract.at(self.bag_count, steps % self.capacity, 1)
        self._oldest_bag = hi_id

    # ----------------------------------------------------------------- rewards

    def write_rewards(self, abs_idx: np.ndarray, values: np.ndarray) -> None:
        """Set the redistributed reward of live transitions (what SAC trains on)."""
        idx = np.asarray(abs_idx, np.int64)
        if idx.size == 0:
            return
        lo, hi = int(idx.min()), int(idx.max()) + 1
        if lo < self._oldest or hi > self._total:
            raise ValueError(f"rewards written to [{lo}, {hi}), outside live transitions "
                             f"[{self._oldest}, {self._total})")
        self.reward[idx % self.capacity] = values
        dlo, dhi = self._dirty
        self._dirty = (lo, hi) if dhi <= dlo else (min(dlo, lo), max(dhi, hi))

    def take_dirty(self) -> tuple[int, int]:
        """Absolute [lo, hi) covering the live rewards rewritten since the last call, and reset
        it. The hook of DeviceMirror.sync: a buffer feeds a single mirror."""
        lo, hi = self._dirty
        self._dirty = (0, 0)
        return max(lo, self._oldest), min(hi, self._total)

    def bag_steps(self, bag_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All absolute steps of the given live bags, concatenated, and for each step the position
        of its bag in `bag_ids` (a segment id for np.bincount / segment sums)."""
        ids = np.asarray(bag_ids, np.int64)
        if ids.size and (ids.min() < self._oldest_bag or ids.max() >= self._bags_total):
            raise ValueError(f"bag ids outside live bags [{self._oldest_bag}, {self._bags_total})")
        row = ids % self.bag_capacity
        start = self.bag_start[row]
        return ranges(start, self.bag_end[row] - start + 1)

    # ----------------------------------------------------------------- sampling

    def sample_transitions(self, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
        """Uniform transitions from [oldest, settled), with discount = 1 - terminated."""
        if self._settled <= self._oldest:
            raise ValueError("no settled transitions to sample")
        idx = rng.integers(self._oldest, self._settled, size=batch)
        row = idx % self.capacity
        return {"index": idx, "obs": self.obs[row], "action": self.action[row],
                "reward": self.reward[row], "next_obs": self.next_obs[row],
                "terminated": self.terminated[row], "truncated": self.truncated[row],
                "discount": 1.0 - self.terminated[row].astype(np.float32),
                "step_reward": self.step_reward[row], "step": self.step[row],
                "episode": self.episode[row], "bag_count": self.bag_count[row]}

    # ----------------------------------------------------------------- windows (windows.py)

    def sample_windows(self, rng: np.random.Generator, batch: int, length: int,
                       max_bags: int | None = None) -> Windows:
        """Bag-aligned training windows for reward models: windows.sample_windows."""
        return windows.sample_windows(self, rng, batch, length, max_bags)

    def pack_windows(self, rng: np.random.Generator, batch: int, length: int) -> Windows:
        """`batch` rows of `length` steps packed with sampled windows: windows.pack_windows."""
        return windows.pack_windows(self, rng, batch, length)

    def window_fill(self, length: int) -> float:
        """The mean fraction of real steps in sampled windows: windows.window_fill."""
        return windows.window_fill(self, length)

    def tile_windows(self, lo: int, hi: int, length: int) -> tuple[Windows, np.ndarray]:
        """Windows covering the live settled [lo, hi), for relabelling: windows.tile_windows."""
        return windows.tile_windows(self, lo, hi, length)

    # ----------------------------------------------------------------- save / load (persist.py)

    def save(self, directory: str | os.PathLike, block_size: int = 10_000) -> int:
        """Save into `directory`, incrementally and crash-safely (persist.save: a full block of
        the immutable columns is written once per lineage, the manifest last); returns the save
        counter. One writer per directory."""
        return persist.save(self, directory, block_size)

    @classmethod
    def load(cls, directory: str | os.PathLike, save: int | None = None,
             capacity: int | None = None) -> ReplayBuffer:
        """Restore a buffer saved by `save`, bit for bit (persist.load): the latest save or the
        one numbered `save`, grown to `capacity` if that is larger. Raises RlbrError on anything
        missing, corrupt or inconsistent."""
        return persist.load(cls, directory, save, capacity)
