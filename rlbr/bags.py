"""Bag protocols: the `--bags` grammar and the online cutting of an episode into bags.

A bag is (start, end, reward) with `start..end` inclusive step indices of one episode. Bags are
cut as steps arrive, so the same code serves the live environment wrapper and offline labelling.
Each episode draws its bag lengths from its own generator, seeded by (seed, episode index): the
bags of episode k do not depend on how long earlier episodes were.
"""

from __future__ import annotations

import dataclasses
import re
from typing import NamedTuple

import numpy as np

from rlbr.errors import RlbrError

PAPER_SETTINGS = {
    "short": "range:25-200",
    "long": "range:100-500",
    "narrow": "arbitrary:25-200:-10..10",
    "broad": "arbitrary:100-200:-40..40",
}

BAG_REWARD_GRAMMAR = "sum, mean, max, min, discounted:G (0 < G <= 1)"

GRAMMAR = "dense, fixed:L, traj, range:LO-HI, arbitrary:LO-HI:GLO..GHI, " + ", ".join(PAPER_SETTINGS)

_INT = r"(-?\w+)"
_PATTERNS = {
    "fixed": re.compile(rf"fixed:{_INT}"),
    "range": re.compile(rf"range:{_INT}-{_INT}"),
    "arbitrary": re.compile(rf"arbitrary:{_INT}-{_INT}:{_INT}\.\.{_INT}"),
}


class Bag(NamedTuple):
    start: int
    end: int
    reward: float


@dataclasses.dataclass(frozen=True)
class BagSpec:
    """A parsed bag spec. `lo`/`hi` bound bag lengths (None: until episode end); `gap_lo`/`gap_hi`
    bound the interval between a bag's end and the next bag's start (> 0 gap, < 0 overlap)."""

    text: str
    kind: str
    lo: int | None = None
    hi: int | None = None
    gap_lo: int = 0
    gap_hi: int = 0

    @property
    def tiles(self) -> bool:
        """True when bags cover every step exactly once."""
        return self.kind != "arbitrary"

    @property
    def max_len(self) -> int | None:
        return self.hi


def _int(spec: str, word: str) -> int:
    try:
        return int(word)
    except ValueError:
        raise RlbrError(f"bag spec {spec!r}: {word!r} is not an integer (grammar: {GRAMMAR})") from None


def parse_bags(spec: str) -> BagSpec:
    """Parse a `--bags` string; any malformed spec raises RlbrError naming the problem."""
    text = spec.strip()
    resolved = PAPER_SETTINGS.get(text, text)
    if resolved == "dense":
        return BagSpec(text, "dense", 1, 1)
    if resolved == "traj":
        return BagSpec(text, "traj")
    head = resolved.split(":", 1)[0]
    pattern = _PATTERNS.get(head)
    match = pattern.fullmatch(resolved) if pattern else None
    if match is None:
        raise RlbrError(f"unknown bag spec {spec!r} (grammar: {GRAMMAR})")
    numbers = [_int(spec, w) for w in match.groups()]
    if head == "fixed":
        (length,) = numbers
        if length < 1:
            raise RlbrError(f"bag spec {spec!r}: bag length must be >= 1, got {length}")
        return BagSpec(text, "fixed", length, length)
    lo, hi = numbers[:2]
    if lo < 1:
        raise RlbrError(f"bag spec {spec!r}: bag length LO must be >= 1, got {lo}")
    if lo > hi:
        raise RlbrError(f"bag spec {spec!r}: bag length LO ({lo}) is greater than HI ({hi})")
    if head == "range":
        return BagSpec(text, "range", lo, hi)
    gap_lo, gap_hi = numbers[2:]
    if gap_lo > gap_hi:
        raise RlbrError(f"bag spec {spec!r}: interval GLO ({gap_lo}) is greater than GHI ({gap_hi})")
    if -gap_lo >= lo:
        raise RlbrError(
            f"bag spec {spec!r}: an overlap of {-gap_lo} steps would swallow a whole bag of "
            f"{lo} steps (need GLO > -LO)"
        )
    return BagSpec(text, "arbitrary", lo, hi, gap_lo, gap_hi)


