"""IRCR as the RLBR authors adapted it to bags (methods.md §7.1, option (a)).

Every step of bag B carries R(B), the bag's sum; SAC sees it min-max normalised,
(R(B) - R_min) / (R_max - R_min), with running extrema over every bag generated so far (the
RunningRange that --reward-norm bag-rate keeps of R(B)/|B| for the other methods). Gap
steps carry 0 before normalisation (as in the authors' code); a step in two overlapping bags keeps
the label of the earlier bag.
"""

from __future__ import annotations

import numpy as np

from rlbr.buffer import ranges
from rlbr.methods.base import Method, RunningRange


class IRCR(Method):
    name = "ircr"
    normalisable = False  # it has its own normaliser, of R(B)
    redistributes = True

    def __init__(self, settings, run, obs_dim, act_dim):
        super().__init__(settings, run, obs_dim, act_dim)
        self.bag_sums = RunningRange()

    def label(self, buffer, bags, lo, hi):
        if len(bags.id) == 0:
            return
        # Overlaps: steps that the previous bag (previous id) covers keep its label. Bags of
        # different episodes never overlap, so no episode check is needed.
        lo_id = int(bags.id[0])
        prev_end = np.empty(len(bags.id), np.int64)
        prev_end[1:] = bags.end[:-1]
        prev_end[0] = buffer.bags(lo_id - 1, lo_id).end[0] if lo_id > buffer.oldest_bag else -1
        first = np.maximum(bags.start, prev_end + 1)
        idx, segment = ranges(first, bags.end - first + 1)
        buffer.write_rewards(idx, bags.reward[segment])
        self.bag_sums.observe(bags.reward)

    def reward_affine(self):
        return self.bag_sums.affine()

    def state_dict(self):
        return self.bag_sums.state_dict()

    def load_state_dict(self, state):
        self.bag_sums.load_state_dict(state)
