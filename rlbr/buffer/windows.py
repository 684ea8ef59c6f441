"""Reward models' training windows over a ReplayBuffer: drawn, packed and tiled.

A window is up to W consecutive steps of one episode with the bags lying wholly inside it as its
targets. The functions read a buffer (a ReplayBuffer) through its public interface only: its
transition columns, its bag columns (row `id % bag_capacity`), its counters and the searches
`first_bag` and `first_step`; ReplayBuffer's methods of the same names call them.
"""

from __future__ import annotations

import dataclasses

import numpy as np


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
    # Padding repeats each row's last real position, as in _gather.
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


def sample_windows(buffer, rng: np.random.Generator, batch: int, length: int,
                   max_bags: int | None = None) -> Windows:
    """Bag-aligned training windows for reward models.

    Draws settled live bags uniformly; each window starts at its bag's start and spans up to
    `length` steps, cut at the episode end and at `settled`. Its targets are the bags wholly
    inside (at most `max_bags`, default `length`, which always suffices since starts strictly
    increase), so partial bags are never targets. A bag longer than `length` could never be
    a target: choose `length` >= the longest bag; drawing one raises ValueError.
    """
    ids, start, n = _draw(buffer, rng, batch, length)
    return _gather(buffer, start, n, length, ids, length if max_bags is None else max_bags)


def pack_windows(buffer, rng: np.random.Generator, batch: int, length: int) -> Windows:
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
        ids, start, n = _draw(buffer, rng, batch, length)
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
    alone = _gather(buffer, start, n, length, ids, length)
    return lay_windows(alone, np.array(rows), np.array(offsets), batch)


def window_fill(buffer, length: int) -> float:
    """The mean fraction of real steps in the windows of `length` steps that sample_windows
    lays from the settled live bags (1 when there are none): a window is cut at its episode's
    end, so with episodes much shorter than `length` most of a row is padding, which
    pack_windows fills instead."""
    hi_id = buffer.first_bag(buffer.bag_end, buffer.settled)
    if hi_id == buffer.oldest_bag:
        return 1.0
    start = buffer.bag_start[np.arange(buffer.oldest_bag, hi_id) % buffer.bag_capacity]
    episode = buffer.episode[start % buffer.capacity]
    stop = buffer.first_step(episode, "right")
    real = np.minimum(np.minimum(stop, buffer.settled) - start, length)
    return float(real.mean() / length)


def tile_windows(buffer, lo: int, hi: int, length: int) -> tuple[Windows, np.ndarray]:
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
    lo, hi = max(int(lo), buffer.oldest), min(int(hi), buffer.settled)
    if lo >= hi:
        empty = np.zeros(0, np.int64)
        windows = _gather(buffer, empty, empty, length, empty, length)
        return windows, windows.mask
    # The whole live episodes around [lo, hi), cut at settled; positions relative to `a`.
    a = int(buffer.first_step(buffer.episode[lo % buffer.capacity]))
    b = int(buffer.first_step(buffer.episode[(hi - 1) % buffer.capacity], "right"))
    b = min(b, buffer.settled)
    n = b - a
    episode = buffer.episode[np.arange(a, b) % buffer.capacity]
    breaks = np.flatnonzero(np.diff(episode)) + 1
    ep_start, ep_end = np.concatenate([[0], breaks]), np.concatenate([breaks, [n]])
    id_a = buffer.first_bag(buffer.bag_start, a)
    row = np.arange(id_a, buffer.first_bag(buffer.bag_start, b)) % buffer.bag_capacity
    bag_start, bag_end = buffer.bag_start[row] - a, buffer.bag_end[row] - a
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
    windows = _gather(buffer, a + start, count, length, first_bag, length)
    output = windows.mask & (windows.index >= lo) & (windows.index < hi)
    return windows, output


def _draw(buffer, rng: np.random.Generator, count: int, length: int):
    """Ids of `count` uniformly drawn settled live bags, with the start and real length of
    the window sample_windows lays from each."""
    hi_id = buffer.first_bag(buffer.bag_end, buffer.settled)  # bags ending before settled
    if hi_id == buffer.oldest_bag:
        raise ValueError("no settled bags to sample windows from")
    ids = rng.integers(buffer.oldest_bag, hi_id, size=count)
    row = ids % buffer.bag_capacity
    start, end = buffer.bag_start[row], buffer.bag_end[row]
    too_long = end - start + 1 > length
    if too_long.any():
        b = np.flatnonzero(too_long)[0]
        raise ValueError(f"bag {ids[b]} has {end[b] - start[b] + 1} steps, more than the "
                         f"window length {length}: choose length >= the longest bag")
    idx = start[:, None] + np.arange(length)
    settled = buffer.settled
    clipped = np.minimum(idx, settled - 1)
    episode = buffer.episode[clipped % buffer.capacity]
    n = ((idx < settled) & (episode == episode[:, :1])).sum(axis=1)
    return ids, start, n


def _gather(buffer, start: np.ndarray, n: np.ndarray, length: int, first_bag: np.ndarray,
            max_bags: int) -> Windows:
    """Gather windows of n[i] real steps from absolute start[i]; the candidate targets are
    the `max_bags` bags from id first_bag[i] on (the first bag starting in the window)."""
    offsets = np.arange(length)
    index = start[:, None] + np.minimum(offsets, n[:, None] - 1)
    mask = offsets < n[:, None]
    row = index % buffer.capacity
    bag = first_bag[:, None] + np.arange(max_bags)
    bag_row = bag % buffer.bag_capacity
    bag_start, bag_end = buffer.bag_start[bag_row], buffer.bag_end[bag_row]
    bag_mask = (bag < buffer.bags_total) & (bag_end < (start + n)[:, None])
    return Windows(
        index=index, mask=mask, obs=buffer.obs[row], action=buffer.action[row],
        next_obs=buffer.next_obs[row], terminated=buffer.terminated[row],
        timestep=buffer.step[row], segment=np.zeros(index.shape, np.int32),
        bag_lo=np.where(bag_mask, bag_start - start[:, None], 0).astype(np.int32),
        bag_hi=np.where(bag_mask, bag_end - start[:, None], 0).astype(np.int32),
        bag_reward=np.where(bag_mask, buffer.bag_reward[bag_row], 0).astype(np.float32),
        bag_mask=bag_mask,
    )
