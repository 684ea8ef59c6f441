"""Environments that fail on purpose, registered on import: "faulty_envs:RlbrNan-v0" (a NaN
reward at step 30) and "faulty_envs:RlbrCrash-v0" (an exception at step 30). gym.make imports
this module first, so run subprocesses find them when tests/ is on PYTHONPATH."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class FaultyEnv(gym.Env):
    """Pendulum-shaped; at step 30 its reward turns NaN (`nan`) or its step raises (`crash`)."""

    observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def __init__(self, fault: str):
        self.fault = fault

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.t == 30 and self.fault == "crash":
            raise RuntimeError("boom at step 30")
        reward = np.nan if self.t == 30 else 1.0
        return np.zeros(3, np.float32), reward, False, self.t >= 50, {}


for _fault in ("nan", "crash"):
    if f"Rlbr{_fault.title()}-v0" not in gym.registry:
        gym.register(f"Rlbr{_fault.title()}-v0", entry_point=FaultyEnv, kwargs={"fault": _fault})
