"""The interface every reward-redistribution method implements.

The training loop only talks to a `Method`: it hands over newly closed bags and newly settled
steps (`label`), lets the method train its reward model (`update`), and asks it to build, train
and run the agent. The default agent is SAC on the buffer's `reward` column; methods that change
the agent (HC, LIRPG, Shaping, RND) override the agent hooks instead of touching the loop.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import numpy as np

from rlbr.agents import sac
from rlbr.bags import SUM, BagReward, BagSpec, parse_bags
from rlbr.buffer import BagTable, DeviceMirror, ReplayBuffer


@dataclasses.dataclass(frozen=True)
class RunFacts:
    """The facts of the run that a method reads besides its own config section: everything else
    of the run's config (its env, budget, schedule, logging) stays with the training loop."""

    seed: int = 0
    """Seeds the method's model and its random draws."""
    bags: BagSpec = parse_bags("traj")
    """The parsed bag protocol (the longest bag sets some models' shapes)."""
    bag_reward: BagReward = SUM
    """The parsed --bag-reward: what R(B) reports of the bag's step rewards."""
    sac: sac.SACConfig = sac.SACConfig()
    """The agent's config, for methods that build SAC or a variant of it."""
    reward_norm: str = "none"
    """--reward-norm (see Method.reward_affine)."""
    update_every: int = 50
    """Environment steps between update bursts."""
    updates_per_step: float = 1.0
    """SAC gradient steps per environment step (a burst is update_every x this)."""
    buffer_size: int = 1_000_000
    """The replay buffer's capacity in steps."""


class RunningRange:
    """Running extrema of a stream of values and the min-max map they define,
    (x - low) / (high - low): IRCR's normaliser of R(B), and --reward-norm bag-rate's of R(B)/|B|."""

    def __init__(self):
        self.low, self.high = np.inf, -np.inf

    def observe(self, values: np.ndarray) -> None:
        if len(values):
            self.low = min(self.low, float(values.min()))
            self.high = max(self.high, float(values.max()))

    def affine(self) -> tuple[float, float]:
        """(scale, shift) of the map; the identity until a value arrives."""
        if not np.isfinite(self.low):
            return 1.0, 0.0
        scale = 1.0 / max(self.high - self.low, 1e-8)
        return scale, -self.low * scale

    def state_dict(self) -> dict:
        return {"r_min": self.low, "r_max": self.high}

    def load_state_dict(self, state: dict) -> None:
        self.low, self.high = float(state["r_min"]), float(state["r_max"])


