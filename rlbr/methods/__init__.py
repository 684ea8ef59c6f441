"""Reward-redistribution methods, one module each behind the `Method` interface (base.py).

| name      | module    | what SAC trains on                                   |
|-----------|-----------|------------------------------------------------------|
| oracle    | simple.py | the hidden step reward (upper reference)             |
| sac       | simple.py | R(B) on the bag's last step, 0 elsewhere             |
| uniform   | simple.py | R(B)/|B| on every step of the bag                    |
| ircr      | ircr.py   | R(B) on every step, min-max normalised (RLBR's IRCR) |
| rrd       | rrd.py    | r̂(s, a, s') of a randomized-return-decomposition MLP  |
| rrd-unbiased | rrd.py | the same with the bias-corrected (unbiased) loss     |
| diaster   | diaster.py | r̂(s, a) regressed on differences of a GRU sub-trajectory return |
| lrr       | lrr.py    | μ(s, a) of per-step Gaussians fitted by bag likelihood |
| rbt       | rbt.py    | r̂(s_t, a_t) of the Reward Bag Transformer            |
| rbt-nobidir, rbt-nostate, rbt-none | rbt.py | the RBT ablations               |
| hc        | hc.py     | R(B) at the bag end; critic H(interval so far) + C   |
| rnd       | rnd.py    | R(B) at the bag end + a normalised RND bonus         |
| lirpg     | lirpg.py  | not SAC: PPO on a learned r_in(s, a) (meta-gradient from R(B) at the bag end) |
| shaping   | shaping.py | R(B) at the bag end + z(s, a)·R(B)/|B|, z learnt by MGL (our BiPaRS variant) |
"""

from __future__ import annotations

from rlbr.errors import RlbrError
from rlbr.methods.base import Method
from rlbr.methods.diaster import Diaster
from rlbr.methods.hc import HC
from rlbr.methods.ircr import IRCR
from rlbr.methods.lirpg import LIRPG
from rlbr.methods.lrr import LRR
from rlbr.methods.rbt import RBT, RBTNoBidir, RBTNone, RBTNoState
from rlbr.methods.rnd import RND
from rlbr.methods.rrd import RRD, RRDUnbiased
from rlbr.methods.shaping import Shaping
from rlbr.methods.simple import BagEnd, Oracle, Uniform

METHODS: dict[str, type[Method]] = {m.name: m for m in (
    Oracle, BagEnd, Uniform, IRCR, RRD, RRDUnbiased, Diaster, LRR, RBT, RBTNoBidir, RBTNoState,
    RBTNone, HC, RND, Shaping, LIRPG)}


def make_method(config, obs_dim: int, act_dim: int) -> Method:
    if config.method not in METHODS:
        raise RlbrError(f"unknown method {config.method!r} (choose from {', '.join(METHODS)})")
    return METHODS[config.method](config, obs_dim, act_dim)


__all__ = ["METHODS", "Method", "make_method"]
