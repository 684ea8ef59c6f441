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


class BagCutter:
    """Cuts one episode into bags, step by step.

    `step(reward, last)` takes the step reward of the next step and returns the bags that close
    at it. `last` closes every open bag (termination or truncation). A bag's reward is the sum of
    the step rewards it covers, so a step covered by two overlapping bags counts in both.
    """

    def __init__(self, spec: BagSpec, seed: int, episode: int):
        self.spec = spec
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
        for bag in self._open:
            bag[2] += float(reward)
            if last or bag[1] == self.t:
                closed.append(Bag(bag[0], self.t, bag[2]))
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


def cut_episode(spec: BagSpec | str, rewards, seed: int = 0, episode: int = 0) -> list[Bag]:
    """All bags of one finished episode with the given step rewards (offline use and tests)."""
    if isinstance(spec, str):
        spec = parse_bags(spec)
    cutter = BagCutter(spec, seed, episode)
    bags: list[Bag] = []
    for t, r in enumerate(rewards):
        bags.extend(cutter.step(r, last=t == len(rewards) - 1))
    return bags
