"""IRCR as the RLBR authors adapted it to bags (methods.md §7.1, option (a)).

Every step of bag B carries R(B), the bag's sum; SAC sees it min-max normalised,
(R(B) - R_min) / (R_max - R_min), with running extrema over every bag generated so far. Gap
steps carry 0 before normalisation (as in the authors' code); a step in two overlapping bags keeps
the label of the earlier bag.
"""

from __future__ import annotations

import numpy as np

from rlbr.buffer import ranges
from rlbr.methods.base import Method


class IRCR(Method):
    name = "ircr"

    def __init__(self, config, obs_dim, act_dim):
        super().__init__(config, obs_dim, act_dim)
        self.r_min, self.r_max = np.inf, -np.inf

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
        self.r_min = min(self.r_min, float(bags.reward.min()))
        self.r_max = max(self.r_max, float(bags.reward.max()))

    def reward_affine(self):
        if not np.isfinite(self.r_min):
            return 1.0, 0.0
        scale = 1.0 / max(self.r_max - self.r_min, 1e-8)
        return scale, -self.r_min * scale

    def state_dict(self):
        return {"r_min": self.r_min, "r_max": self.r_max}

    def load_state_dict(self, state):
        self.r_min, self.r_max = float(state["r_min"]), float(state["r_max"])
