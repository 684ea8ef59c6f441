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
from rlbr.cli import main
from rlbr.methods import METHODS
from rlbr.methods.ircr import IRCR


class IRCRFill(IRCR):
    name = "ircr-fill"

    def __init__(self, config, obs_dim, act_dim):
        super().__init__(config, obs_dim, act_dim)
        spec = parse_bags(config.bags)
        if spec.kind != "fixed":
            raise SystemExit(f"{config.method} needs fixed:L bags, got {config.bags!r}")
        self.nominal = spec.hi

    def label(self, buffer, bags, lo, hi):
        """IRCR's labelling and running extrema, on each bag's rate scaled to the full length."""
        rate = self.nominal * bags.reward / (bags.end - bags.start + 1)
        super().label(buffer, bags._replace(reward=rate), lo, hi)


if __name__ == "__main__":
    METHODS[IRCRFill.name] = IRCRFill
    sys.exit(main(["train", *sys.argv[1:]]))
