"""DeepMind Control Suite tasks as Gymnasium environments.

Observations are the task's observation dict flattened in spec order into one float32 vector,
actions live in [-1, 1] and every episode lasts 1000 steps unless the task itself terminates.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

from rlbr.envs.quiet import known_warnings_dropped
from rlbr.errors import RlbrError

with warnings.catch_warnings():
    # Without MUJOCO_GL, dm_control probes GLFW first, which warns that DISPLAY is missing on a
    # headless machine before dm_control falls back to EGL or OSMesa; only that warning is hidden.
    warnings.filterwarnings("ignore", message=r".*The DISPLAY environment variable is missing")
    from dm_control import suite

EPISODE_STEPS = 1000


def check_task(domain: str, task: str) -> None:
    """Refuse an unknown domain or task, listing what exists."""
    if (domain, task) in suite.ALL_TASKS:
        return
    domains = sorted({d for d, _ in suite.ALL_TASKS})
    if domain not in domains:
        raise RlbrError(f"unknown DMC domain {domain!r}; domains: {', '.join(domains)}")
    tasks = sorted(t for d, t in suite.ALL_TASKS if d == domain)
    raise RlbrError(f"unknown DMC task {task!r} for domain {domain!r}; tasks: {', '.join(tasks)}")


class DMCEnv(gym.Env):
    """One dm_control suite task behind the Gymnasium API.

    dm_control's own time limit is switched off and steps are counted here instead, so that a
    time-limit end is reported as `truncated` and a task's own end (a `last()` step with discount
    0) as `terminated`, never both. `reset(seed=s)` reseeds the task's RandomState, which draws
    the initial state, so seeded resets are reproducible.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}
    render_size = (480, 480)

    def __init__(self, domain: str, task: str, seed: int | None = None, render_mode: str | None = None):
        check_task(domain, task)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise RlbrError(f"DMC tasks render only as 'rgb_array', got render_mode={render_mode!r}")
        with known_warnings_dropped():
            self._env = suite.load(domain, task,
                                   task_kwargs={"random": seed, "time_limit": float("inf")})
        self._random = self._env.task.random
        size = sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        bounds = self._env.action_spec()
        self.action_space = gym.spaces.Box(-1.0, 1.0, bounds.shape, np.float32)
        self._action_low = bounds.minimum
        self._action_half_range = (bounds.maximum - bounds.minimum) / 2.0
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self._env.control_timestep())}
        # The limit is enforced here (see above), so the spec carries no TimeLimit; the env
        # checker and order enforcer are left off so that `spec.make()` rebuilds this very stack.
        self.spec = EnvSpec(
            id=f"dmc:{domain}-{task}",
            entry_point="rlbr.envs.dmc:DMCEnv",
            kwargs={"domain": domain, "task": task, "seed": seed},
            order_enforce=False,
            disable_env_checker=True,
        )
        self._t = 0

    @staticmethod
    def _flatten(observation) -> np.ndarray:
        return np.concatenate([np.ravel(v) for v in observation.values()], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._random.seed(seed)
        self._t = 0
        return self._flatten(self._env.reset().observation), {}

    def step(self, action):
        action = np.clip(action, -1.0, 1.0)
        time_step = self._env.step(self._action_low + (action + 1.0) * self._action_half_range)
        self._t += 1
        terminated = bool(time_step.last() and time_step.discount == 0.0)
        truncated = not terminated and (time_step.last() or self._t >= EPISODE_STEPS)
        return self._flatten(time_step.observation), float(time_step.reward), terminated, truncated, {}

    def render(self):
        if self.render_mode == "rgb_array":
            height, width = self.render_size
            return self._env.physics.render(height=height, width=width, camera_id=0)
        return None

    def close(self):
        self._env.close()
