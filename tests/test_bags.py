"""Properties of the bag protocols over random episode lengths, seeds and specs."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlbr.bags import BagCutter, cut_episode, parse_bags
from rlbr.errors import RlbrError

PAPER = {"short": (25, 200), "long": (100, 500), "narrow": (25, 200), "broad": (100, 200)}


@st.composite
def bag_specs(draw) -> str:
    """Any valid spec: the fixed words, the paper names, or random fixed/range/arbitrary."""
    kind = draw(st.sampled_from(["dense", "traj", "paper", "fixed", "range", "arbitrary"]))
    if kind in ("dense", "traj"):
        return kind
    if kind == "paper":
        return draw(st.sampled_from(sorted(PAPER)))
    lo = draw(st.integers(1, 300))
    if kind == "fixed":
        return f"fixed:{lo}"
    hi = lo + draw(st.integers(0, 300))
    if kind == "range":
        return f"range:{lo}-{hi}"
    gap_lo = draw(st.integers(-(lo - 1), 50))
    gap_hi = gap_lo + draw(st.integers(0, 80))
    return f"arbitrary:{lo}-{hi}:{gap_lo}..{gap_hi}"


episodes = st.tuples(bag_specs(), st.integers(1, 1200), st.integers(0, 2**32 - 1), st.integers(0, 50))


def rewards_for(length: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 3.0, length)


def coverage(bags, length: int) -> np.ndarray:
    count = np.zeros(length, dtype=int)
    for bag in bags:
        count[bag.start : bag.end + 1] += 1
    return count


@settings(max_examples=300, deadline=None)
@given(episodes)
def test_bags_inside_episode_and_rewards_add_up(case):
    text, length, seed, episode = case
    rewards = rewards_for(length, seed)
    bags = cut_episode(text, rewards, seed=seed, episode=episode)
    assert bags, "every protocol puts at least the first step in a bag"
    for bag in bags:
        assert 0 <= bag.start <= bag.end <= length - 1
        assert bag.reward == pytest.approx(rewards[bag.start : bag.end + 1].sum(), abs=1e-9)
    weighted = float(np.dot(coverage(bags, length), rewards))
    assert sum(b.reward for b in bags) == pytest.approx(weighted, rel=1e-9, abs=1e-8)


@settings(max_examples=300, deadline=None)
@given(episodes)
def test_bag_lengths_intervals_and_tiling(case):
    text, length, seed, episode = case
    spec = parse_bags(text)
    bags = cut_episode(spec, np.zeros(length), seed=seed, episode=episode)
    ordered = sorted(bags)
    assert ordered == bags, "bags close in the order they start"
    if spec.tiles:
        assert bags[0].start == 0 and bags[-1].end == length - 1
        assert all(b.start == a.end + 1 for a, b in zip(bags, bags[1:]))
        assert (coverage(bags, length) == 1).all()
    if spec.kind == "traj":
        assert [(b.start, b.end) for b in bags] == [(0, length - 1)]
    if spec.kind == "dense":
        assert [(b.start, b.end) for b in bags] == [(t, t) for t in range(length)]
    for bag in bags:
        size = bag.end - bag.start + 1
        if spec.hi is not None:
            assert size <= spec.hi
        if spec.lo is not None and bag.end < length - 1:  # only a bag closed by the episode end is cut
            assert size >= spec.lo
    for a, b in zip(bags, bags[1:]):
        if a.end < length - 1:
            assert spec.gap_lo <= b.start - a.end - 1 <= spec.gap_hi


@settings(max_examples=150, deadline=None)
@given(episodes)
def test_settled_is_monotone_bounded_and_final(case):
    text, length, seed, episode = case
    cutter = BagCutter(parse_bags(text), seed, episode)
    final = cut_episode(text, np.ones(length), seed=seed, episode=episode)
    closed, settled, checked = [], 0, 0
    for t in range(length):
        closed += cutter.step(1.0, last=t == length - 1)
        assert settled <= cutter.settled <= t + 1
        settled = cutter.settled
        # every bag that touches a settled step has already been revealed (bags sorted by start)
        while checked < len(final) and final[checked].start < settled:
            assert final[checked] in closed
            checked += 1
    assert settled == length
    assert closed == final


@pytest.mark.parametrize("text", ["range:5-50", "short", "long", "narrow", "broad", "arbitrary:3-9:-2..4"])
def test_same_seed_same_bags_different_seeds_differ(text):
    rewards = rewards_for(1000, 0)
    assert cut_episode(text, rewards, seed=3, episode=2) == cut_episode(text, rewards, seed=3, episode=2)
    cuts = {tuple(cut_episode(text, rewards, seed=s, episode=0)) for s in range(10)}
    assert len(cuts) > 1
    by_episode = {tuple(cut_episode(text, rewards, seed=0, episode=k)) for k in range(10)}
    assert len(by_episode) > 1


@pytest.mark.parametrize("text", ["narrow", "broad"])
def test_arbitrary_makes_gaps_and_overlaps_within_ranges(text):
    spec = parse_bags(text)
    lo, hi = PAPER[text]
    assert (spec.lo, spec.hi) == (lo, hi)
    intervals = []
    for episode in range(20):
        bags = cut_episode(spec, np.zeros(1000), seed=7, episode=episode)
        for bag in bags:
            if bag.end < 999:
                assert lo <= bag.end - bag.start + 1 <= hi
        intervals += [b.start - a.end - 1 for a, b in zip(bags, bags[1:]) if a.end < 999]
    assert min(intervals) >= spec.gap_lo and max(intervals) <= spec.gap_hi
    assert any(i > 0 for i in intervals), "no gap in 20 episodes"
    assert any(i < 0 for i in intervals), "no overlap in 20 episodes"


@pytest.mark.parametrize(
    "name, fields",
    [
        ("short", ("range", 25, 200, 0, 0)),
        ("long", ("range", 100, 500, 0, 0)),
        ("narrow", ("arbitrary", 25, 200, -10, 10)),
        ("broad", ("arbitrary", 100, 200, -40, 40)),
    ],
)
def test_paper_names_resolve(name, fields):
    spec = parse_bags(name)
    assert (spec.kind, spec.lo, spec.hi, spec.gap_lo, spec.gap_hi) == fields
    assert spec.text == name


@pytest.mark.parametrize(
    "text, problem",
    [
        ("fixed:0", "must be >= 1"),
        ("fixed:-3", "must be >= 1"),
        ("range:0-5", "must be >= 1"),
        ("range:200-25", "greater than HI"),
        ("arbitrary:30-20:0..0", "greater than HI"),
        ("arbitrary:10-20:-30..0", "swallow"),
        ("arbitrary:10-20:-10..0", "swallow"),
        ("arbitrary:10-20:5..-5", "GLO (5) is greater than GHI (-5)"),
        ("fixed:abc", "'abc' is not an integer"),
        ("range:1-x", "'x' is not an integer"),
        ("bagged", "unknown bag spec"),
        ("fixed", "unknown bag spec"),
        ("fixed:", "unknown bag spec"),
        ("range:5", "unknown bag spec"),
        ("dense:3", "unknown bag spec"),
        ("", "unknown bag spec"),
    ],
)
def test_bad_specs_are_refused_naming_the_problem(text, problem):
    with pytest.raises(RlbrError) as err:
        parse_bags(text)
    message = str(err.value)
    assert problem in message
    assert "\n" not in message