@dataclasses.dataclass(frozen=True)
class BagReward:
    """A parsed `--bag-reward`: what a bag reports of the step rewards r_b..r_e it covers.

    `sum` Σ r_t (the paper), `mean` Σ r_t / n, `max` / `min` the extreme r_t, `discounted:G`
    Σ G^(t−b) r_t (G⁰ at the bag's first step; `discounted:1` is `sum`). The first three are
    linear, R = Σ ω_t r_t; `weights(n)` gives ω scaled so that the first step weighs 1 and
    `label_scale(n)` the factor that brings R to that scale (n for `mean`, else 1), so that a
    sum-based objective (Σ ω r̂ − s·R)² reads `mean` exactly as `sum` on the label n·R."""

    text: str = "sum"
    kind: str = "sum"
    gamma: float = 1.0

    @property
    def linear(self) -> bool:
        return self.kind in ("sum", "mean", "discounted")

    def weights(self, length: int | np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
        """ω of the steps at `offsets` (default 0..n−1) into bags of `length`, first step 1."""
        if offsets is None:
            offsets = np.arange(int(length))
        if not self.linear:
            raise ValueError(f"bag reward {self.text} is not a weighted sum")
        if self.kind == "discounted":
            return np.power(self.gamma, offsets, dtype=np.float64)
        return np.ones(np.shape(offsets))

    def label_scale(self, length) -> np.ndarray:
        """The factor s with s·R = Σ weights·r: |B| for `mean`, 1 otherwise."""
        length = np.asarray(length, np.float64)
        return length if self.kind == "mean" else np.ones_like(length)

    def constant(self, reward, length) -> np.ndarray:
        """The per-step c with agg(c, ..., c) = R: R/n (sum), R (mean, max, min) and
        R(1−G)/(1−G^n) (discounted): the rule of `uniform`."""
        reward, length = np.asarray(reward, np.float64), np.asarray(length, np.float64)
        if self.kind == "sum":
            return reward / length
        if self.kind == "discounted" and self.gamma != 1.0:
            return reward * (1 - self.gamma) / (1 - np.power(self.gamma, length))
        if self.kind == "discounted":
            return reward / length
        return reward

    def aggregate(self, rewards) -> float:
        """The bag reward of a bag with these step rewards (tests and offline labelling)."""
        r = np.asarray(rewards, np.float64)
        if self.kind == "max":
            return float(r.max())
        if self.kind == "min":
            return float(r.min())
        return float(self.weights(len(r)) @ r / self.label_scale(len(r)))


def parse_bag_reward(text: str | BagReward) -> BagReward:
    """Parse a `--bag-reward` string; anything else than the grammar raises RlbrError."""
    if isinstance(text, BagReward):
        return text
    word = str(text).strip()
    if word in ("sum", "mean", "max", "min"):
        return BagReward(word, word)
    head, _, tail = word.partition(":")
    if head == "discounted" and tail:
        try:
            gamma = float(tail)
        except ValueError:
            raise RlbrError(f"bag reward {text!r}: G {tail!r} is not a number "
                            f"(grammar: {BAG_REWARD_GRAMMAR})") from None
        if not 0.0 < gamma <= 1.0:
            raise RlbrError(f"bag reward {text!r}: G must be in (0, 1], got {gamma}")
        return BagReward(word, "discounted", gamma)
    raise RlbrError(f"unknown bag reward {text!r} (grammar: {BAG_REWARD_GRAMMAR})")


SUM = BagReward()


class BagCutter:
    """Cuts one episode into bags, step by step.

    `step(reward, last)` takes the step reward of the next step and returns the bags that close
    at it. `last` closes every open bag (termination or truncation). A bag's reward is the
    `bag_reward` aggregate (default the sum) of the step rewards it covers, so a step covered by
    two overlapping bags counts in both.
    """

    def __init__(self, spec: BagSpec, seed: int, episode: int, bag_reward: BagReward = SUM):
        self.spec = spec
        self.bag_reward = bag_reward
        self._rng = np.random.default_rng([seed, episode])
        self.t = 0  # index of the next step
        self._next_start = 0
        self._open: list[list] = []  # [start, nominal end (None: episode end), reward sum]

    def _draw_length(self) -> int | None:
        if self.spec.lo is None:
            return None
        return int(self._rng.integers(self.spec.lo, self.spec.hi + 1))

    def _open_new_bags(self) -> None:
        while self._next_start <= self.t:
            start, length = self._next_start, self._draw_length()
            if length is None:
                self._open.append([start, None, 0.0])
                self._next_start = np.iinfo(np.int64).max
                return
            self._open.append([start, start + length - 1, 0.0])
            gap = 0
            if self.spec.kind == "arbitrary":
                gap = int(self._rng.integers(self.spec.gap_lo, self.spec.gap_hi + 1))
            self._next_start = start + length + gap

    def step(self, reward: float, last: bool) -> list[Bag]:
        self._open_new_bags()
        closed, still_open = [], []
        kind = self.bag_reward.kind
        for bag in self._open:
            if kind == "sum" or kind == "mean":
                bag[2] += float(reward)
            elif kind == "discounted":
                bag[2] += self.bag_reward.gamma ** (self.t - bag[0]) * float(reward)
            elif bag[0] == self.t:  # max, min: the first step opens the running extreme
                bag[2] = float(reward)
            else:
                bag[2] = (max if kind == "max" else min)(bag[2], float(reward))
            if last or bag[1] == self.t:
                value = bag[2] / (self.t - bag[0] + 1) if kind == "mean" else bag[2]
                closed.append(Bag(bag[0], self.t, value))
            else:
                still_open.append(bag)
        self._open = still_open
        self.t += 1
        return closed

    @property
    def settled(self) -> int:
        """Number of leading steps whose bag membership and labels are final: every step before
        the earliest open bag (no future bag can start before a step already taken)."""
        return min((bag[0] for bag in self._open), default=self.t)

    def state(self) -> dict:
        return {"rng": self._rng.bit_generator.state, "t": self.t,
                "next_start": int(self._next_start), "open": [list(b) for b in self._open]}

    def load_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state["rng"]
        self.t, self._next_start = state["t"], state["next_start"]
        self._open = [list(b) for b in state["open"]]


def cut_episode(spec: BagSpec | str, rewards, seed: int = 0, episode: int = 0,
                bag_reward: BagReward | str = SUM) -> list[Bag]:
    """All bags of one finished episode with the given step rewards (offline use and tests)."""
    if isinstance(spec, str):
        spec = parse_bags(spec)
    cutter = BagCutter(spec, seed, episode, parse_bag_reward(bag_reward))
    bags: list[Bag] = []
    for t, r in enumerate(rewards):
        bags.extend(cutter.step(r, last=t == len(rewards) - 1))
    return bags
