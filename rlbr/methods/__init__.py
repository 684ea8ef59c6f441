"""Reward-redistribution methods, one module or package each behind the `Method` interface
(base.py); onthefly.py holds what rrd, lrr and diaster share (a reward model SAC reads on the fly).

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
| rbt       | rbt/      | r̂(s_t, a_t) of the Reward Bag Transformer            |
| rbt-nobidir, rbt-nostate, rbt-none | rbt/ | the RBT ablations               |
| hc        | hc/       | R(B) at the bag end; critic H(interval so far) + C   |
| rnd       | rnd.py    | R(B) at the bag end + a normalised RND bonus         |
| lirpg     | lirpg.py  | not SAC: PPO on a learned r_in(s, a) (meta-gradient from R(B) at the bag end) |
| shaping   | shaping.py | R(B) at the bag end + z(s, a)·R(B)/|B|, z learnt by MGL (our BiPaRS variant) |

Each method is built from its own config section (the TrainConfig field its `section` names) and
a `RunFacts` of the few run facts it reads (seed, parsed bag spec and bag reward, SAC config, ...);
rlbr.train.config.build_method assembles both from a run's config. A method of your own is a
`Method` subclass with a `name`, added with `register`; a module that registers it at import is
named on the command line as `--method MODULE:NAME` (examples/).
"""

from __future__ import annotations

import importlib

from rlbr.errors import RlbrError
from rlbr.methods.base import Method, RunFacts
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


def register(cls: type[Method]) -> type[Method]:
    """Add a method under its `name` (usable as a class decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Method)) or not getattr(cls, "name", ""):
        raise TypeError(f"{cls!r} is not a Method subclass with a name")
    known = METHODS.get(cls.name, cls)
    if known.__qualname__ != cls.__qualname__:  # the same class imported again may replace itself
        raise ValueError(f"a method named {cls.name!r} is registered already ({known!r})")
    METHODS[cls.name] = cls
    return cls


def get_method(name: str) -> type[Method]:
    """The method of a --method value: a registered name, or MODULE:NAME, which imports MODULE
    (that registers NAME) first."""
    module, sep, short = name.rpartition(":")
    if sep:
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise RlbrError(f"--method {name}: cannot import {module!r} ({e})") from None
    key = short if sep else name
    if key not in METHODS:
        where = f" (module {module!r} registers no method {short!r})" if sep else ""
        raise RlbrError(f"unknown method {name!r}{where}; choose from {', '.join(METHODS)} "
                        "or MODULE:NAME")
    return METHODS[key]


__all__ = ["METHODS", "Method", "RunFacts", "get_method", "register"]
