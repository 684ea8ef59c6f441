"""Probe of why `ircr` leads on Hopper `fixed:100` (benchmarks/results/learning/ircr-probe/).

`ircr` labels every step of bag B with R(B), so the steps of a bag cut short by a fall carry a
low label: an immediate penalty for falling that exact per-step labels (oracle, rbt) only give
through bootstrapping. `ircr-fill` is `ircr` without that effect, for `fixed:L` bags: each
step carries the bag's rate scaled to the nominal length, L * R(B) / |B|, which is R(B) on
every full bag, with the same running min-max normalisation. If the lead comes from the
penalty, `ircr-fill` falls back to `uniform`'s level.

Usage: python benchmarks/ircr_probe.py RLBR_TRAIN_ARGS... --method ircr-fill
(it registers the method for this process only, then runs `rlbr train`).
"""

from __future__ import annotations

import sys

from rlbr.bags import parse_bags
from rlbr.buffer import ranges
from rlbr.cli import main
from rlbr.methods import METHODS
from rlbr.methods.ircr import IRCR


def nominal_length(config) -> int:
    spec = parse_bags(config.bags)
    if spec.kind != "fixed":
        raise SystemExit(f"{config.method} needs fixed:L bags, got {config.bags!r}")
    return spec.hi


class IRCRFill(IRCR):
    name = "ircr-fill"

    def __init__(self, config, obs_dim, act_dim):
        super().__init__(config, obs_dim, act_dim)
        self.nominal = nominal_length(config)

    def label(self, buffer, bags, lo, hi):
        if len(bags.id) == 0:
            return
        rate = self.nominal * bags.reward / (bags.end - bags.start + 1)
        idx, segment = ranges(bags.start, bags.end - bags.start + 1)  # fixed bags never overlap
        buffer.write_rewards(idx, rate[segment])
        self.r_min = min(self.r_min, float(rate.min()))
        self.r_max = max(self.r_max, float(rate.max()))


if __name__ == "__main__":
    METHODS[IRCRFill.name] = IRCRFill
    sys.exit(main(["train", *sys.argv[1:]]))
