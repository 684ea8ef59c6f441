"""Environments: one `make_env` for Gymnasium ids and `dmc:DOMAIN-TASK`, with bagged rewards."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FlattenObservation, RescaleAction

from rlbr.bags import BagReward, BagSpec, parse_bag_reward, parse_bags
from rlbr.envs.quiet import known_warnings_dropped
from rlbr.envs.wrappers import BaggedReward, Float32Observation
from rlbr.errors import RlbrError

__all__ = ["BaggedReward", "Float32Observation", "make_env"]


def _make_gym(env_id: str, render_mode: str | None) -> gym.Env:
    # render_mode is passed only when asked for: gym.make hands even None to the env's constructor
    kwargs = {} if render_mode is None else {"render_mode": render_mode}
    try:
        with known_warnings_dropped():
            env = gym.make(env_id, **kwargs)
    except gym.error.UnregisteredEnv as e:
        raise RlbrError(
            f"unknown environment {env_id!r} ({e}); give a registered Gymnasium id or dmc:DOMAIN-TASK"
        ) from None
    except (ImportError, gym.error.Error) as e:  # e.g. Hopper-v2 needs mujoco-py, which is gone
        raise RlbrError(f"environment {env_id!r} cannot be built here: {e}") from None
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        env.close()
        raise RlbrError(
            f"environment {env_id!r} has a {space} action space; rlbr needs continuous (Box) actions"
        )
    if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        env.close()
        raise RlbrError(
            f"environment {env_id!r} has actions without finite bounds ({space}); rlbr's agents "
            "act in [-1, 1] rescaled to the Box's bounds: give its action space finite low and high"
        )
    if np.any(space.low != -1.0) or np.any(space.high != 1.0):
        unit = np.ones(space.shape, space.dtype)  # in the space's dtype: no precision warning
        env = RescaleAction(env, -unit, unit)
    if not isinstance(env.observation_space, gym.spaces.Box):
        env = FlattenObservation(env)
    if env.observation_space.dtype != np.float32:
        env = Float32Observation(env)
    return env


def _make_dmc(env_id: str, seed: int, render_mode: str | None) -> gym.Env:
    domain, _, task = env_id.removeprefix("dmc:").partition("-")
    if not domain or not task:
        raise RlbrError(f"bad DMC id {env_id!r}: expected dmc:DOMAIN-TASK, e.g. dmc:cheetah-run")
    from rlbr.envs.dmc import DMCEnv  # dm_control takes a second to import: only when asked for

    return DMCEnv(domain, task, seed=seed, render_mode=render_mode)


def make_env(
    env_id: str, bags: str | BagSpec = "dense", seed: int = 0, render_mode: str | None = None,
    bag_reward: str | BagReward = "sum",
) -> gym.Env:
    """Build an environment whose reward is the bag reward of the given protocol.

    `env_id` is a registered Gymnasium id with a Box action space (its TimeLimit kept) or
    `dmc:DOMAIN-TASK` (split at the first '-', e.g. `dmc:ball_in_cup-catch`; 1000-step episodes).
    Actions are rescaled to [-1, 1] and observations are flat float32 vectors.

    `seed` seeds the bag protocol, the action space and a DMC task's initial states; seed a
    Gymnasium env's initial states with `reset(seed=...)` as usual (which also reseeds the bags).

    For the sparse DMC tasks (ball_in_cup-catch, reacher-hard) a bag carries the sum of the
    task's own sparse per-step reward, so `traj` gives the episode's standard DMC return as its
    one bag reward; evaluation returns are the standard DMC returns as well.

    `bag_reward` is what a bag reports of its step rewards: sum (default), mean, max, min or
    discounted:G (rlbr.bags.BagReward); `info["step_reward"]` stays the true step reward.

    See `BaggedReward` for the reward and the `info` keys of each step.
    """
    spec = parse_bags(bags) if isinstance(bags, str) else bags  # refuse a bad spec before building
    aggregate = parse_bag_reward(bag_reward)
    if env_id.startswith("dmc:"):
        env = _make_dmc(env_id, seed, render_mode)
    else:
        env = _make_gym(env_id, render_mode)
    env = BaggedReward(env, spec, seed, aggregate)
    env.action_space.seed(seed)
    return env
