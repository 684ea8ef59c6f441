"""Probe of why `ircr` leads on Hopper `fixed:100` (benchmarks/results/learning/ircr-probe/).

`ircr` labels every step of bag B with R(B), so the steps of a bag cut short by a fall carry a
low label: an immediate penalty for falling that exact per-step labels (oracle, rbt) only give
through bootstrapping. `ircr-fill` is `ircr` without that effect, for `fixed:L` bags: each
step carries the bag's rate scaled to the nominal length, L * R(B) / |B|, which is R(B) on
every full bag, with the same running min-max normalisation. If the lead comes from the
penalty, `ircr-fill` falls back to `uniform`'s level. (It did not: the lead is the normaliser's.)

`rbt-minmax` and `oracle-minmax` are `rbt` and `oracle` seen by SAC through that same map:
(L r_t - m) / (M - m), with r_t the step's label (r̂_t, or the true step reward) and m and M the
running extrema of L R(B) / |B| over every bag closed. On `fixed:L` they differ from `ircr-fill`
only in r_t against the uniform share R(B) / |B|, so they compare the redistributions under the
normaliser that gives ircr its lead.

Usage: python benchmarks/ircr_probe.py RLBR_TRAIN_ARGS... --method M, M one of ircr-fill,
rbt-minmax, oracle-minmax (it registers them for this process only, then runs `rlbr train`).
"""

from __future__ import annotations

import sys

import numpy as np

from rlbr.bags import parse_bags
from rlbr.cli import main
from rlbr.methods import METHODS
from rlbr.methods.ircr import IRCR
from rlbr.methods.rbt import RBT
from rlbr.methods.simple import Oracle


def nominal_length(config) -> int:
    spec = parse_bags(config.bags)
    if spec.kind != "fixed":
        raise SystemExit(f"{config.method} needs fixed:L bags, got {config.bags!r}")
    return spec.hi


def scaled_rate(bags, nominal: int) -> np.ndarray:
    """Each bag's reward per step times the nominal length: R(B) on every full bag."""
    return nominal * bags.reward / (bags.end - bags.start + 1)


class IRCRFill(IRCR):
    name = "ircr-fill"

    def __init__(self, config, obs_dim, act_dim):
        super().__init__(config, obs_dim, act_dim)
        self.nominal = nominal_length(config)

    def label(self, buffer, bags, lo, hi):
        """IRCR's labelling and running extrema, on each bag's rate scaled to the full length."""
        super().label(buffer, bags._replace(reward=scaled_rate(bags, self.nominal)), lo, hi)


class MinMaxMap:
    """SAC sees a method's per-step labels through ircr-fill's map: (L r_t - m) / (M - m), with m
    and M the running extrema of L R(B) / |B| over every bag closed."""

    def __init__(self, config, obs_dim, act_dim):
        super().__init__(config, obs_dim, act_dim)
        self.nominal = nominal_length(config)
        self.r_min, self.r_max = np.inf, -np.inf

    def label(self, buffer, bags, lo, hi):
        super().label(buffer, bags, lo, hi)
        if len(bags.id):
            rate = scaled_rate(bags, self.nominal)
            self.r_min = min(self.r_min, float(rate.min()))
            self.r_max = max(self.r_max, float(rate.max()))

    def reward_affine(self):
        if not np.isfinite(self.r_min):
            return 1.0, 0.0
        scale, shift = IRCR.reward_affine(self)  # IRCR's map of the same r_min and r_max
        return self.nominal * scale, shift

    def state_dict(self):
        return {**super().state_dict(), "r_min": self.r_min, "r_max": self.r_max}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.r_min, self.r_max = float(state["r_min"]), float(state["r_max"])


class RBTMinMax(MinMaxMap, RBT):
    name = "rbt-minmax"


class OracleMinMax(MinMaxMap, Oracle):
    name = "oracle-minmax"


if __name__ == "__main__":
    for method in IRCRFill, RBTMinMax, OracleMinMax:
        METHODS[method.name] = method
    sys.exit(main(["train", *sys.argv[1:]]))
