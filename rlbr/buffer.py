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
The core is numpy only; `DeviceMirror` keeps JAX copies of SAC's columns in step.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import os
import uuid
import zipfile
import zlib
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rlbr.errors import RlbrError
from rlbr.fileio import fsync_dir, write_atomic

IMMUTABLE = ("obs", "next_obs", "action", "step_reward", "terminated", "truncated", "episode",
             "step")
FORMAT, VERSION = "rlbr-replay-buffer", 1
MANIFEST, MANIFEST_PREVIOUS = "manifest.json", "manifest.previous.json"


class BagTable(NamedTuple):
    """Bags of consecutive ids, as arrays: absolute id, first and last step (inclusive), reward."""

    id: np.ndarray
    start: np.ndarray
    end: np.ndarray
    reward: np.ndarray

    @property
    def length(self) -> np.ndarray:
        """|B|, the steps of each bag."""
        return self.end - self.start + 1

    @property
    def rate(self) -> np.ndarray:
        """R(B)/|B|, each bag's reward per step: the uniform share."""
        return self.reward / self.length


@dataclasses.dataclass(frozen=True)
class Windows:
    """B windows of W consecutive steps of one episode, with their K target bags.

    `mask` is a prefix of each row; padded positions repeat the row's last real index. Targets
    are the bags lying wholly inside the real steps, in id order; `bag_lo`/`bag_hi` are their
    first/last window positions (inclusive). Padded bag slots are 0 with `bag_mask` False.
    """

    index: np.ndarray  # (B, W) int64 absolute transition indices
    mask: np.ndarray  # (B, W) bool
    obs: np.ndarray  # (B, W, obs_dim) float32
    action: np.ndarray  # (B, W, act_dim) float32
    next_obs: np.ndarray  # (B, W, obs_dim) float32
    terminated: np.ndarray  # (B, W) bool, Gymnasium's flag
    timestep: np.ndarray  # (B, W) int32 step in the episode
    segment: np.ndarray  # (B, W) int32 equal within one window's steps (pack_windows: several)
    bag_lo: np.ndarray  # (B, K) int32
    bag_hi: np.ndarray  # (B, K) int32
    bag_reward: np.ndarray  # (B, K) float32
    bag_mask: np.ndarray  # (B, K) bool


