"""`rlbr bench`: where a training run's time goes, measured in one process and one run.

It times the raw env step, the bagged env step, a burst of SAC updates and the whole loop per
1000 env steps for one method, then prints absolute figures and the ratios that matter: the
wrapper's overhead, and the loop's cost over its two unavoidable parts (env steps + SAC updates).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

from rlbr.train.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    env: str = "Hopper-v5"
    bags: str = "fixed:100"
    method: str = "uniform"
    steps: int = 1000
    """Env steps per timed block (the loop is timed per this many steps)."""
    warmup: int = 2000
    """Random steps stored before the loop is timed (so updates have data)."""
    repeats: int = 3
    """Timed blocks; the best (least disturbed) is reported."""
    checkpoint: bool = True
    """Also time one checkpoint write against the default checkpoint interval."""


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _stepper(env: gym.Env, actions: np.ndarray):
    def run():
        env.reset(seed=0)
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
    return run


def run_bench(bc: BenchConfig) -> dict[str, float]:
    from rlbr.envs import make_env
    from rlbr.train.loop import Trainer

    raw = gym.make(bc.env) if not bc.env.startswith("dmc:") else make_env(bc.env, "dense")
    wrapped = make_env(bc.env, bags=bc.bags, seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (bc.steps, *wrapped.action_space.shape))
    actions = actions.astype(np.float32)
    raw_actions = actions
    if isinstance(raw.action_space, gym.spaces.Box) and not bc.env.startswith("dmc:"):
        low, high = raw.action_space.low, raw.action_space.high
        raw_actions = (low + (actions + 1) * 0.5 * (high - low)).astype(raw.action_space.dtype)
    t_raw = t_wrapped = np.inf
    for _ in range(bc.repeats):  # interleaved so that machine noise hits both alike
        t_raw = min(t_raw, _best(_stepper(raw, raw_actions), 1))
        t_wrapped = min(t_wrapped, _best(_stepper(wrapped, actions), 1))

    config = TrainConfig(env=bc.env, bags=bc.bags, method=bc.method, steps=10**9,
                         start_steps=bc.warmup, no_progress=True, eval_every=10**9,
                         log_every=10**9, checkpoint_every=10**9, buffer_size=10**6)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(config, Path(tmp))
        trainer.obs, _ = trainer.env.reset(seed=0)
        for _ in range(bc.warmup):
            trainer._env_step()
            trainer._on_step_done(None)
        trainer._label()
        trainer.mirror.sync(trainer.buffer)
        n_updates = bc.steps * config.updates_per_step

        def burst():
            agent, metrics = trainer.method.update_agent(trainer.agent, trainer.mirror,
                                                         trainer.buffer, int(n_updates))
            jax.block_until_ready(metrics)

        burst()  # compile
        t_updates = _best(burst, bc.repeats)

        def loop_block():
            for _ in range(bc.steps):
                trainer._env_step()
                trainer._on_step_done(None)
            jax.block_until_ready(trainer.agent)

        loop_block()  # compile the per-step act and the burst shape
        t_loop = _best(loop_block, bc.repeats)
        t_ckpt = np.nan
        if bc.checkpoint:
            trainer.session_start = time.perf_counter()
            trainer.save_checkpoint()  # the first write includes every full buffer block
            for _ in range(bc.steps):
                trainer._env_step()
                trainer._on_step_done(None)
            t_ckpt = _best(trainer.save_checkpoint, 1)

    per_k = 1000 / bc.steps
    result = {
        "raw_env_ms_per_1k": 1e3 * t_raw * per_k,
        "wrapped_env_ms_per_1k": 1e3 * t_wrapped * per_k,
        "sac_updates_ms_per_1k": 1e3 * t_updates * per_k,
        "loop_ms_per_1k": 1e3 * t_loop * per_k,
        "wrapped_over_raw_speed": t_raw / t_wrapped,
        "loop_over_env_plus_updates": t_loop / (t_wrapped + t_updates),
        "checkpoint_s": t_ckpt,
        "checkpoint_share_at_default_interval": t_ckpt / (t_loop * TrainConfig().checkpoint_every / bc.steps),
    }
    print(f"rlbr bench: {bc.env} bags={bc.bags} method={bc.method} device={jax.devices()[0]} "
          f"(best of {bc.repeats} blocks of {bc.steps} steps)")
    print(f"  raw env step          {result['raw_env_ms_per_1k']:9.1f} ms / 1k steps")
    print(f"  bagged env step       {result['wrapped_env_ms_per_1k']:9.1f} ms / 1k steps   "
          f"speed {100 * result['wrapped_over_raw_speed']:.1f}% of raw")
    print(f"  SAC updates           {result['sac_updates_ms_per_1k']:9.1f} ms / 1k updates "
          f"(batch {config.sac.batch_size}, {config.sac.hidden_dims})")
    print(f"  whole loop ({bc.method:8s}) {result['loop_ms_per_1k']:9.1f} ms / 1k steps   "
          f"{result['loop_over_env_plus_updates']:.3f}x (env steps + updates)")
    if bc.checkpoint:
        print(f"  checkpoint write      {result['checkpoint_s'] * 1e3:9.1f} ms           "
              f"{100 * result['checkpoint_share_at_default_interval']:.2f}% of run time every "
              f"{TrainConfig().checkpoint_every} steps")
    return result
