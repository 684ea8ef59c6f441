"""Offline reward-recovery benchmark (issue 5): how well does each model's r̂ match the hidden
step reward on held-out episodes, at several bag lengths?

Data: the replay buffer of a run's checkpoint (e.g. an `oracle` Hopper-v5 run: random steps,
then partly trained behaviour). Its complete episodes are split into training and held-out ones
(every `--holdout`-th episode is held out) and re-cut into bags of each protocol from the hidden
step rewards, exactly as the bagged-reward wrapper cuts them. Models are fitted through the
public offline API (rlbr.offline.fit, as `rlbr redistribute` fits them) on the training
episodes' bags only; Pearson r and the mean |Σ_B r̂ − R(B)| are measured on the held-out ones.

Models: `uniform` (R(B)/|B| on each step), `linear` (least squares of bag sums on the features
obs, action, action², next_obs − obs, 1: the anchor), `linear-terminated` (the same plus the
terminated flag: on Hopper a ceiling, see the results README), `rrd`, `rbt` and its three
ablations, each with its default configuration (TrainConfig defaults) and the gradient steps given.

    python benchmarks/reward_recovery.py RUN_DIR --bags fixed:25 fixed:100 traj --out results.json
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from pathlib import Path

import jax
import numpy as np

import rlbr.offline as offline
from rlbr.buffer import ReplayBuffer
from rlbr.methods.diagnostics import complete_episodes, recovery
from rlbr.train import checkpoint
from rlbr.train.config import TrainConfig, with_assignment

RBT_VARIANTS = ("rbt", "rbt-nobidir", "rbt-nostate", "rbt-none")


def logged(source: ReplayBuffer, episodes: list[np.ndarray], bags: str) -> offline.LoggedData:
    """The episodes as logged data, cut into bags of `bags` from their step rewards (episode k
    of the list cut as the wrapper cuts the k-th episode of seed 0)."""
    rows = source.rows(np.concatenate(episodes))
    return offline.logged_data(source.obs[rows], source.action[rows], source.next_obs[rows],
                               source.terminated[rows], source.truncated[rows],
                               source.step_reward[rows], bags=bags, seed=0)


def features(data: offline.LoggedData, terminated: bool = False) -> np.ndarray:
    """The anchor's features; with `terminated`, also Gymnasium's terminated flag, which is
    where Hopper withholds its healthy bonus (the `linear-terminated` ceiling)."""
    a = data.actions
    parts = [data.obs, a, a * a, data.next_obs - data.obs, np.ones((data.num_steps, 1), np.float32)]
    if terminated:
        parts.append(data.terminated[:, None].astype(np.float32))
    return np.concatenate(parts, axis=1).astype(np.float64)


def linear_anchor(train: offline.LoggedData, terminated: bool = False) -> np.ndarray:
    """Weights w with Σ_B φ·w ≈ R(B) in least squares (a tiny ridge keeps it well posed)."""
    phi = features(train, terminated)
    cs = np.concatenate([np.zeros((1, phi.shape[1])), np.cumsum(phi, axis=0)])
    bag_phi = cs[train.bag_end + 1] - cs[train.bag_start]
    gram = bag_phi.T @ bag_phi + 1e-6 * np.eye(phi.shape[1])
    return np.linalg.solve(gram, bag_phi.T @ train.bag_reward.astype(np.float64))


def train_model(name: str, config: TrainConfig, train: offline.LoggedData, steps: int,
                seed: int, every: int | None = None):
    """Fit the named method on `train` for `steps` gradient steps (rlbr.offline.fit), yielding
    (steps done, fitted model) after every `every` of them (None: once, at the end)."""
    model = offline.fit(name, train, steps=0, seed=seed, config=config)
    chunk = every or steps
    for done in range(0, steps, chunk):
        n = min(chunk, steps - done)
        model.train(n)
        yield done + n, model


def timed_score(predicted: np.ndarray, test: offline.LoggedData, start: float) -> dict[str, float]:
    """score() and the seconds since `start`."""
    return {**score(np.asarray(predicted, np.float64), test),
            "seconds": round(time.perf_counter() - start, 1)}


def score(predicted: np.ndarray, test: offline.LoggedData) -> dict[str, float]:
    """recovery()'s scores, and Pearson r and the mean miss r̂ − r split by the terminated flag
    (Hopper's terminal step lacks the healthy bonus: a threshold on s', which the anchor's linear
    features cannot express)."""
    truth, end = test.rewards, test.terminated
    miss = predicted - truth
    return {**recovery(predicted, truth, test.bags(), 0),
            "pearson_nonterminal": float(np.corrcoef(predicted[~end], truth[~end])[0, 1]),
            "miss_terminal": float(miss[end].mean()) if end.any() else float("nan"),
            "miss_nonterminal": float(miss[~end].mean())}


def git_sha() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="run directory whose checkpoint holds the data")
    parser.add_argument("--bags", nargs="+", default=["fixed:25", "fixed:100", "traj"])
    parser.add_argument("--models", nargs="+",
                        default=["uniform", "linear", "rrd", *RBT_VARIANTS],
                        help="also: linear-terminated (the anchor plus the terminated flag)")
    parser.add_argument("--rbt-steps", type=int, default=2000)
    parser.add_argument("--rrd-steps", type=int, default=10000)
    parser.add_argument("--score-every", type=int, default=None, metavar="N",
                        help="also score learned models every N gradient steps (a curve)")
    parser.add_argument("--holdout", type=int, default=5, help="every k-th episode is held out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--score-train", action="store_true",
                        help="also score learned models on their training episodes (key "
                             "'train'), to tell over- from under-fitting")
    parser.add_argument("--rbt", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="RBTConfig fields to change from the defaults, e.g. lr=3e-4")
    parser.add_argument("--out", type=Path, required=True, help="results JSON")
    args = parser.parse_args()

    _, _, source = checkpoint.load(args.run)
    episodes = [np.arange(s, e + 1) for s, e in zip(*complete_episodes(source))]
    held = [e for k, e in enumerate(episodes) if k % args.holdout == args.holdout - 1]
    kept = [e for k, e in enumerate(episodes) if k % args.holdout != args.holdout - 1]
    lengths = np.array([len(e) for e in episodes])
    print(f"data: {len(episodes)} episodes, {lengths.sum()} steps (length {lengths.min()}.."
          f"{lengths.max()}, median {int(np.median(lengths))}); held out {len(held)} episodes, "
          f"{sum(len(e) for e in held)} steps", flush=True)
    results = {"run": str(args.run), "git_sha": git_sha(), "machine": platform.node(),
               "cpu": platform.processor() or platform.machine(), "jax": jax.__version__,
               "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
               "episodes": len(episodes), "steps": int(lengths.sum()),
               "held_out_steps": int(sum(len(e) for e in held)), "scores": {}}
    config = TrainConfig()
    for item in args.rbt:
        config = with_assignment(config, f"rbt.{item}")
    for bags in args.bags:
        train, test = logged(source, kept, bags), logged(source, held, bags)
        for name in args.models:
            start = time.perf_counter()
            if name == "uniform":
                scores = timed_score(offline.fit(name, train, steps=0).predict(test).reward_hat,
                                     test, start)
            elif name in ("linear", "linear-terminated"):
                flag = name == "linear-terminated"
                scores = timed_score(features(test, flag) @ linear_anchor(train, flag), test,
                                     start)
            else:
                steps = args.rrd_steps if name == "rrd" else args.rbt_steps
                curve = []
                for done, model in train_model(name, config, train, steps, args.seed,
                                               args.score_every):
                    point = {"steps": done, **timed_score(model.predict(test).reward_hat, test,
                                                          start)}
                    if args.score_train:
                        point["train"] = score(np.asarray(model.predict().reward_hat,
                                                          np.float64), train)
                    curve.append(point)
                    scores = {**curve[-1], "curve": curve[:-1]} if len(curve) > 1 else curve[-1]
                    if done < steps:
                        print(f"  {name} after {done} steps: r = "
                              f"{point['recovery_pearson']:.4f} ({point['seconds']} s)"
                              + (f", on training episodes {point['train']['recovery_pearson']:.4f}"
                                 f" (bag-sum error {point['train']['recovery_bag_error']:.3f})"
                                 if args.score_train else ""), flush=True)
                        # A long fit that is stopped still leaves its curve so far.
                        results["scores"].setdefault(bags, {})[name] = scores
                        args.out.write_text(json.dumps(results, indent=1))
            results["scores"].setdefault(bags, {})[name] = scores
            print(f"{bags:10s} {name:17s} r = {scores['recovery_pearson']:.4f}  bag-sum error "
                  f"{scores['recovery_bag_error']:.3f}  non-terminal r "
                  f"{scores['pearson_nonterminal']:.4f}  terminal miss "
                  f"{scores['miss_terminal']:+.2f}  ({scores['seconds']} s)", flush=True)
            args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
