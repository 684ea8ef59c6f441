"""Steps/s of raw `gym.make('Hopper-v5')` vs `make_env('Hopper-v5', bags='fixed:100')`.

The wrapped env must keep >= 90% of the raw speed. Both step the same random actions; repeats are
interleaved so that machine load hits both alike, and the best repeat of each is reported.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_env.py [--steps 20000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

from rlbr import make_env


def steps_per_second(env: gym.Env, actions: np.ndarray) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--bags", default="fixed:100")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    raw = gym.make(args.env)
    wrapped = make_env(args.env, bags=args.bags)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, (args.steps, *raw.action_space.shape)).astype(np.float32)
    steps_per_second(raw, actions[:1000])  # warm up both before timing
    steps_per_second(wrapped, actions[:1000])

    times = {"raw": [], "wrapped": []}
    for _ in range(args.repeats):
        times["raw"].append(steps_per_second(raw, actions))
        times["wrapped"].append(steps_per_second(wrapped, actions))
    best_raw, best_wrapped = max(times["raw"]), max(times["wrapped"])
    print(f"{args.env}, {args.steps} steps x {args.repeats} interleaved repeats (best of)")
    print(f"  raw gym.make:              {best_raw:10.0f} steps/s")
    print(f"  make_env(bags={args.bags!r}): {best_wrapped:10.0f} steps/s")
    print(f"  ratio wrapped/raw:         {best_wrapped / best_raw:10.3f}")


if __name__ == "__main__":
    main()
