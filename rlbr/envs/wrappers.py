"""Wrappers: bagged rewards on top of any environment, and a cheap float32 observation cast."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from rlbr.bags import SUM, BagCutter, BagReward, BagSpec, parse_bag_reward, parse_bags
from rlbr.errors import RlbrError


class Float32Observation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Casts Box observations to float32 (the dtype every learner uses), one `astype` per step."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(
            space.low.astype(np.float32), space.high.astype(np.float32), space.shape, np.float32
        )

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs.astype(np.float32), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs.astype(np.float32), reward, terminated, truncated, info


class BaggedReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Hides the step reward and reveals bag rewards instead.

    The returned reward is the summed reward of the bags that close at this step (0.0 if none);
    each bag's reward is the `bag_reward` aggregate of its step rewards (default their sum).
    `info` gains `bags` (the Bag tuples closed at this step, in-episode step indices),
    `step_reward` (the hidden step reward, for diagnostics and the oracle only), `settled` (how
    many leading steps of the episode have final bag labels) and `episode_step`.

    Episode k of a bag seed s is cut by `BagCutter(spec, s, k)`. `reset(seed=s)` makes s the bag
    seed and restarts k at 0, so a seeded reset replays the same bags; a plain `reset()` moves on
    to the next episode.
    """

    def __init__(self, env: gym.Env, bags: str | BagSpec, seed: int = 0,
                 bag_reward: str | BagReward = SUM):
        self.bags = parse_bags(bags) if isinstance(bags, str) else bags
        self.bag_reward = parse_bag_reward(bag_reward)
        gym.utils.RecordConstructorArgs.__init__(self, bags=self.bags.text, seed=seed,
                                                 bag_reward=self.bag_reward.text)
        super().__init__(env)
        self.bag_seed = seed
        self.episode = -1
        self._cutter: BagCutter | None = None
        self._env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None:
            self.episode += 1
        else:
            self.bag_seed, self.episode = seed, 0
        self._cutter = BagCutter(self.bags, self.bag_seed, self.episode, self.bag_reward)
        obs, info = self.env.reset(seed=seed, options=options)
        self._check_obs(obs, "reset")
        return obs, info

    def _check_obs(self, obs, when: str) -> None:
        """A NaN or infinite observation would reach the networks and poison every later update
        without a word: refuse it where the environment produced it."""
        if not np.isfinite(obs).all():
            raise RlbrError(f"environment {self._env_id} returned a non-finite observation {when}")

    def step(self, action):
        obs, step_reward, terminated, truncated, info = self.env.step(action)
        cutter = self._cutter
        t = cutter.t
        step_reward = float(step_reward)
        if not math.isfinite(step_reward):
            raise RlbrError(
                f"environment {self._env_id} returned a non-finite reward {step_reward} at episode step {t}"
            )
        self._check_obs(obs, f"at episode step {t}")
        closed = cutter.step(step_reward, terminated or truncated)
        reward = 0.0
        for bag in closed:
            reward += bag.reward
        info["bags"] = closed
        info["step_reward"] = step_reward
        info["settled"] = cutter.settled
        info["episode_step"] = t
        return obs, reward, terminated, truncated, info
