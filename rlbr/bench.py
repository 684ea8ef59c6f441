"""`rlbr bench`: where a training run's time goes, measured in one process and one run.

It times the raw env step, the bagged env step, a burst of SAC updates and the whole loop per
1000 env steps for one method, then prints absolute figures and the ratios that matter: the
wrapper's overhead, the loop's cost over its two unavoidable parts (env steps + SAC updates), and
the loop's cost over a baseline method's loop (`uniform`), timed in the same run.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

from rlbr.agents.sac import SACConfig
from rlbr.train.config import TrainConfig, with_assignment
from rlbr.train.rundir import device


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    env: str = "Hopper-v5"
    bags: str = "fixed:100"
    method: str = "uniform"
    baseline: str | None = "uniform"
    """Also time this method's whole loop, interleaved with `method`'s, and report the ratio
    (None, or the method itself: no comparison)."""
    steps: int = 1000
    """Env steps per timed block (the loop is timed per this many steps)."""
    warmup: int = 2000
    """Random steps stored before the loop is timed (so updates have data)."""
    repeats: int = 3
    """Timed blocks; the best (least disturbed) is reported, and for the loops also the mean,
    which holds work done only every k rounds (such as rbt's readout solves) once repeats >= k."""
    what: tuple[str, ...] = ("env", "loop")
    """env: raw vs bagged env steps; loop: SAC update bursts, the whole loop and a checkpoint."""
    overrides: tuple[str, ...] = ()
    """TrainConfig fields of both timed loops as FIELD=VALUE, VALUE in YAML as in a sweep's
    overrides, e.g. hc.history=gru rbt.width=128."""


def train_config(bc: BenchConfig, method: str) -> TrainConfig:
    """The timed run's config: a long run of `method`, with no eval, log or checkpoint inside
    the blocks, and `bc.overrides` applied."""
    config = TrainConfig(env=bc.env, bags=bc.bags, method=method, steps=10**9,
                         start_steps=bc.warmup, no_progress=True, eval_every=10**9,
                         log_every=10**9, checkpoint_every=10**9, checkpoint_minutes=1e9)
    for item in bc.overrides:
        config = with_assignment(config, item)
    return config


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


def time_env(bc: BenchConfig) -> dict[str, float]:
    """Raw vs bagged env steps on the same actions, interleaved so that machine noise hits both."""
    from rlbr.envs import make_env

    wrapped = make_env(bc.env, bags=bc.bags, seed=0)
    raw = make_env(bc.env, "dense").unwrapped if bc.env.startswith("dmc:") else gym.make(bc.env)
    actions = np.random.default_rng(0).uniform(-1, 1, (bc.steps, *wrapped.action_space.shape))
    low, high = raw.action_space.low, raw.action_space.high  # raw takes its own action bounds
    raw_actions = (low + (actions + 1) * 0.5 * (high - low)).astype(raw.action_space.dtype)
    t_raw = t_wrapped = np.inf
    for _ in range(bc.repeats):
        t_raw = min(t_raw, _best(_stepper(raw, raw_actions), 1))
        t_wrapped = min(t_wrapped, _best(_stepper(wrapped, actions.astype(np.float32)), 1))
    return {"raw_env_s": t_raw, "wrapped_env_s": t_wrapped}


def _loop_block(bc: BenchConfig, method: str, directory: Path):
    """A trainer of `method` past its random warm-up, and a function that runs `bc.steps` steps
    of its loop, compiled once."""
    from rlbr.train.loop import Trainer

    directory.mkdir()
    trainer = Trainer(train_config(bc, method), directory)
    trainer.obs, _ = trainer.env.reset(seed=0)
    trainer.session_start = time.perf_counter()

    def loop_block():
        for _ in range(bc.steps):
            trainer._env_step()
            trainer._on_step_done(None)
        jax.block_until_ready(trainer.agent)

    for _ in range(bc.warmup // bc.steps + 1):  # the last block compiles the loop's shapes
        loop_block()
    return trainer, loop_block


def time_loop(bc: BenchConfig) -> dict[str, float]:
    """A burst of SAC updates, the whole loop and one incremental checkpoint, on one trainer;
    the baseline's whole loop on another, interleaved with it."""
    compare = bc.baseline is not None and bc.baseline != bc.method
    with tempfile.TemporaryDirectory() as tmp:
        trainer, loop_block = _loop_block(bc, bc.method, Path(tmp) / "method")
        if compare:
            baseline_block = _loop_block(bc, bc.baseline, Path(tmp) / "baseline")[1]
        n_updates = int(bc.steps * trainer.config.updates_per_step)

        def burst():
            _, metrics = trainer.method.update_agent(trainer.agent, trainer.mirror, trainer.buffer,
                                                     n_updates)
            jax.block_until_ready(metrics)

        burst()  # compile
        t_updates, t_loop, t_baseline = np.inf, [], []
        for _ in range(bc.repeats):  # interleaved, as for the env
            t_updates = min(t_updates, _best(burst, 1))
            t_loop.append(_best(loop_block, 1))
            if compare:
                t_baseline.append(_best(baseline_block, 1))
        trainer.save_checkpoint()  # the first write holds every full buffer block
        loop_block()
        t_ckpt = _best(trainer.save_checkpoint, 1)
    result = {"sac_updates_s": t_updates, "loop_s": min(t_loop), "loop_mean_s": np.mean(t_loop),
              "checkpoint_s": t_ckpt, "checkpoint_every": TrainConfig().checkpoint_steps}
    if compare:
        result |= {"baseline_loop_s": min(t_baseline), "baseline_loop_mean_s": np.mean(t_baseline),
                   "loop_over_baseline": min(t_loop) / min(t_baseline),
                   "mean_loop_over_baseline": np.mean(t_loop) / np.mean(t_baseline)}
    return result


def run_bench(bc: BenchConfig) -> dict[str, float]:
    unknown = set(bc.what) - {"env", "loop"}
    if unknown:
        from rlbr.errors import RlbrError

        raise RlbrError(f"rlbr bench: unknown --what {sorted(unknown)} (choose from env, loop)")
    train_config(bc, bc.method)  # refuses bad overrides before anything is timed
    result = {}
    if "env" in bc.what:
        result |= time_env(bc)
    if "loop" in bc.what:
        result |= time_loop(bc)
    per_k = 1000 / bc.steps
    ms = {k: 1e3 * v * per_k for k, v in result.items() if k.endswith("_s") and k != "checkpoint_s"}
    settings = "".join(f" {item}" for item in bc.overrides)
    print(f"rlbr bench: {bc.env} bags={bc.bags} method={bc.method}{settings} "
          f"device={device()} "
          f"(best of {bc.repeats} interleaved blocks of {bc.steps} steps)")
    if "env" in bc.what:
        result["wrapped_over_raw_speed"] = result["raw_env_s"] / result["wrapped_env_s"]
        print(f"  raw env step           {ms['raw_env_s']:9.1f} ms / 1k steps")
        print(f"  bagged env step        {ms['wrapped_env_s']:9.1f} ms / 1k steps   "
              f"speed {100 * result['wrapped_over_raw_speed']:.1f}% of raw")
    if "loop" in bc.what:
        sac = SACConfig()
        print(f"  SAC updates            {ms['sac_updates_s']:9.1f} ms / 1k updates "
              f"(batch {sac.batch_size}, {sac.hidden_dims})")
        print(f"  whole loop ({bc.method})  {ms['loop_s']:9.1f} ms / 1k steps")
        if "loop_over_baseline" in result:
            print(f"  whole loop ({bc.baseline})  {ms['baseline_loop_s']:9.1f} ms / 1k steps   "
                  f"{bc.method} / {bc.baseline} {result['loop_over_baseline']:.3f}x")
            print(f"  mean of the {bc.repeats} blocks    {ms['loop_mean_s']:9.1f} vs "
                  f"{ms['baseline_loop_mean_s']:.1f} ms / 1k steps   "
                  f"{result['mean_loop_over_baseline']:.3f}x")
        if "env" in bc.what:
            result["loop_over_env_plus_updates"] = result["loop_s"] / (
                result["wrapped_env_s"] + result["sac_updates_s"])
            print(f"  loop / (env steps + updates)  {result['loop_over_env_plus_updates']:.3f}x")
        share = result["checkpoint_s"] / (result["loop_s"] * result["checkpoint_every"] / bc.steps)
        result["checkpoint_share"] = share
        print(f"  checkpoint write       {1e3 * result['checkpoint_s']:9.1f} ms            "
              f"{100 * share:.2f}% of run time at one every {result['checkpoint_every']} steps")
    return result
