"""Offline reward recovery under non-sum bag rewards: for every method and every `--bag-reward`
aggregate it accepts (a method's `bag_rewards`), how well does r̂ match the hidden step reward?

The data, the split, the fits and the scores are benchmarks/reward_recovery.py's: each bag of
the training episodes is labelled with the aggregate of its step rewards (sum, mean, max, min,
discounted:G), the model is fitted on those labels alone through rlbr.offline, and Pearson r
of r̂ with the true step reward is measured on the held-out episodes, with the mean
|agg_B(r̂) − R(B)| over their bags. A method that refuses an aggregate is recorded as refused,
not fitted. Results go to a JSON (every score and curve) and a CSV (one row per method,
aggregate, bag protocol and seed), both rewritten after every fit; with `--resume` the fits an
existing JSON holds are kept and skipped, so a long grid can run in several invocations.

    python benchmarks/bag_reward_recovery.py RUN_DIR --bags fixed:100 --out bag-reward.json
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
from pathlib import Path

from reward_recovery import (accepts, add_arguments, base_config, fit_and_score, logged,
                             report, split_episodes)

from rlbr.bags import parse_bag_reward

AGGREGATES = ("sum", "mean", "max", "min", "discounted:0.99")
METHODS = ("uniform", "linear", "rrd", "rrd-unbiased", "diaster", "lrr", "rbt")
DETERMINISTIC = ("uniform", "linear", "linear-terminated")  # no seed: fitted once
CSV_FIELDS = ("bags", "bag_reward", "method", "seed", "steps", "pearson", "bag_error",
              "pearson_nonterminal", "miss_terminal", "seconds")


def csv_rows(scores: dict):
    """One CSV row per fitted (bags, aggregate, method, seed); refused ones are left out."""
    for bags, by_aggregate in scores.items():
        for aggregate, by_method in by_aggregate.items():
            for method, by_seed in by_method.items():
                for seed, s in by_seed.items():
                    if "refused" in s:
                        continue
                    yield {"bags": bags, "bag_reward": aggregate, "method": method, "seed": seed,
                           "steps": s.get("steps", 0), "pearson": s["recovery_pearson"],
                           "bag_error": s["recovery_bag_error"],
                           "pearson_nonterminal": s["pearson_nonterminal"],
                           "miss_terminal": s["miss_terminal"], "seconds": s["seconds"]}


def write(results: dict, out: Path) -> None:
    out.write_text(json.dumps(results, indent=1))
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, CSV_FIELDS)
        writer.writeheader()
        writer.writerows(csv_rows(results["scores"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--bags", nargs="+", default=["fixed:100"])
    parser.add_argument("--models", nargs="+", default=list(METHODS),
                        help="also: linear-terminated, rbt-nobidir, rbt-nostate, rbt-none")
    parser.add_argument("--aggregates", nargs="+", default=list(AGGREGATES), metavar="AGG")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0],
                        help="model seeds of the learned models (the bags are cut as seed 0's)")
    parser.add_argument("--resume", action="store_true",
                        help="keep and skip the fits that --out already holds")
    args = parser.parse_args()
    aggregates = [parse_bag_reward(a) for a in args.aggregates]

    source, kept, held, header = split_episodes(args.run, args.holdout)
    results = {**header, "args": {k: str(v) if isinstance(v, Path) else v
                                  for k, v in vars(args).items()}, "scores": {}}
    if args.resume and args.out.exists():
        results["scores"] = json.loads(args.out.read_text())["scores"]
    config = base_config(args)
    for bags in args.bags:
        for aggregate in aggregates:
            done = results["scores"].setdefault(bags, {}).setdefault(aggregate.text, {})
            todo = [(name, seed) for name in args.models
                    for seed in (args.seeds[:1] if name in DETERMINISTIC else args.seeds)
                    if str(seed) not in done.get(name, {})]
            if not todo:
                continue
            train = logged(source, kept, bags, aggregate.text)
            test = logged(source, held, bags, aggregate.text)
            for name, seed in todo:
                by_seed = done.setdefault(name, {})
                if not accepts(name, aggregate):
                    by_seed[str(seed)] = {"refused": True}
                    print(f"{bags:10s} {aggregate.text:16s} {name:13s} refused", flush=True)
                    continue
                configured = dataclasses.replace(config, bag_reward=aggregate.text)

                def save(scores, by_seed=by_seed, seed=seed):
                    by_seed[str(seed)] = scores
                    write(results, args.out)

                save(fit_and_score(name, configured, train, test, args, seed, save))
                report(f"{bags} {aggregate.text}", f"{name} seed {seed}", by_seed[str(seed)])
    write(results, args.out)


if __name__ == "__main__":
    main()
