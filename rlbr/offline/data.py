"""Logged data for offline redistribution: loading, validation, bags, and the replay buffer.

`LoggedData` holds per-step arrays of logged transitions (obs, actions, next_obs, terminated,
truncated, optionally the true step rewards) and the bags over them (start, end inclusive step
indices, reward). Episodes end where terminated or truncated is set; the last step of the arrays
always ends one (a log may stop mid-episode). Bags come either from the data itself (explicit
`bag_start`, `bag_end`, `bag_reward`, overlaps and gaps allowed) or are cut from the step
rewards by a bag protocol (rlbr.bags), episode by episode, as the bagged-reward wrapper cuts them.
What a bag's reward is of its step rewards is `aggregate` (`--bag-reward`: the sum by default, or
mean, max, min, discounted:G): cut bags are labelled with it, explicit ones are read as it.

Everything is checked when the data is made: any problem is one RlbrError line, raised before a
model is fitted or a file written.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
from pathlib import Path

import numpy as np

from rlbr.bags import SUM, BagReward, cut_episode, parse_bag_reward, parse_bags
from rlbr.buffer import BagTable, ReplayBuffer
from rlbr.errors import RlbrError

STEP_ARRAYS = ("obs", "actions", "next_obs", "terminated", "truncated")
BAG_ARRAYS = ("bag_start", "bag_end", "bag_reward")
MINARI = "minari:"


@dataclasses.dataclass(frozen=True)
class LoggedData:
    """Validated logged steps and their bags; build it with `logged_data` or `load`.

    Bags are stored sorted by start (the order the replay buffer's bag table needs); `bag_order`
    maps them back: bag `bag_order[i]` of the input is bag i here."""

    obs: np.ndarray  # (n, obs_dim) float32
    actions: np.ndarray  # (n, act_dim) float32
    next_obs: np.ndarray  # (n, obs_dim) float32
    terminated: np.ndarray  # (n,) bool
    truncated: np.ndarray  # (n,) bool
    rewards: np.ndarray | None  # (n,) float32 true step rewards, when known
    bag_start: np.ndarray  # (m,) int64, sorted
    bag_end: np.ndarray  # (m,) int64, inclusive
    bag_reward: np.ndarray  # (m,) float32
    bag_order: np.ndarray  # (m,) int64: input position of each stored bag
    source: str = ""
    bag_spec: str | None = None  # the protocol that cut the bags; None: explicit bags
    aggregate: BagReward = SUM  # what each bag_reward is of its steps' rewards (--bag-reward)

    @property
    def num_steps(self) -> int:
        return len(self.obs)

    @property
    def episode(self) -> np.ndarray:
        """Episode id of every step, from 0."""
        ends = self.terminated | self.truncated
        return np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64)

    def episodes(self) -> list[np.ndarray]:
        """The step indices of each episode, in order."""
        ends = np.flatnonzero((self.terminated | self.truncated)[:-1])
        return np.split(np.arange(self.num_steps), ends + 1)  # the last step always ends one

    def bags(self) -> BagTable:
        """The bags (stored order) as the buffer's BagTable."""
        return BagTable(np.arange(len(self.bag_start)), self.bag_start, self.bag_end,
                        self.bag_reward)

    def in_input_order(self, per_bag: np.ndarray) -> np.ndarray:
        """A per-bag array of the stored order, in the order the bags were given."""
        out = np.empty_like(per_bag)
        out[self.bag_order] = per_bag
        return out

    def to_buffer(self) -> ReplayBuffer:
        """A replay buffer holding exactly these steps, every step settled, with the bag table.
        Its step_reward column stays 0: no method fitted on it can read the true rewards."""
        n = self.num_steps
        buffer = ReplayBuffer(n, self.obs.shape[1], self.actions.shape[1],
                              bag_capacity=max(len(self.bag_start), 1))
        episode = self.episode
        first = np.searchsorted(episode, episode)
        buffer.add_batch(self.obs, self.actions, self.next_obs, np.zeros(n, np.float32),
                         self.terminated, self.truncated, episode, np.arange(n) - first)
        for start, end, reward in zip(self.bag_start, self.bag_end, self.bag_reward):
            buffer.add_bag(start, end, reward)
        buffer.mark_settled(n)
        return buffer


def _steps(name: str, value, n: int | None) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim == 0:
        raise RlbrError(f"data: {name} is a scalar, expected one entry per step")
    if n is not None and len(array) != n:
        raise RlbrError(f"data: {name} has {len(array)} entries, obs has {n} (length mismatch)")
    return array


def _finite(name: str, array: np.ndarray) -> np.ndarray:
    if not np.issubdtype(array.dtype, np.number) and array.dtype != bool:
        raise RlbrError(f"data: {name} has dtype {array.dtype}, expected numbers")
    bad = ~np.isfinite(array.astype(np.float64))
    if bad.any():
        where = np.argwhere(bad)[0]
        raise RlbrError(f"data: {name} has a non-finite value (NaN or inf) at index "
                        f"{tuple(int(i) for i in where) if len(where) > 1 else int(where[0])}")
    return array


def _flags(name: str, array: np.ndarray) -> np.ndarray:
    _finite(name, array)
    if array.ndim != 1 or not np.isin(array, (0, 1)).all():
        raise RlbrError(f"data: {name} must be one 0/1 flag per step")
    return array.astype(bool)


def _features(name: str, array: np.ndarray) -> np.ndarray:
    _finite(name, array)
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2:
        raise RlbrError(f"data: {name} has shape {array.shape}, expected (steps, features)")
    return array.astype(np.float32)


def logged_data(obs, actions, next_obs, terminated, truncated, rewards=None, *, bags=None,
                seed: int = 0, bag_start=None, bag_end=None, bag_reward=None,
                source: str = "", aggregate: str | BagReward = SUM) -> LoggedData:
    """Validated LoggedData from arrays: explicit bags (bag_start, bag_end inclusive, bag_reward)
    or bags cut from `rewards` by the protocol `bags` (a spec string, seeded by `seed`).
    `aggregate` (a --bag-reward) is what a bag's reward is of its step rewards: cut bags are
    labelled with it, explicit bag_reward values are taken to be it."""
    aggregate = parse_bag_reward(aggregate)
    obs = _features("obs", _steps("obs", obs, None))
    n = len(obs)
    if n == 0:
        raise RlbrError("data: no steps (obs is empty)")
    actions = _features("actions", _steps("actions", actions, n))
    next_obs = _features("next_obs", _steps("next_obs", next_obs, n))
    if next_obs.shape != obs.shape:
        raise RlbrError(f"data: next_obs has shape {next_obs.shape}, obs {obs.shape}")
    terminated = _flags("terminated", _steps("terminated", terminated, n))
    truncated = _flags("truncated", _steps("truncated", truncated, n))
    if rewards is not None:
        rewards = _finite("rewards", _steps("rewards", rewards, n)).astype(np.float32)
        if rewards.ndim != 1:
            raise RlbrError(f"data: rewards has shape {rewards.shape}, expected one per step")
    given = [a is not None for a in (bag_start, bag_end, bag_reward)]
    if any(given) and not all(given):
        missing = [k for k, g in zip(BAG_ARRAYS, given) if not g]
        raise RlbrError(f"data: explicit bags need {', '.join(BAG_ARRAYS)}; missing "
                        f"{', '.join(missing)}")
    data = LoggedData(obs, actions, next_obs, terminated, truncated, rewards,
                      *(np.zeros(0, t) for t in (np.int64, np.int64, np.float32, np.int64)),
                      source=source, aggregate=aggregate)
    if all(given):
        if bags is not None:
            raise RlbrError("data has explicit bags (bag_start, bag_end, bag_reward): "
                            "leave out --bags")
        return _with_bags(data, bag_start, bag_end, bag_reward)
    if rewards is None:
        raise RlbrError("data: needs either rewards (cut into bags by --bags) or explicit bags "
                        f"({', '.join(BAG_ARRAYS)})")
    if bags is None:
        raise RlbrError("data has step rewards but no explicit bags: give --bags SPEC to cut them")
    spec = parse_bags(bags) if isinstance(bags, str) else bags
    starts, ends, sums = [], [], []
    for k, steps in enumerate(data.episodes()):
        for bag in cut_episode(spec, rewards[steps], seed, k, aggregate):
            starts.append(steps[0] + bag.start)
            ends.append(steps[0] + bag.end)
            sums.append(bag.reward)
    data = dataclasses.replace(data, bag_spec=spec.text)
    return _with_bags(data, np.array(starts, np.int64), np.array(ends, np.int64),
                      np.array(sums, np.float32))


def _with_bags(data: LoggedData, start, end, reward) -> LoggedData:
    """`data` with validated bags."""
    start, end = np.asarray(start), np.asarray(end)
    reward = np.asarray(reward)
    if not (start.ndim == end.ndim == reward.ndim == 1):
        raise RlbrError("data: bag_start, bag_end and bag_reward must be 1-D, one entry per bag")
    if not len(start) == len(end) == len(reward):
        raise RlbrError(f"data: bag_start, bag_end, bag_reward have {len(start)}, {len(end)}, "
                        f"{len(reward)} entries (length mismatch)")
    if len(start) == 0:
        raise RlbrError("data: no bags")
    for name, array in (("bag_start", start), ("bag_end", end)):
        if not (np.issubdtype(array.dtype, np.integer)
                or (np.issubdtype(array.dtype, np.floating) and np.isfinite(array).all()
                    and (array == np.round(array)).all())):
            raise RlbrError(f"data: {name} must hold integer step indices")
    start, end = start.astype(np.int64), end.astype(np.int64)
    reward = _finite("bag_reward", reward).astype(np.float32)
    n = data.num_steps
    bad = np.flatnonzero((start < 0) | (end >= n) | (start > end))
    if len(bad):
        b = bad[0]
        raise RlbrError(f"data: bag {b} [{start[b]}, {end[b]}] is not a range of step indices "
                        f"in 0..{n - 1} with start <= end")
    episode = data.episode
    across = np.flatnonzero(episode[start] != episode[end])
    if len(across):
        b = across[0]
        raise RlbrError(f"data: bag {b} [{start[b]}, {end[b]}] crosses an episode end "
                        f"(step {int(np.flatnonzero(episode == episode[start[b]])[-1])})")
    order = np.lexsort((end, start))
    s, e = start[order], end[order]
    nested = np.flatnonzero((np.diff(s) == 0) | (np.diff(e) < 0))
    if len(nested):
        a, b = order[nested[0]], order[nested[0] + 1]
        raise RlbrError(f"data: bags {a} [{start[a]}, {end[a]}] and {b} [{start[b]}, {end[b]}] "
                        "share a start or one lies inside the other; bags may overlap and leave "
                        "gaps, but each must start and end after the one before it")
    return dataclasses.replace(data, bag_start=s, bag_end=e, bag_reward=reward[order],
                               bag_order=order)


def load_npz(path: str | os.PathLike, bags: str | None = None, seed: int = 0,
             aggregate: str | BagReward = SUM) -> LoggedData:
    """LoggedData from an .npz with STEP_ARRAYS and `rewards` and/or BAG_ARRAYS."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = dict(npz)
    except FileNotFoundError:
        raise RlbrError(f"data: no such file {path}") from None
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise RlbrError(f"data: {path} is not a readable .npz ({e})") from None
    missing = [k for k in STEP_ARRAYS if k not in arrays]
    if missing:
        raise RlbrError(f"data: {path} lacks {', '.join(missing)} (needs {', '.join(STEP_ARRAYS)}"
                        f", and rewards or {', '.join(BAG_ARRAYS)})")
    return logged_data(*(arrays[k] for k in STEP_ARRAYS), arrays.get("rewards"), bags=bags,
                       seed=seed, **{k: arrays.get(k) for k in BAG_ARRAYS}, source=str(path),
                       aggregate=aggregate)


def minari_dataset(name: str):
    """The locally stored Minari dataset `name` (never downloaded)."""
    import minari

    try:
        return minari.load_dataset(name, download=False)
    except (FileNotFoundError, ValueError) as e:
        reason = str(e).split(" Use download=True")[0]  # rlbr never downloads: no such advice
        raise RlbrError(f"data: no local Minari dataset {name!r} ({reason}); rlbr reads local "
                        f"datasets only: `minari download {name}` fetches a remote one") from None


def load_minari(name: str, bags: str | None, seed: int = 0,
                aggregate: str | BagReward = SUM) -> LoggedData:
    """LoggedData from a local Minari dataset with flat Box observations and actions; its
    rewards are the true step rewards, cut into bags by `bags`."""
    dataset = minari_dataset(name)
    parts = {k: [] for k in (*STEP_ARRAYS, "rewards")}
    for episode in dataset.iterate_episodes():
        observations = episode.observations
        if not isinstance(observations, np.ndarray) or not isinstance(episode.actions, np.ndarray):
            raise RlbrError(f"data: Minari dataset {name!r} has structured observations or "
                            "actions; only flat arrays are supported")
        n = len(episode.actions)
        if n == 0:
            continue
        parts["obs"].append(observations[:n])
        parts["next_obs"].append(observations[1 : n + 1])
        parts["actions"].append(episode.actions)
        parts["rewards"].append(episode.rewards)
        parts["terminated"].append(episode.terminations)
        truncated = np.array(episode.truncations, bool)
        truncated[-1] |= not episode.terminations[-1]  # a Minari episode always ends here
        parts["truncated"].append(truncated)
    if not parts["obs"]:
        raise RlbrError(f"data: Minari dataset {name!r} has no steps")
    arrays = {k: np.concatenate([np.reshape(p, (len(p), -1)) if k in ("obs", "next_obs",
                                                                       "actions") else p
                                 for p in v]) for k, v in parts.items()}
    return logged_data(*(arrays[k] for k in STEP_ARRAYS), arrays["rewards"], bags=bags,
                       seed=seed, source=MINARI + name, aggregate=aggregate)


def load(data: str | os.PathLike, bags: str | None = None, seed: int = 0,
         aggregate: str | BagReward = SUM) -> LoggedData:
    """DATA as the command line names it: a path to an .npz, or `minari:NAME`; `aggregate` is
    its bags' --bag-reward."""
    text = str(data)
    if text.startswith(MINARI):
        return load_minari(text[len(MINARI):], bags, seed, aggregate)
    return load_npz(Path(text), bags, seed, aggregate)
