"""A run loaded for use: its trained policy, its reward model and its config (`rlbr.load_run`,
`rlbr eval`).

The policy is the agent of the run's latest checkpoint (the final one of a finished run), rebuilt
from the run's spec.json as the training loop builds it and restored from the checkpoint's state
file; the replay buffer is not read. Its actions are those of the run's environment as
`rlbr.make_env` builds it (rescaled to [-1, 1]), from the deterministic policy the run's
evaluations use, so `evaluate()` on a finished run's defaults gives the returns of its last
eval.csv row.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rlbr.envs import make_env
from rlbr.errors import RlbrError
from rlbr.methods import Method
from rlbr.train import checkpoint
from rlbr.train.config import TrainConfig, build_method, from_saved
from rlbr.train.loop import evaluate, evaluation_envs, restore_models


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    directory: Path
    config: TrainConfig
    """The run's config, as its spec.json records it."""
    env_step: int
    """The environment step of the checkpoint the policy comes from."""
    finished: bool
    """Whether the run finished its budget (summary.json); else the policy is its latest
    checkpoint's, of a run interrupted or still training."""
    method: Method
    """The run's method with its trained state (a learned reward model among it)."""
    agent: Any
    """The agent pytree (SAC's, or the method's own agent: HC's, LIRPG's PPO)."""

    def act(self, obs) -> np.ndarray:
        """The deterministic action for one observation, or for each row of a batch."""
        obs = np.asarray(obs, np.float32)
        batch = obs[None] if obs.ndim == 1 else obs
        actions = self.method.act_deterministic(self.agent, batch)
        return actions[0] if obs.ndim == 1 else actions

    def make_env(self, bags: str | None = None, seed: int | None = None,
                 render_mode: str | None = None):
        """The run's environment (`rlbr.make_env`) with the run's bags and bag reward unless
        `bags` is given, and the run's seed unless `seed` is."""
        c = self.config
        return make_env(c.env, bags=c.bags if bags is None else bags,
                        seed=c.seed if seed is None else seed, render_mode=render_mode,
                        bag_reward=c.bag_reward)

    def evaluate(self, episodes: int | None = None, seed: int | None = None,
                 video: str | Path | None = None) -> np.ndarray:
        """True returns of `episodes` deterministic episodes (default: the run's eval_episodes)
        from the start states of the run's evaluations under `seed` (default: the run's seed).
        With `video`, each episode is recorded to that folder (Gymnasium's RecordVideo, which
        needs moviepy: `pip install "rlbr[video]"`)."""
        c = self.config
        seed = c.seed if seed is None else seed
        envs = evaluation_envs(c.env, seed, c.eval_episodes if episodes is None else episodes,
                               render_mode=None if video is None else "rgb_array")
        if video is not None:
            envs = recorded(envs, Path(video))
        try:
            return evaluate(self.method, self.agent, envs, seed)
        finally:
            for env in envs:
                env.close()  # RecordVideo writes its file on close


def recorded(envs: list, folder: Path) -> list:
    """Each evaluation env wrapped to record its one episode, as eval<i>-episode-0.mp4 in
    `folder`."""
    check_video(folder)
    import os
    import warnings

    import gymnasium
    from gymnasium.wrappers import RecordVideo

    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame's tasks draw off-screen: no window
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:  # a task that draws with a package not installed fails here, before any episode runs
        envs[0].reset()
        envs[0].render()
    except gymnasium.error.DependencyNotInstalled as e:
        raise RlbrError(f"--video: the task cannot draw its frames ({e})") from None

    with warnings.catch_warnings():  # each wrapper after the first finds the folder it shares
        warnings.filterwarnings("ignore", message=".*Overwriting existing videos")
        return [RecordVideo(env, str(folder), episode_trigger=lambda _: True,
                            name_prefix=f"eval{i}") for i, env in enumerate(envs)]


def check_video(folder: Path) -> None:
    """Refuse a video folder that would mix with other files, or a missing moviepy, before any
    episode runs."""
    try:
        import moviepy  # noqa: F401  (RecordVideo writes through it)
    except ImportError:
        raise RlbrError("--video needs moviepy: pip install 'rlbr[video]'") from None
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise RlbrError(f"--video {folder}: exists and is not an empty folder")


def load_run(directory: str | Path) -> TrainedRun:
    """The run in `directory` (a run directory of `rlbr train` or a sweep), with the policy and
    reward model of its latest checkpoint. Raises RlbrError for a folder that holds no run or
    no checkpoint (a run killed before its first one, or results committed without it)."""
    directory = Path(directory)
    spec_file = directory / "spec.json"
    if not spec_file.exists():
        below = sorted(p.parent for p in directory.glob("**/spec.json"))  # [] if no folder
        hint = ""
        if below:
            hint = f"; runs below it: {below[0]}"
            hint += f" and {len(below) - 1} more" if len(below) > 1 else ""
        raise RlbrError(f"{directory} is not a run directory (it has no spec.json){hint}")
    try:
        config = from_saved(json.loads(spec_file.read_text())["config"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RlbrError(f"{spec_file} is unreadable as a run's config ({e})") from None
    if not checkpoint.exists(directory):
        raise RlbrError(f"{directory} holds no checkpoint to load the policy from (a run killed "
                        "before its first one, or results kept without it)")
    try:
        meta, state = checkpoint.load_state(directory)
    except RlbrError:  # a run still training replaced its checkpoint as it was read: read it again
        meta, state = checkpoint.load_state(directory)
    env = make_env(config.env, bags=config.bags, seed=config.seed)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    env.close()
    method = build_method(config, obs_dim, act_dim)
    template = method.create_agent(jax.random.PRNGKey(config.seed))
    agent = restore_models(template, method, state, f"checkpoint {directory / 'checkpoint'}")
    summary_file = directory / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    return TrainedRun(directory=directory, config=config, env_step=int(meta["step"]),
                      finished=summary.get("status") == "finished", method=method, agent=agent)