def ranges(starts: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ranges [start, start + length) concatenated, and for each element its range."""
    lengths = np.maximum(lengths, 0)
    segment = np.repeat(np.arange(len(lengths)), lengths)
    offsets = np.cumsum(lengths) - lengths
    return starts[segment] + np.arange(len(segment)) - offsets[segment], segment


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


def next_fit(n: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and offset of each of the windows of n[i] real steps laid next-fit, in order, into
    rows of `length` steps (each n[i] <= length)."""
    row, offset = np.empty(len(n), np.int64), np.empty(len(n), np.int64)
    r = fill = 0
    for k, size in enumerate(np.asarray(n).tolist()):
        if fill + size > length:
            r, fill = r + 1, 0
        row[k], offset[k] = r, fill
        fill += size
    return row, offset


def lay_windows(alone: Windows, row: np.ndarray, offset: np.ndarray, batch: int) -> Windows:
    """Windows alone (B, W) laid end to end into `batch` rows of W: window k at row[k], from
    position offset[k] (as next_fit places them), each keeping its own steps and target bags
    and told apart by `segment`, its first position in the row."""
    length = alone.mask.shape[1]
    real_row, real_pos = np.nonzero(alone.mask)
    target_row, target_pos = row[real_row], offset[real_row] + real_pos
    # Padding repeats each row's last real position, as in _windows.
    used = np.zeros(batch, np.int64)  # real steps per row
    np.maximum.at(used, target_row, target_pos + 1)
    source = np.minimum(np.arange(length), used[:, None] - 1)

    def packed(x):
        out = np.zeros((batch, length, *x.shape[2:]), x.dtype)
        out[target_row, target_pos] = x[real_row, real_pos]
        return np.take_along_axis(out, source.reshape(*source.shape, *[1] * (x.ndim - 2)),
                                  axis=1)

    segment = np.broadcast_to(offset[:, None], alone.mask.shape).astype(np.int32)
    bag_piece, bag_slot = np.nonzero(alone.bag_mask)  # row-major: pieces in placement order
    bag_row = row[bag_piece]
    first = np.searchsorted(bag_row, np.arange(batch))
    slot = np.arange(len(bag_row)) - first[bag_row]
    bag_lo, bag_hi = (np.zeros((batch, length), np.int32) for _ in range(2))
    bag_reward, bag_mask = np.zeros((batch, length), np.float32), np.zeros((batch, length), bool)
    bag_lo[bag_row, slot] = alone.bag_lo[bag_piece, bag_slot] + offset[bag_piece]
    bag_hi[bag_row, slot] = alone.bag_hi[bag_piece, bag_slot] + offset[bag_piece]
    bag_reward[bag_row, slot] = alone.bag_reward[bag_piece, bag_slot]
    bag_mask[bag_row, slot] = True
    return Windows(index=packed(alone.index), mask=np.arange(length) < used[:, None],
                   obs=packed(alone.obs), action=packed(alone.action),
                   next_obs=packed(alone.next_obs), terminated=packed(alone.terminated),
                   timestep=packed(alone.timestep),
                   segment=packed(segment), bag_lo=bag_lo, bag_hi=bag_hi,
                   bag_reward=bag_reward, bag_mask=bag_mask)


class ReplayBuffer:
    """Ring buffer of transitions plus a ring table of bags over them (see the module docstring).

    Columns are public numpy arrays indexed by row (`rows(abs_idx)`): obs, next_obs, action,
    step_reward (the hidden env reward: oracle and diagnostics only), reward (the redistributed
    reward that reward models write; 0 until then), terminated, truncated, episode, step (step in
    the episode) and bag_count (live bags covering the step; 0 on gap steps).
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
        self._bag_start = np.zeros(self.bag_capacity, np.int64)
        self._bag_end = np.zeros(self.bag_capacity, np.int64)
        self._bag_reward = np.zeros(self.bag_capacity, np.float32)
        self._total = self._oldest = self._settled = 0
        self._bags_total = self._oldest_bag = 0
        self._dirty = (0, 0)  # absolute [lo, hi) of reward writes not yet taken by a mirror
        self.uuid = uuid.uuid4().hex  # lineage of saved blocks: see save()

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
        return BagTable(ids, self._bag_start[row], self._bag_end[row], self._bag_reward[row])

    def _first_bag(self, column: np.ndarray, value, side: str = "left"):
        """First live bag id whose `column` (start or end, both sorted by id) is >= value."""
        return self._oldest_bag + _ring_search(column, self._oldest_bag, self.num_bags, value, side)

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
            if start <= self._bag_start[last] or end < self._bag_end[last]:
                raise ValueError(f"bag [{start}, {end}] is out of order after "
                                 f"[{self._bag_start[last]}, {self._bag_end[last]}]: starts must "
                                 "increase strictly and ends must not decrease")
        if self.num_bags == self.bag_capacity:
            self._drop_bags(self._oldest_bag + 1, keep_from=self._oldest)
        bag, row = self._bags_total, self._bags_total % self.bag_capacity
        self._bag_start[row], self._bag_end[row], self._bag_reward[row] = start, end, reward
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
        if self.num_bags and self._bag_start[self._oldest_bag % self.bag_capacity] < new_oldest:
            hi_id = int(self._first_bag(self._bag_start, new_oldest))
            self._drop_bags(hi_id, keep_from=new_oldest)
        self._oldest = new_oldest
        self._settled = max(self._settled, new_oldest)

    def _drop_bags(self, hi_id: int, keep_from: int) -> None:
        """Forget bags [oldest_bag, hi_id), uncounting them on their steps from `keep_from` on
        (earlier steps are being overwritten)."""
        row = np.arange(self._oldest_bag, hi_id) % self.bag_capacity
        start = np.maximum(self._bag_start[row], keep_from)
        steps, _ = ranges(start, self._bag_end[row] - start + 1)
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
        start = self._bag_start[row]
        return ranges(start, self._bag_end[row] - start + 1)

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

    def sample_windows(self, rng: np.random.Generator, batch: int, length: int,
                       max_bags: int | None = None) -> Windows:
        """Bag-aligned training windows for reward models.

        Draws settled live bags uniformly; each window starts at its bag's start and spans up to
        `length` steps, cut at the episode end and at `settled`. Its targets are the bags wholly
        inside (at most `max_bags`, default `length`, which always suffices since starts strictly
        increase), so partial bags are never targets. A bag longer than `length` could never be
        a target: choose `length` >= the longest bag; drawing one raises ValueError.
        """
        ids, start, n = self._draw_windows(rng, batch, length)
        return self._windows(start, n, length, ids, length if max_bags is None else max_bags)

    def pack_windows(self, rng: np.random.Generator, batch: int, length: int) -> Windows:
        """`batch` rows of `length` steps, each holding sample_windows' windows end to end.

        Windows are drawn as sample_windows draws them and laid next-fit, in draw order, into
        the rows; `segment` (the window's first position in its row) tells them apart, and the
        model attends only within a segment, so each window's outputs are those it has alone.
        Where windows are short (whole-episode bags of episodes much shorter than `length`) a
        gradient step sees several times as many bags for the same cost. Only the one window
        that no longer fits the last row is dropped, so the bags still enter uniformly.
        """
        rows, offsets, chosen = [], [], []
        row, fill = 0, 0
        while row < batch:
            ids, start, n = self._draw_windows(rng, batch, length)
            for k, size in enumerate(n.tolist()):
                if fill + size > length:
                    row, fill = row + 1, 0
                    if row == batch:
                        break
                rows.append(row)
                offsets.append(fill)
                chosen.append((ids[k], start[k], size))
                fill += size
        ids, start, n = (np.array(c) for c in zip(*chosen))
        alone = self._windows(start, n, length, ids, length)
        return lay_windows(alone, np.array(rows), np.array(offsets), batch)

    def window_fill(self, length: int) -> float:
        """The mean fraction of real steps in the windows of `length` steps that sample_windows
        lays from the settled live bags (1 when there are none): a window is cut at its episode's
        end, so with episodes much shorter than `length` most of a row is padding, which
        pack_windows fills instead."""
        hi_id = int(self._first_bag(self._bag_end, self._settled))
        if hi_id == self._oldest_bag:
            return 1.0
        start = self._bag_start[np.arange(self._oldest_bag, hi_id) % self.bag_capacity]
        episode = self.episode[start % self.capacity]
        stop = self._oldest + _ring_search(self.episode, self._oldest, self.size, episode, "right")
        real = np.minimum(np.minimum(stop, self._settled) - start, length)
        return float(real.mean() / length)

    def _draw_windows(self, rng: np.random.Generator, count: int, length: int):
        """Ids of `count` uniformly drawn settled live bags, with the start and real length of
        the window sample_windows lays from each."""
        hi_id = int(self._first_bag(self._bag_end, self._settled))  # bags ending before settled
        if hi_id == self._oldest_bag:
            raise ValueError("no settled bags to sample windows from")
        ids = rng.integers(self._oldest_bag, hi_id, size=count)
        row = ids % self.bag_capacity
        start, end = self._bag_start[row], self._bag_end[row]
        too_long = end - start + 1 > length
        if too_long.any():
            b = np.flatnonzero(too_long)[0]
            raise ValueError(f"bag {ids[b]} has {end[b] - start[b] + 1} steps, more than the "
                             f"window length {length}: choose length >= the longest bag")
        idx = start[:, None] + np.arange(length)
        clipped = np.minimum(idx, self._settled - 1)
        episode = self.episode[clipped % self.capacity]
        n = ((idx < self._settled) & (episode == episode[:, :1])).sum(axis=1)
        return ids, start, n

    def tile_windows(self, lo: int, hi: int, length: int) -> tuple[Windows, np.ndarray]:
        """Non-overlapping windows covering every live settled transition in absolute [lo, hi),
        for relabelling; returns the windows and an output mask of the positions in [lo, hi).

        The tiling depends on each episode's live settled steps alone (the same windows whatever
        lo and hi), so windows may reach outside [lo, hi) to keep their bags whole. Within an
        episode, windows are laid greedily from its first live step: each ends at the last cut
        within `length` steps that splits no bag; failing that (overlapping bags chained longer
        than `length`) at the last bag start, which splits only the bag overlapping it; failing
        that (a bag longer than `length`) after `length` steps, splitting that bag. Targets are
        as in sample_windows, so a split bag is no target.
        """
        lo, hi = max(int(lo), self._oldest), min(int(hi), self._settled)
        if lo >= hi:
            empty = np.zeros(0, np.int64)
            windows = self._windows(empty, empty, length, empty, length)
            return windows, windows.mask
        # The whole live episodes around [lo, hi), cut at settled; positions relative to `a`.
        a = self._oldest + int(_ring_search(self.episode, self._oldest, self.size,
                                            self.episode[lo % self.capacity]))
        b = self._oldest + int(_ring_search(self.episode, self._oldest, self.size,
                                            self.episode[(hi - 1) % self.capacity], "right"))
        b = min(b, self._settled)
        n = b - a
        episode = self.episode[np.arange(a, b) % self.capacity]
        breaks = np.flatnonzero(np.diff(episode)) + 1
        ep_start, ep_end = np.concatenate([[0], breaks]), np.concatenate([breaks, [n]])
        id_a = int(self._first_bag(self._bag_start, a))
        row = np.arange(id_a, int(self._first_bag(self._bag_start, b))) % self.bag_capacity
        bag_start, bag_end = self._bag_start[row] - a, self._bag_end[row] - a
        # A cut before position c splits the bags with start < c <= end.
        opens = np.bincount(bag_start + 1, minlength=n + 2)
        closes = np.bincount(np.minimum(bag_end + 1, n + 1), minlength=n + 2)
        straddle = np.cumsum(opens - closes)[: n + 1]
        positions = np.arange(n + 1)
        clean = straddle == 0
        clean[n] = True  # the cut at settled is forced
        last_clean = np.maximum.accumulate(np.where(clean, positions, -1))
        is_start = np.zeros(n + 1, bool)
        is_start[bag_start] = True
        last_start = np.maximum.accumulate(np.where(is_start, positions, -1))
        starts, lengths = [], []
        s, stop = ep_start, ep_end
        while len(s):
            e = np.minimum(s + length, stop)
            cut = np.where(last_start[e] > s, last_start[e], e)
            cut = np.where(last_clean[e] > s, last_clean[e], cut)
            starts.append(s)
            lengths.append(cut - s)
            going = cut < stop
            s, stop = cut[going], stop[going]
        start, count = np.concatenate(starts), np.concatenate(lengths)
        keep = (a + start < hi) & (a + start + count > lo)
        start, count = start[keep], count[keep]
        order = np.argsort(start, kind="stable")
        start, count = start[order], count[order]
        first_bag = id_a + np.searchsorted(bag_start, start)
        windows = self._windows(a + start, count, length, first_bag, length)
        output = windows.mask & (windows.index >= lo) & (windows.index < hi)
        return windows, output

    def _windows(self, start: np.ndarray, n: np.ndarray, length: int, first_bag: np.ndarray,
                 max_bags: int) -> Windows:
        """Gather windows of n[i] real steps from absolute start[i]; the candidate targets are
        the `max_bags` bags from id first_bag[i] on (the first bag starting in the window)."""
        offsets = np.arange(length)
        index = start[:, None] + np.minimum(offsets, n[:, None] - 1)
        mask = offsets < n[:, None]
        row = index % self.capacity
        bag = first_bag[:, None] + np.arange(max_bags)
        bag_row = bag % self.bag_capacity
        bag_start, bag_end = self._bag_start[bag_row], self._bag_end[bag_row]
        bag_mask = (bag < self._bags_total) & (bag_end < (start + n)[:, None])
        return Windows(
            index=index, mask=mask, obs=self.obs[row], action=self.action[row],
            next_obs=self.next_obs[row], terminated=self.terminated[row], timestep=self.step[row],
            segment=np.zeros(index.shape, np.int32),
            bag_lo=np.where(bag_mask, bag_start - start[:, None], 0).astype(np.int32),
            bag_hi=np.where(bag_mask, bag_end - start[:, None], 0).astype(np.int32),
            bag_reward=np.where(bag_mask, self._bag_reward[bag_row], 0).astype(np.float32),
            bag_mask=bag_mask,
        )

    # ----------------------------------------------------------------- save / load

    def save(self, directory: str | os.PathLike, block_size: int = 10_000) -> int:
        """Save into `directory`, incrementally and crash-safely.

        Immutable columns go in blocks of `block_size` absolute indices; a full block is written
        once and reused by later saves of the same buffer lineage (`uuid`, kept by load), a block
        fully evicted is deleted. The partial last block, the mutable columns (reward, bag_count),
        the bag table and the counters are written whole each save. Every data file name carries
        the save counter, so a save never overwrites a file the current manifest references;
        files are written atomically and the manifest (sizes, crc32s, counters) last, so a crash
        at any point leaves the previous save loadable. The previous manifest and its files are
        kept until the next save (MANIFEST_PREVIOUS), so that a caller whose own commit point
        comes after this save (the run checkpoint) can still load the save it committed to.
        Returns the save counter. One writer per directory.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        previous = _previous_manifest(directory)
        reusable = {}
        if previous and previous["uuid"] == self.uuid and previous["block_size"] == block_size:
            reusable = {b[0]: b for b in previous["blocks"] if b[2] == (b[0] + 1) * block_size}
        save = previous["save"] + 1 if previous else 0
        files, blocks = {}, []
        for block in range(self._oldest // block_size, -(-self._total // block_size)):
            lo = max(block * block_size, self._oldest)
            hi = min((block + 1) * block_size, self._total)
            old = reusable.get(block)
            if old is not None and old[1] <= lo and _intact(directory, previous["files"], old[3]):
                blocks.append(old)
                files[old[3]] = previous["files"][old[3]]
                continue
            name = f"block-{block:07d}-{save:06d}.npz"
            row = np.arange(lo, hi) % self.capacity
            columns = {c: getattr(self, c)[row] for c in IMMUTABLE}
            files[name] = _write_npz(directory / name, columns)
            blocks.append([block, lo, hi, name])
        live = np.arange(self._oldest, self._total) % self.capacity
        table = self.bags()
        mutable = f"mutable-{save:06d}.npz"
        files[mutable] = _write_npz(directory / mutable, {
            "reward": self.reward[live], "bag_count": self.bag_count[live],
            "bag_start": table.start, "bag_end": table.end, "bag_reward": table.reward})
        fsync_dir(directory)
        manifest = {
            "format": FORMAT, "version": VERSION, "uuid": self.uuid, "save": save,
            "capacity": self.capacity, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
            "bag_capacity": self.bag_capacity, "block_size": block_size,
            "total": self._total, "oldest": self._oldest, "settled": self._settled,
            "bags_total": self._bags_total, "oldest_bag": self._oldest_bag,
            "blocks": blocks, "mutable": mutable, "files": files,
        }
        if previous:  # a copy, not a rename: manifest.json must exist at every moment
            write_atomic(directory / MANIFEST_PREVIOUS, (directory / MANIFEST).read_bytes())
        _write_manifest(directory, manifest)
        keep = set(files) | set(previous["files"] if previous else ())
        for path in directory.iterdir():
            ours = path.suffix == ".tmp" or path.name.startswith(("block-", "mutable-"))
            if ours and path.name not in keep:
                path.unlink()
        return save

    @classmethod
    def load(cls, directory: str | os.PathLike, save: int | None = None,
             capacity: int | None = None) -> ReplayBuffer:
        """Restore a buffer saved by `save`, bit for bit: the latest save, or the one numbered
        `save` (the latest or the one before it), in a buffer of `capacity` where that is larger
        than the saved one (a run extended to more steps). Verifies the manifest and every file
        it lists, and raises RlbrError on anything missing, corrupt or inconsistent."""
        directory = Path(directory)
        if save is None:
            m = _previous_manifest(directory, strict=True)
        else:
            found = [_previous_manifest(directory, name=n) for n in (MANIFEST, MANIFEST_PREVIOUS)]
            m = next((f for f in found if f is not None and f["save"] == save), None)
            if m is None:
                raise RlbrError(f"replay buffer in {directory} has no intact save {save}")
        try:
            data = {name: _read_npz(directory, name, entry) for name, entry in m["files"].items()}
            grown = max(m["capacity"], capacity or 0)  # as many bags as steps, if so saved
            bags = grown if m["bag_capacity"] == m["capacity"] else m["bag_capacity"]
            buffer = cls(grown, m["obs_dim"], m["act_dim"], bags)
            total, oldest, settled = m["total"], m["oldest"], m["settled"]
            bags_total, oldest_bag = m["bags_total"], m["oldest_bag"]
            if not (0 <= oldest <= settled <= total and total - oldest <= buffer.capacity
                    and 0 <= oldest_bag <= bags_total
                    and bags_total - oldest_bag <= buffer.bag_capacity):
                raise ValueError("inconsistent counters")
            covered = oldest
            for block, lo, hi, name in sorted(m["blocks"]):
                if lo > covered or hi <= covered:
                    raise ValueError(f"block {block} covers [{lo}, {hi}), expected {covered} on")
                part = slice(covered - lo, hi - lo)
                row = np.arange(covered, hi) % buffer.capacity
                for column in IMMUTABLE:
                    values = data[name][column]
                    if values.dtype != getattr(buffer, column).dtype or len(values) != hi - lo:
                        raise ValueError(f"column {column} of {name} has the wrong type or length")
                    getattr(buffer, column)[row] = values[part]
                covered = hi
            if covered != total:
                raise ValueError(f"blocks end at {covered}, expected {total}")
            mutable = data[m["mutable"]]
            live = np.arange(oldest, total) % buffer.capacity
            bag_row = np.arange(oldest_bag, bags_total) % buffer.bag_capacity
            targets = [("reward", buffer.reward, live), ("bag_count", buffer.bag_count, live),
                       ("bag_start", buffer._bag_start, bag_row),
                       ("bag_end", buffer._bag_end, bag_row),
                       ("bag_reward", buffer._bag_reward, bag_row)]
            for column, target, index in targets:
                if mutable[column].dtype != target.dtype or len(mutable[column]) != len(index):
                    raise ValueError(f"{column} has the wrong type or length")
                target[index] = mutable[column]
            buffer.uuid = str(m["uuid"])
        except RlbrError:
            raise
        except (KeyError, TypeError, ValueError) as e:
            raise RlbrError(f"replay buffer in {directory} is corrupt: {e!r}") from None
        buffer._total, buffer._oldest, buffer._settled = total, oldest, settled
        buffer._bags_total, buffer._oldest_bag = bags_total, oldest_bag
        return buffer


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> dict:
    """Write arrays as an uncompressed .npz atomically; returns the manifest entry."""
    stream = io.BytesIO()
    np.savez(stream, **arrays)
    data = stream.getvalue()
    write_atomic(path, data)
    return {"bytes": len(data), "crc32": zlib.crc32(data)}


def _manifest_crc(manifest: dict) -> int:
    """crc32 of the manifest's canonical JSON without its own crc32 field."""
    body = {k: v for k, v in manifest.items() if k != "crc32"}
    return zlib.crc32(json.dumps(body, sort_keys=True).encode())


def _write_manifest(directory: Path, manifest: dict) -> None:
    manifest = {**manifest, "crc32": _manifest_crc(manifest)}
    write_atomic(directory / MANIFEST, json.dumps(manifest, indent=1).encode())
    fsync_dir(directory)


def _previous_manifest(directory: Path, strict: bool = False, name: str = MANIFEST) -> dict | None:
    """The directory's manifest; None (or RlbrError when strict) if missing or unreadable."""
    try:
        manifest = json.loads((directory / name).read_bytes())
        if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
            raise ValueError(f"not a version-{VERSION} {FORMAT} manifest")
        if manifest.get("crc32") != _manifest_crc(manifest):
            raise ValueError("its crc32 does not match its content")
        return manifest
    except FileNotFoundError:
        if strict:
            raise RlbrError(f"no replay buffer at {directory} ({name} is missing)") from None
    except (ValueError, AttributeError) as e:
        if strict:
            raise RlbrError(f"replay buffer manifest {directory / name} is corrupt: "
                            f"{e}") from None
    return None


def _intact(directory: Path, files: dict, name: str) -> bool:
    """Cheap check that a file the previous manifest lists is still there with its size."""
    try:
        return (directory / name).stat().st_size == files[name]["bytes"]
    except OSError:
        return False


def _read_npz(directory: Path, name: str, entry: dict) -> dict[str, np.ndarray]:
    try:
        data = (directory / name).read_bytes()
    except OSError as e:
        raise RlbrError(f"replay buffer file {directory / name} is missing or unreadable: "
                        f"{e}") from None
    if len(data) != entry["bytes"] or zlib.crc32(data) != entry["crc32"]:
        raise RlbrError(f"replay buffer file {directory / name} does not match the manifest "
                        "(size or crc32): it is corrupt")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return dict(npz)
    except (ValueError, OSError, zipfile.BadZipFile) as e:
        raise RlbrError(f"replay buffer file {directory / name} is unreadable: {e}") from None


# --------------------------------------------------------------------- device mirror (JAX)


@functools.cache
def device_scatter():
    """A jitted `columns[i][rows] = values[i]` on device arrays, donating the old columns: how
    the mirror, and methods keeping their own device columns (hc, shaping), write changed rows."""
    import jax

    @functools.partial(jax.jit, donate_argnums=0)
    def scatter(columns, rows, values):
        return tuple(c.at[rows].set(v) for c, v in zip(columns, values))

    return scatter


class DeviceMirror:
    """Full-capacity JAX copies of what SAC samples: obs, action, next_obs, reward and discount
    (1 - terminated; truncation keeps 1 and bootstraps). `sync` uploads only the rows added since
    the last sync and the rewards rewritten since (buffer.take_dirty), with a jitted scatter into
    donated arrays, so it costs O(changed rows), not O(capacity). Row counts are padded to powers
    of two to bound recompiles. SAC samples inside jit with
    rows = (oldest + randint(0, settled - oldest)) % capacity.
    """

    def __init__(self, buffer: ReplayBuffer):
        import jax.numpy as jnp

        n = buffer.capacity
        self.capacity = n
        self.obs = jnp.zeros((n, buffer.obs_dim), jnp.float32)
        self.action = jnp.zeros((n, buffer.act_dim), jnp.float32)
        self.next_obs = jnp.zeros((n, buffer.obs_dim), jnp.float32)
        self.reward = jnp.zeros(n, jnp.float32)
        self.discount = jnp.ones(n, jnp.float32)
        self.oldest = self.settled = 0
        self._synced = 0  # absolute index up to which rows are uploaded
        buffer.take_dirty()  # the first sync uploads every live reward anyway
        self.sync(buffer)

    def _rows(self, lo: int, hi: int) -> np.ndarray:
        """Rows of absolute [lo, hi), padded with the last one to a power of two (>= 256)."""
        size = max(256, 1 << (hi - lo - 1).bit_length())
        return (np.minimum(np.arange(lo, lo + size), hi - 1) % self.capacity).astype(np.int32)

    def sync(self, buffer: ReplayBuffer) -> None:
        lo, hi = max(self._synced, buffer.oldest), buffer.total
        if hi > lo:
            row = self._rows(lo, hi)
            columns = (self.obs, self.action, self.next_obs, self.reward, self.discount)
            values = (buffer.obs[row], buffer.action[row], buffer.next_obs[row], buffer.reward[row],
                      1.0 - buffer.terminated[row].astype(np.float32))
            (self.obs, self.action, self.next_obs, self.reward,
             self.discount) = device_scatter()(columns, row, values)
        dirty_lo, dirty_hi = buffer.take_dirty()
        if dirty_hi > dirty_lo:
            row = self._rows(dirty_lo, dirty_hi)
            (self.reward,) = device_scatter()((self.reward,), row, (buffer.reward[row],))
        self._synced = hi
        self.oldest, self.settled = buffer.oldest, buffer.settled

    @property
    def arrays(self) -> dict:
        """The columns by name, as SAC's update takes them."""
        return {"obs": self.obs, "action": self.action, "next_obs": self.next_obs,
                "reward": self.reward, "discount": self.discount}
