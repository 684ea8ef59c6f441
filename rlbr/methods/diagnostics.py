"""Reward-recovery diagnostics for any learned per-step reward r̂ (issue 5, item 6).

Two numbers say how well a model redistributes bag rewards: the Pearson correlation of r̂ with
the hidden step reward (does it find *where* the reward is?) and the mean absolute error of its
bag sums, |Σ_{t∈B} r̂_t − R(B)| (does it keep the bag totals it was trained on?). They take plain
arrays, so a method's training loop and an offline benchmark compute them the same way. The
hidden step reward is an input here only: no training code reads it.
"""

from __future__ import annotations

import math

import numpy as np

from rlbr.buffer import BagTable, ReplayBuffer

RECOVERY_METRICS = ("recovery_pearson", "recovery_bag_error")


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation; nan when either side is constant or there are < 2 points."""
    if len(x) < 2 or np.std(x) == 0 or np.std(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


def recovery(predicted: np.ndarray, step_reward: np.ndarray, bags: BagTable,
             lo: int) -> dict[str, float]:
    """Score r̂ on the consecutive absolute steps lo, lo+1, ... (`predicted` and `step_reward`
    are aligned with them): Pearson r over every step, gap steps included, and the mean
    |Σ_B r̂ − R(B)| over the bags of `bags` lying wholly inside those steps (nan if none)."""
    n = len(predicted)
    inside = (bags.start >= lo) & (bags.end < lo + n)
    cumsum = np.concatenate([[0.0], np.cumsum(predicted, dtype=np.float64)])
    sums = cumsum[bags.end[inside] - lo + 1] - cumsum[bags.start[inside] - lo]
    errors = np.abs(sums - bags.reward[inside])
    return {"recovery_pearson": pearson(predicted, step_reward),
            "recovery_bag_error": float(errors.mean()) if errors.size else math.nan}


def complete_episodes(buffer: ReplayBuffer) -> tuple[np.ndarray, np.ndarray]:
    """Absolute (starts, ends), inclusive, of the episodes that are complete, settled and wholly
    live, oldest first."""
    idx = np.arange(buffer.oldest, buffer.settled)
    rows = buffer.rows(idx)
    ends = idx[buffer.terminated[rows] | buffer.truncated[rows]]
    starts = ends - buffer.step[buffer.rows(ends)]
    live = starts >= buffer.oldest
    return starts[live], ends[live]


def latest_episode(buffer: ReplayBuffer) -> tuple[int, int] | None:
    """Absolute [start, end] of the latest episode that is complete, settled and wholly live."""
    starts, ends = complete_episodes(buffer)
    return (int(starts[-1]), int(ends[-1])) if len(ends) else None


def episode_redistribution(method, buffer: ReplayBuffer) -> dict[str, np.ndarray] | None:
    """For the case-study plot (rlbr.experiments.plots.redistribution): along the latest
    complete episode, the hidden step reward, the method's r̂ and the episode's bags (start, end
    in episode steps, reward); None when the method learns no r̂ or no episode is complete."""
    episode = latest_episode(buffer)
    if episode is None:
        return None
    start, end = episode
    predicted = method.predict(buffer, start, end + 1)
    if predicted is None:
        return None
    table = buffer.bags()
    inside = (table.start >= start) & (table.end <= end)
    bags = np.stack([table.start[inside] - start, table.end[inside] - start,
                     table.reward[inside]], axis=1)
    return {"step_reward": buffer.step_reward[buffer.rows(np.arange(start, end + 1))],
            "predicted": np.asarray(predicted, np.float32), "bags": bags}
