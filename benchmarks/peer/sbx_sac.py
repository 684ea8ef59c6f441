"""A peer baseline for `rlbr report`: SAC of the sbx library (the JAX port of Stable-Baselines3)
trained on a Gymnasium MuJoCo task's dense reward, written as an rlbr run directory.

Runs in its own virtual environment (benchmarks/peer/requirements.txt), never rlbr's:

    benchmarks/peer/.venv/bin/python benchmarks/peer/sbx_sac.py --env Hopper-v5 --seeds 0 1 2 \
        --steps 100000 --out benchmarks/results/cpu-tables/peer

SAC has sbx's defaults except `learning_starts=5000` (rlbr's `start_steps`); every `--eval-every`
steps (and at the end) the deterministic policy plays `--eval-episodes` episodes on a separate
environment. Each run writes `<out>/<env>/dense/sbx-sac/seed<k>/` with spec.json, eval.csv
(env_step,return_mean,return_std,returns as rlbr writes it: population std of the episode
returns, each return to 6 significant digits) and, at the end, summary.json with status
finished, which `rlbr report` reads as the method `sbx-sac` ("sbx SAC (dense)"). A finished run
directory is skipped; an unfinished one starts over (sbx runs are not checkpointed here).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

LEARNING_STARTS = 5000
EVAL_COLUMNS = ["env_step", "return_mean", "return_std", "returns"]
PACKAGES = ("sbx-rl", "stable_baselines3", "jax", "jaxlib", "flax", "optax", "torch", "numpy",
            "gymnasium", "mujoco")


def run_dir(out: str, env: str, seed: int) -> Path:
    """rlbr's layout: <out>/<env>/<bags>/<method>/seed<k>, ':' and '/' kept out of names."""
    return Path(out) / env.replace(":", "_").replace("/", "_") / "dense" / "sbx-sac" / f"seed{seed}"


def write_json(path: Path, obj) -> None:
    """Written whole or not at all: a reader never sees half a summary."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    os.replace(partial, path)


def versions() -> dict[str, str]:
    """Python, the platform and the packages the run depends on (this venv is not rlbr's, so
    rlbr's own spec writer is not imported here)."""
    key = lambda name: name.lower().replace("_", "-")  # noqa: E731
    installed = {key(d.metadata["Name"]): d.version for d in metadata.distributions()}
    return {"python": sys.version.split()[0], "platform": platform.platform(),
            **{name: installed.get(key(name), "absent") for name in PACKAGES}}


def evaluate(model, env, episodes: int) -> list[float]:
    from stable_baselines3.common.evaluation import evaluate_policy

    returns, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True,
                                 return_episode_rewards=True)
    return [float(r) for r in returns]


def train(env_id: str, seed: int, steps: int, eval_every: int, eval_episodes: int,
          out: str) -> dict:
    """One run (module docstring); returns its summary."""
    import gymnasium as gym
    from sbx import SAC
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    directory = run_dir(out, env_id, seed)
    summary_file = directory / "summary.json"
    if summary_file.exists() and json.loads(summary_file.read_text()).get("status") == "finished":
        print(f"{directory}: finished, skipped", file=sys.stderr)
        return json.loads(summary_file.read_text())
    directory.mkdir(parents=True, exist_ok=True)
    config = {"env": env_id, "bags": "dense", "method": "sbx-sac", "seed": seed, "steps": steps,
              "eval_every": eval_every, "eval_episodes": eval_episodes, "out": out,
              "resume": False, "no_progress": True, "sbx": {"learning_starts": LEARNING_STARTS}}
    write_json(directory / "spec.json", {"config": config, "versions": versions(),
                                         "command": sys.argv})
    with open(directory / "eval.csv", "w", newline="") as f:  # an unfinished run starts over
        csv.writer(f).writerow(EVAL_COLUMNS)

    model = SAC("MlpPolicy", gym.make(env_id), learning_starts=LEARNING_STARTS, seed=seed,
                verbose=0)
    # Monitor records the episodes' true returns, which evaluate_policy then reports
    eval_env = DummyVecEnv([lambda: Monitor(gym.make(env_id))])
    eval_env.seed(seed + 10_000)
    start, step, last = time.perf_counter(), 0, float("nan")
    while step < steps:
        chunk = min(eval_every - step % eval_every, steps - step)
        model.learn(total_timesteps=chunk, reset_num_timesteps=False, progress_bar=False)
        step += chunk
        returns = evaluate(model, eval_env, eval_episodes)
        last = float(np.mean(returns))
        with open(directory / "eval.csv", "a", newline="") as f:
            csv.writer(f).writerow([step, repr(last), repr(float(np.std(returns))),
                                    " ".join(f"{r:.6g}" for r in returns)])
        print(f"{env_id} seed {seed}: step {step}/{steps}, eval {last:.1f}", file=sys.stderr)
    summary = {"status": "finished", "env_step": step, "final_return": last,
               "wall_s": time.perf_counter() - start, "method": "sbx-sac", "env": env_id,
               "bags": "dense", "seed": seed}
    write_json(summary_file, summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", nargs="+", default=["Hopper-v5"], help="Gymnasium MuJoCo ids")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", default="benchmarks/results/cpu-tables/peer")
    args = parser.parse_args(argv)
    for name, value in (("--steps", args.steps), ("--eval-every", args.eval_every),
                        ("--eval-episodes", args.eval_episodes)):
        if value < 1:
            parser.error(f"{name} must be at least 1, got {value}")
    if min(args.seeds) < 0:
        parser.error(f"--seeds must be >= 0, got {min(args.seeds)}")
    for seed in args.seeds:  # seed by seed: an interrupted campaign has every task's first seeds
        for env_id in args.env:
            train(env_id, seed, args.steps, args.eval_every, args.eval_episodes, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
