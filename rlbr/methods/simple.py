"""The methods that need no learned reward model: the references every learned method is judged by.

- `oracle`: SAC on the hidden step reward (the upper reference; it cheats by design).
- `sac`: SAC on the raw bag reward, R(B) on the bag's last step and 0 elsewhere.
- `uniform`: R(B)/|B| on every step of the bag (a step in two overlapping bags gets both shares);
  under another --bag-reward, the constant c with agg(c, ..., c) = R(B) (BagReward.constant:
  R for mean, R(1−G)/(1−G^n) for discounted:G, and R for max and min, a heuristic there).
"""

from __future__ import annotations

import numpy as np

from rlbr.buffer import ReplayBuffer
from rlbr.methods.base import Method


def add_rewards(buffer: ReplayBuffer, idx: np.ndarray, values: np.ndarray) -> None:
    """Add `values` to the reward of steps `idx` (absolute), repeated steps adding up."""
    steps, inverse = np.unique(idx, return_inverse=True)
    totals = np.zeros(len(steps))
    np.add.at(totals, inverse, values)
    buffer.write_rewards(steps, buffer.reward[buffer.rows(steps)] + totals)


class Oracle(Method):
    name = "oracle"

    def label(self, buffer, bags, lo, hi):
        idx = np.arange(lo, hi)
        buffer.write_rewards(idx, buffer.step_reward[buffer.rows(idx)])


class BagEnd(Method):
    name = "sac"

    def label(self, buffer, bags, lo, hi):
        add_rewards(buffer, bags.end, bags.reward)


class Uniform(Method):
    name = "uniform"

    def label(self, buffer, bags, lo, hi):
        idx, segment = buffer.bag_steps(bags.id)
        add_rewards(buffer, idx, self.uniform_share(bags)[segment])
