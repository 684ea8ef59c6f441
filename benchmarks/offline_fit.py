"""How long does `rlbr redistribute` take to fit rbt with its defaults on logged data whose
episodes vary in length (issue 35: 48k Hopper-v5 steps, episodes of 20-1000 steps, fixed:1000)?

The data are generated, shaped like such a log: a `--random-share` of the steps in short
episodes (a random policy falling over, 20-60 steps), the rest in long ones (gait-like, 200-1000
steps), 11-d observations drifting as a random walk, 3-d actions, and a step reward linear in the
motion and the action with a withheld bonus at termination (as Hopper's). Bags of
`--bags` are cut from it. The script times `rlbr.offline.fit` for `--steps` gradient steps with
rbt's defaults (`pack` and block attention chosen by themselves) and, for each `--against
FIELD=VALUE`, the defaults with that one change for `--against-steps` gradient steps; it prints
the phases (the first readout solve and compilation, the gradient steps, prediction) and Pearson
r of r̂ with the true step reward.

    python benchmarks/offline_fit.py --steps-total 48000 --steps 1000 \
        --against rbt.attention_tile=0 --against rbt.pack=false --against-steps 20
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

import rlbr.offline as offline
from rlbr.methods.diagnostics import pearson
from rlbr.train.config import TrainConfig, with_assignment


def generate(total: int, random_share: float, seed: int, obs_dim: int = 11,
             act_dim: int = 3) -> dict[str, np.ndarray]:
    """Arrays of a log of about `total` steps (see the module docstring)."""
    rng = np.random.default_rng(seed)
    lengths, random_steps = [], 0
    while sum(lengths) < total:
        short = random_steps < random_share * sum(lengths) or not lengths
        n = int(rng.integers(20, 61) if short else rng.integers(200, 1001))
        random_steps += n if short else 0
        lengths.append(n)
    lengths[-1] -= sum(lengths) - total
    n = total
    action = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
    obs = np.cumsum(0.05 * rng.normal(size=(n, obs_dim)), axis=0).astype(np.float32)
    next_obs = obs + 0.05 * rng.normal(size=(n, obs_dim)).astype(np.float32)
    ends = np.cumsum(lengths) - 1
    terminated = np.zeros(n, bool)
    truncated = np.zeros(n, bool)
    long = np.array(lengths) >= 200
    terminated[ends[~long]] = True
    truncated[ends[long]] = True
    reward = (1.0 + 20 * (next_obs[:, 0] - obs[:, 0]) - 1e-3 * np.square(action).sum(1)
              - terminated).astype(np.float32)
    return {"obs": obs, "actions": action, "next_obs": next_obs, "terminated": terminated,
            "truncated": truncated, "rewards": reward, "lengths": np.array(lengths)}


def timed_fit(data, config: TrainConfig, steps: int, seed: int) -> dict:
    """Seconds of the set-up (uniform labels), the first fit call of 1 step (the readout solve
    and the compilations), the remaining steps, and the prediction; Pearson r."""
    t0 = time.perf_counter()
    model = offline.fit("rbt", data, steps=0, seed=seed, config=config)
    t1 = time.perf_counter()
    model.train(1)
    t2 = time.perf_counter()
    model.train(steps - 1)
    t3 = time.perf_counter()
    prediction = model.predict()
    t4 = time.perf_counter()
    method = model.method
    rows = method._pack_rows(model.buffer)
    return {"steps": steps, "window": method.window,
            "window_fill": round(model.buffer.window_fill(method.window), 3),
            "packed_rows": rows, "setup_s": round(t1 - t0, 1), "first_step_s": round(t2 - t1, 1),
            "rest_s": round(t3 - t2, 1),
            "per_step_s": round((t3 - t2) / max(steps - 1, 1), 3), "predict_s": round(t4 - t3, 1),
            "total_s": round(t4 - t0, 1),
            "pearson": round(pearson(prediction.reward_hat, data.rewards), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps-total", type=int, default=48_000, help="logged steps")
    parser.add_argument("--random-share", type=float, default=0.5,
                        help="share of the steps in short (20-60 step) episodes")
    parser.add_argument("--bags", default="fixed:1000")
    parser.add_argument("--steps", type=int, default=1000, help="gradient steps")
    parser.add_argument("--against", action="append", default=[], metavar="FIELD=VALUE",
                        help="also time the defaults with this one change (repeatable), e.g. "
                             "rbt.pack=false (windows alone), rbt.attention_tile=0 (dense "
                             "attention)")
    parser.add_argument("--against-steps", type=int, default=20)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="results JSON")
    args = parser.parse_args()

    arrays = generate(args.steps_total, args.random_share, args.seed)
    lengths = arrays.pop("lengths")
    data = offline.logged_data(**arrays, bags=args.bags, seed=args.seed)
    print(f"data: {data.num_steps} steps, {len(lengths)} episodes of {lengths.min()}.."
          f"{lengths.max()} steps (median {int(np.median(lengths))}), {len(data.bag_start)} "
          f"bags of {args.bags}", flush=True)
    config = offline.offline_config()
    for item in args.set:
        config = with_assignment(config, item)
    results = {"args": vars(args), "machine": platform.node(), "episodes": len(lengths),
               "median_episode": int(np.median(lengths))}
    results["default"] = timed_fit(data, config, args.steps, args.seed)
    print("rbt defaults:", json.dumps(results["default"]), flush=True)
    for item in args.against:
        results[item] = timed_fit(data, with_assignment(config, item), args.against_steps,
                                  args.seed)
        print(f"{item}:", json.dumps(results[item]), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