class Method:
    """A reward-redistribution method, built as `cls(settings, run, obs_dim, act_dim)`:
    `settings` is its own config section (the TrainConfig field named `section`), else its
    `Settings` as --method-settings sets them, else None; `run` is the RunFacts it reads."""

    name: ClassVar[str]
    section: ClassVar[str | None] = None
    """The TrainConfig field that holds this method's settings (e.g. "rbt"), or None."""
    Settings: ClassVar[type | None] = None
    """For a method of your own, which has no TrainConfig field: the (frozen) dataclass of its
    settings, built from its defaults and `rlbr train --method-settings FIELD=VALUE ...`."""
    metric_names: ClassVar[tuple[str, ...]] = sac.METRIC_NAMES
    """Columns of train.csv: the agent's metrics, then the reward model's."""
    random_warmup: ClassVar[bool] = True
    """Whether the loop acts uniformly at random for its first `start_steps` steps and updates
    only after them (off-policy learners); an on-policy learner (LIRPG) acts on-policy from step 0."""
    normalisable: ClassVar[bool] = True
    """Whether --reward-norm applies: the agent is SAC on the method's per-step labels."""
    bag_rewards: ClassVar[tuple[str, ...]] = ("sum", "mean", "discounted", "max", "min")
    """The --bag-reward aggregates the method reads (BagReward.kind); others are refused at start.
    Methods that assume no decomposition take them all (their objective is the sum of labels)."""
    redistributes: ClassVar[bool] = False
    """Whether the method turns bags into a per-step reward from logged steps alone, with no
    agent and no environment: what rlbr.offline (`rlbr redistribute`) fits. Such a method's r̂
    is `predict` where it learns one, else the label it writes."""

    def __init__(self, settings: Any, run: RunFacts, obs_dim: int, act_dim: int):
        self.settings, self.run = settings, run
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.bag_reward = run.bag_reward
        """The parsed --bag-reward (rlbr.bags.BagReward)."""
        self.bag_rates = RunningRange()
        """Extrema of the uniform share (R(B)/|B| for sums, BagReward.constant otherwise) over
        every bag received: the map of --reward-norm bag-rate."""

    # --- rewards -------------------------------------------------------------------------
    def attach(self, buffer: ReplayBuffer) -> None:
        """The loop's replay buffer, handed over when the loop creates or restores it: for
        methods whose acting reads the stored episode (HC's position in the interval)."""

    def receive(self, buffer: ReplayBuffer, bags: BagTable, lo: int, hi: int) -> None:
        """The loop's entry for the bags that just closed and the steps that just settled: label
        them, and track the bag rates that --reward-norm bag-rate maps by."""
        self.label(buffer, bags, lo, hi)
        self.bag_rates.observe(self.uniform_share(bags))

    def uniform_share(self, bags: BagTable) -> np.ndarray:
        """Each bag's constant per-step reward c with agg(c, ..., c) = R(B): R(B)/|B| for sums."""
        if self.bag_reward.kind == "sum":
            return bags.rate
        return self.bag_reward.constant(bags.reward, bags.length)

    def label(self, buffer: ReplayBuffer, bags: BagTable, lo: int, hi: int) -> None:
        """Write rewards for the bags that just closed and the steps that just settled
        (absolute [lo, hi))."""

    def update(self, buffer: ReplayBuffer, key: jax.Array, env_step: int) -> dict[str, float]:
        """Train the reward model on the buffer's bags and refresh labels; returns metrics."""
        return {}

    def predict(self, buffer: ReplayBuffer, lo: int, hi: int) -> np.ndarray | None:
        """The learned r̂ of the live settled absolute steps [lo, hi), for diagnostics and the
        case-study plot; None for methods that learn no per-step reward."""
        return None

    def fit_bags(self, buffer: ReplayBuffer, rng: np.random.Generator,
                 steps: int) -> dict[str, float]:
        """Offline (rlbr.offline): `steps` gradient steps of the reward model on the buffer's
        settled bags, nothing else; returns mean metrics. Methods that only label have none."""
        return {}

    def prepare(self, buffer: ReplayBuffer) -> None:
        """rlbr.offline sets the method on logged steps, before labelling, fitting or predicting
        on them: a method whose shapes follow the bags (rbt's window) sizes them to these bags
        here, which matters for a model trained online on other bags (rlbr.offline.from_run)."""

    def predict_std(self, buffer: ReplayBuffer, lo: int, hi: int) -> np.ndarray | None:
        """The standard deviation of r̂ on the live settled absolute steps [lo, hi), for methods
        whose model has one (it becomes `reward_std` of rlbr redistribute); None otherwise."""
        return None

    def reward_affine(self) -> tuple[float, float]:
        """(scale, shift) applied to the per-step label when SAC samples it. With --reward-norm
        bag-rate it is (r - m) / (M - m), m and M the extrema of R(B)/|B|: ircr's min-max map,
        brought to the per-step scale so that any redistribution can be seen through it."""
        if self.run.reward_norm == "bag-rate":
            return self.bag_rates.affine()
        return 1.0, 0.0

    # --- agent ---------------------------------------------------------------------------
    def create_agent(self, key: jax.Array):
        return sac.SAC.create(key, self.obs_dim, self.act_dim, self.run.sac)

    def update_agent(self, agent, mirror: DeviceMirror, buffer: ReplayBuffer, num_updates: int):
        scale, shift = self.reward_affine()
        return sac.update(agent, mirror.arrays, mirror.oldest, mirror.settled, mirror.capacity,
                          num_updates, reward_scale=scale, reward_shift=shift)

    def act(self, agent, obs: np.ndarray, key: jax.Array) -> tuple[np.ndarray, jax.Array]:
        """An exploration action and the next key."""
        action, key = sac.act(agent, obs, key)
        return np.asarray(action), key

    def act_deterministic(self, agent, obs: np.ndarray) -> np.ndarray:
        return np.asarray(sac.act_deterministic(agent, obs))

    # --- checkpointing -------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the method needs to continue exactly (reward model, optimiser, counters)."""
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
