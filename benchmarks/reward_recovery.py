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
terminated flag: on Hopper a ceiling, see the results README), `rrd`, `rrd-unbiased`, `lrr`,
`diaster`, `rbt` and its three ablations, each with its default configuration (TrainConfig
defaults) and the gradient steps given. Diaster trains in rounds, as in a training run: each
round draws its `diaster.bags` bags afresh and takes `diaster.psi_steps` ψ and as many φ steps.

With `--bag-reward` (sum, mean, max, min, discounted:G) each bag's label is that aggregate of its
step rewards, as `rlbr train --bag-reward` makes it, and every model reads it: the anchor fits
Σ_B ω φ·w ≈ s·R (rlbr.bags.BagReward's weights and label scale; none for max and min), uniform
spreads BagReward.constant, and the bag error is |agg_B(r̂) − R(B)|. benchmarks/bag_reward_recovery.py
runs every method under every aggregate it accepts.

    python benchmarks/reward_recovery.py RUN_DIR --bags fixed:25 fixed:100 traj --out results.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import time
from pathlib import Path

import jax
import numpy as np

import rlbr.offline as offline
from rlbr.bags import BagReward, parse_bag_reward
from rlbr.buffer import ReplayBuffer
from rlbr.methods import METHODS
from rlbr.methods.diagnostics import complete_episodes, recovery
from rlbr.offline.fit import bag_aggregates
from rlbr.train import checkpoint
from rlbr.train.config import TrainConfig, with_assignment

RBT_VARIANTS = ("rbt", "rbt-nobidir", "rbt-nostate", "rbt-none")


def logged(source: ReplayBuffer, episodes: list[np.ndarray], bags: str,
           bag_reward: str = "sum") -> offline.LoggedData:
    """The episodes as logged data, cut into bags of `bags` from their step rewards (episode k
    of the list cut as the wrapper cuts the k-th episode of seed 0), each bag labelled with the
    `bag_reward` aggregate of its step rewards (the data's `aggregate`, which a fit reads)."""
    rows = source.rows(np.concatenate(episodes))
    steps = (source.obs[rows], source.action[rows], source.next_obs[rows],
             source.terminated[rows], source.truncated[rows], source.step_reward[rows])
    return offline.logged_data(*steps, bags=bags, seed=0, aggregate=bag_reward)


def features(data: offline.LoggedData, terminated: bool = False) -> np.ndarray:
    """The anchor's features; with `terminated`, also Gymnasium's terminated flag, which is
    where Hopper withholds its healthy bonus (the `linear-terminated` ceiling)."""
    a = data.actions
    parts = [data.obs, a, a * a, data.next_obs - data.obs, np.ones((data.num_steps, 1), np.float32)]
    if terminated:
        parts.append(data.terminated[:, None].astype(np.float32))
    return np.concatenate(parts, axis=1).astype(np.float64)


def linear_anchor(train: offline.LoggedData, terminated: bool = False,
                  bag_reward: BagReward | None = None) -> np.ndarray:
    """Weights w with Σ_B φ·w ≈ R(B) in least squares (a tiny ridge keeps it well posed); under
    a linear non-sum `bag_reward`, Σ_B ω_t φ_t·w ≈ s·R(B) with its weights ω and label scale s."""
    phi = features(train, terminated)
    target = train.bag_reward.astype(np.float64)
    if bag_reward is None or bag_reward.kind == "sum":
        cs = np.concatenate([np.zeros((1, phi.shape[1])), np.cumsum(phi, axis=0)])
        bag_phi = cs[train.bag_end + 1] - cs[train.bag_start]
    else:
        lengths = train.bag_end - train.bag_start + 1
        bag_phi = np.stack([bag_reward.weights(e - b + 1) @ phi[b : e + 1]
                            for b, e in zip(train.bag_start, train.bag_end)])
        target = target * bag_reward.label_scale(lengths)
    gram = bag_phi.T @ bag_phi + 1e-6 * np.eye(phi.shape[1])
    return np.linalg.solve(gram, bag_phi.T @ target)


def aggregate_error(predicted: np.ndarray, test: offline.LoggedData,
                    bag_reward: BagReward) -> float:
    """The mean |agg_B(r̂) − R(B)| over `test`'s bags: the bag-sum error for any aggregate."""
    per_bag = bag_aggregates(predicted, dataclasses.replace(test, aggregate=bag_reward))
    return float(np.mean(np.abs(per_bag - test.bag_reward)))


def train_model(name: str, config: TrainConfig, train: offline.LoggedData, steps: int,
                seed: int, every: int | None = None):
    """Fit the named method on `train` for `steps` gradient steps (rlbr.offline.fit), yielding
    (steps done, fitted model) after every `every` of them (None: once, at the end). Diaster's
    steps are taken in its training rounds of `diaster.psi_steps`, each on bags drawn afresh (one
    offline `train` call is one round on one draw of bags)."""
    model = offline.fit(name, train, steps=0, seed=seed, config=config)
    rounds = (config.diaster.psi_steps or steps) if name == "diaster" else steps
    chunk = every or steps
    for done in range(0, steps, chunk):
        n = min(chunk, steps - done)
        for part in range(0, n, rounds):
            model.train(min(rounds, n - part))
        yield done + n, model


def fit_steps(name: str, args: argparse.Namespace) -> int:
    """The gradient steps the command line gives the named learned model."""
    if name in ("rrd", "rrd-unbiased"):
        return args.rrd_steps
    if name in ("lrr", "diaster"):
        return getattr(args, f"{name}_steps")
    return args.rbt_steps


def timed_score(predicted: np.ndarray, test: offline.LoggedData, start: float,
                bag_reward: BagReward | None = None) -> dict[str, float]:
    """score() and the seconds since `start`."""
    return {**score(np.asarray(predicted, np.float64), test, bag_reward),
            "seconds": round(time.perf_counter() - start, 1)}


def score(predicted: np.ndarray, test: offline.LoggedData,
          bag_reward: BagReward | None = None) -> dict[str, float]:
    """recovery()'s scores, and Pearson r and the mean miss r̂ − r split by the terminated flag
    (Hopper's terminal step lacks the healthy bonus: a threshold on s', which the anchor's linear
    features cannot express). Under a non-sum `bag_reward`, recovery_bag_error is the mean
    |agg_B(r̂) − R(B)| instead of the bag-sum error."""
    truth, end = test.rewards, test.terminated
    miss = predicted - truth
    scores = recovery(predicted, truth, test.bags(), 0)
    if bag_reward is not None and bag_reward.kind != "sum":
        scores["recovery_bag_error"] = aggregate_error(predicted, test, bag_reward)
    return {**scores,
            "pearson_nonterminal": float(np.corrcoef(predicted[~end], truth[~end])[0, 1]),
            "miss_terminal": float(miss[end].mean()) if end.any() else float("nan"),
            "miss_nonterminal": float(miss[~end].mean())}


def accepts(name: str, bag_reward: BagReward) -> bool:
    """Whether the named model reads `bag_reward` (a method's `bag_rewards`; the linear anchor
    reads the linear aggregates)."""
    if name in ("linear", "linear-terminated"):
        return bag_reward.linear
    return bag_reward.kind in METHODS[name].bag_rewards


def git_sha() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def split_episodes(run: Path, holdout: int):
    """(buffer, training episodes, held-out episodes, results header) of the run's checkpoint:
    its complete episodes, every `holdout`-th held out."""
    _, _, source = checkpoint.load(run)
    episodes = [np.arange(s, e + 1) for s, e in zip(*complete_episodes(source))]
    held = [e for k, e in enumerate(episodes) if k % holdout == holdout - 1]
    kept = [e for k, e in enumerate(episodes) if k % holdout != holdout - 1]
    lengths = np.array([len(e) for e in episodes])
    print(f"data: {len(episodes)} episodes, {lengths.sum()} steps (length {lengths.min()}.."
          f"{lengths.max()}, median {int(np.median(lengths))}); held out {len(held)} episodes, "
          f"{sum(len(e) for e in held)} steps", flush=True)
    header = {"run": str(run), "git_sha": git_sha(), "machine": platform.node(),
              "cpu": platform.processor() or platform.machine(), "jax": jax.__version__,
              "episodes": len(episodes), "steps": int(lengths.sum()),
              "held_out_steps": int(sum(len(e) for e in held))}
    return source, kept, held, header


def base_config(args: argparse.Namespace) -> TrainConfig:
    """TrainConfig defaults with `--rbt FIELD=VALUE` (the rbt section) and `--set
    SECTION.FIELD=VALUE` applied."""
    config = TrainConfig()
    for item in args.rbt:
        config = with_assignment(config, f"rbt.{item}")
    for item in args.set:
        config = with_assignment(config, item)
    return config


def fit_and_score(name: str, config: TrainConfig, train: offline.LoggedData,
                  test: offline.LoggedData, args: argparse.Namespace, seed: int,
                  partial=None) -> dict:
    """Fit the named model on `train` (its label aggregate: `config.bag_reward`) and score it
    on `test`; a learned model's scores keep its curve (`--score-every`), and `partial(scores)`
    is called with the scores so far after every point but the last."""
    bag_reward = parse_bag_reward(config.bag_reward)
    config = dataclasses.replace(config, bag_reward=bag_reward.text)
    start = time.perf_counter()
    if name == "uniform":
        fitted = offline.fit(name, train, steps=0, config=config)
        return timed_score(fitted.predict(test).reward_hat, test, start, bag_reward)
    if name in ("linear", "linear-terminated"):
        flag = name == "linear-terminated"
        return timed_score(features(test, flag) @ linear_anchor(train, flag, bag_reward), test,
                           start, bag_reward)
    steps, curve = fit_steps(name, args), []
    for done, model in train_model(name, config, train, steps, seed, args.score_every):
        point = {"steps": done, **timed_score(model.predict(test).reward_hat, test, start,
                                              bag_reward)}
        if args.score_train:
            point["train"] = score(np.asarray(model.predict().reward_hat, np.float64), train,
                                   bag_reward)
        curve.append(point)
        scores = {**curve[-1], "curve": curve[:-1]} if len(curve) > 1 else curve[-1]
        if done < steps:
            print(f"  {name} after {done} steps: r = {point['recovery_pearson']:.4f} "
                  f"({point['seconds']} s)"
                  + (f", on training episodes {point['train']['recovery_pearson']:.4f}"
                     f" (bag error {point['train']['recovery_bag_error']:.3f})"
                     if args.score_train else ""), flush=True)
            if partial is not None:
                partial(scores)  # a long fit that is stopped still leaves its curve so far
    return scores


def report(label: str, name: str, scores: dict) -> None:
    print(f"{label:10s} {name:17s} r = {scores['recovery_pearson']:.4f}  bag error "
          f"{scores['recovery_bag_error']:.3f}  non-terminal r "
          f"{scores['pearson_nonterminal']:.4f}  terminal miss "
          f"{scores['miss_terminal']:+.2f}  ({scores['seconds']} s)", flush=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options this script shares with bag_reward_recovery.py."""
    parser.add_argument("run", type=Path, help="run directory whose checkpoint holds the data")
    parser.add_argument("--rbt-steps", type=int, default=2000)
    parser.add_argument("--rrd-steps", type=int, default=10000, help="rrd and rrd-unbiased")
    parser.add_argument("--lrr-steps", type=int, default=10000)
    parser.add_argument("--diaster-steps", type=int, default=10000,
                        help="ψ steps (and as many φ steps), in rounds of diaster.psi_steps")
    parser.add_argument("--score-every", type=int, default=None, metavar="N",
                        help="also score learned models every N gradient steps (a curve)")
    parser.add_argument("--holdout", type=int, default=5, help="every k-th episode is held out")
    parser.add_argument("--score-train", action="store_true",
                        help="also score learned models on their training episodes (key "
                             "'train'), to tell over- from under-fitting")
    parser.add_argument("--rbt", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="RBTConfig fields to change from the defaults, e.g. lr=3e-4")
    parser.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                        help="other TrainConfig fields, e.g. diaster.sample=False")
    parser.add_argument("--out", type=Path, required=True, help="results JSON")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--bags", nargs="+", default=["fixed:25", "fixed:100", "traj"])
    parser.add_argument("--models", nargs="+",
                        default=["uniform", "linear", "rrd", *RBT_VARIANTS],
                        help="also: linear-terminated (the anchor plus the terminated flag), "
                             "rrd-unbiased, lrr, diaster")
    parser.add_argument("--bag-reward", default="sum", metavar="AGG",
                        help="the bags' label: sum, mean, max, min or discounted:G")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    bag_reward = parse_bag_reward(args.bag_reward)
    refused = [name for name in args.models if not accepts(name, bag_reward)]
    if refused:
        parser.error(f"--bag-reward {bag_reward.text}: not read by {', '.join(refused)}")

    source, kept, held, header = split_episodes(args.run, args.holdout)
    results = {**header, "bag_reward": bag_reward.text,
               "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
               "scores": {}}
    config = dataclasses.replace(base_config(args), bag_reward=bag_reward.text)

    def save(bags: str, name: str, scores: dict) -> None:
        results["scores"].setdefault(bags, {})[name] = scores
        args.out.write_text(json.dumps(results, indent=1))

    for bags in args.bags:
        train = logged(source, kept, bags, bag_reward.text)
        test = logged(source, held, bags, bag_reward.text)
        for name in args.models:
            scores = fit_and_score(name, config, train, test, args, args.seed,
                                   lambda partial: save(bags, name, partial))  # noqa: B023
            save(bags, name, scores)
            report(bags, name, scores)


if __name__ == "__main__":
    main()
