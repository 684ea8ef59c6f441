"""A Gymnasium environment of your own, trained by `rlbr train` (run from this folder):

    rlbr train --env line_env:Line-v0 --bags fixed:10

Gymnasium imports the module named before ':' (rlbr puts the current folder on the import path
as `python -m` would), and the module registers the id after it. rlbr needs a Box action space;
it rescales actions to [-1, 1] and flattens observations to float32 itself.
"""

import gymnasium as gym
import numpy as np


class Line(gym.Env):
    """A point on a line that should stay at 0: the action moves it, the reward is -|x|."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)  # seeds self.np_random: a seeded reset is reproducible
        self.x = self.np_random.uniform(-1.0, 1.0)
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x = float(np.clip(self.x + 0.1 * float(action[0]), -2.0, 2.0))
        return np.array([self.x], np.float32), -abs(self.x), False, False, {}


gym.register("Line-v0", entry_point=Line, max_episode_steps=50)
