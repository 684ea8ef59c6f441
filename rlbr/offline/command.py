"""`rlbr redistribute DATA --method NAME --out OUT`: fit a method on logged bags, write r̂.

OUT is an .npz (`reward_hat` per step, `reward_std` where the method has one, `bag_sum_hat` per
bag in the order the bags were given: the bag's aggregate of r̂ under --bag-reward, its sum by
default; and `bag_start`, `bag_end`, `bag_reward` of the bags fitted on) or `minari:NEW_NAME`,
a new local Minari dataset: DATA's episodes with their rewards replaced by r̂. Data, OUT and
the method are all checked before fitting, so bad input writes nothing.
"""

from __future__ import annotations

import argparse
import io
import time
import warnings
from pathlib import Path

import numpy as np

from rlbr.bags import parse_bag_reward
from rlbr.errors import RlbrError
from rlbr.fileio import write_atomic
from rlbr.methods.diagnostics import pearson
from rlbr.offline.data import MINARI, LoggedData, load
from rlbr.offline.fit import (Prediction, check_exact, check_offline, check_redistributes, fit,
                              from_run, offline_config, offline_methods)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rlbr redistribute",
        description="Fit a reward-redistribution method on logged steps with bag rewards, "
                    "without an environment, and write its per-step reward r̂.")
    p.add_argument("data", metavar="DATA",
                   help="an .npz with per-step obs, actions, next_obs, terminated, truncated and "
                        "either rewards (cut into bags by --bags) or explicit bags bag_start, "
                        "bag_end (inclusive step indices), bag_reward; or minari:NAME, a locally "
                        "stored Minari dataset (its rewards cut by --bags)")
    p.add_argument("--bags", metavar="SPEC", help="bag protocol cutting the step rewards "
                   "(as rlbr train --bags); leave out for explicit bags")
    p.add_argument("--bag-reward", metavar="AGG",
                   help="what a bag's reward is of its step rewards, as rlbr train "
                        "--bag-reward: sum (default; with --from-run: the run's), mean, max, "
                        "min or discounted:G; cut bags are labelled with it, explicit ones read "
                        "as it")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--method", metavar="NAME",
                       help=f"one of {', '.join(offline_methods())}, or MODULE:NAME for a "
                            "method of your own that sets Method.redistributes")
    which.add_argument("--from-run", metavar="RUN_DIR",
                       help="instead of a new model, the reward model that a training run "
                            "learned online (its latest checkpoint), with the run's settings; "
                            "--steps fits it further on DATA (default 0: as the run left it)")
    p.add_argument("--out", required=True, metavar="OUT",
                   help="an .npz (reward_hat, reward_std where the method has one, bag_sum_hat)"
                        " or minari:NEW_NAME (a new local dataset with the rewards replaced)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing OUT .npz (by default it is refused, and kept)")
    p.add_argument("--steps", type=int, help="gradient steps (default 1000; 0 with --from-run)")
    p.add_argument("--seed", type=int, default=0, help="model, sampling and bag-cutting seed")
    p.add_argument("--exact-sum", action="store_true",
                   help="project r̂ so that each bag's aggregate of r̂ (its sum, under the "
                        "default --bag-reward) is exactly its reward: the least-squares "
                        "(minimum-norm) correction onto all bag constraints, a per-bag shift for "
                        "sums when bags do not overlap; refused for max and min")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a method setting as in rlbr train, e.g. rbt.lr=1e-3 (repeatable)")
    return p


def check_out(out: str, overwrite: bool = False) -> None:
    """Refuse an OUT that could not be written, or that exists (unless `overwrite`: an .npz
    only; a Minari dataset is never replaced), before anything is fitted."""
    if out.startswith(MINARI):
        from minari.dataset.minari_dataset import parse_dataset_id
        from minari.storage.local import list_local_datasets

        name = out[len(MINARI):]
        try:
            parse_dataset_id(name)
        except Exception as e:  # minari raises its own error types for a malformed id
            raise RlbrError(f"--out: {name!r} is not a Minari dataset id ({e})") from None
        if name in list_local_datasets():
            raise RlbrError(f"--out: a local Minari dataset {name!r} already exists")
        return
    path = Path(out)
    if path.suffix != ".npz":
        raise RlbrError(f"--out {out!r}: expected a path ending in .npz or minari:NEW_NAME")
    if not path.parent.is_dir():
        raise RlbrError(f"--out {out!r}: no directory {path.parent}")
    if path.exists() and not overwrite:
        raise RlbrError(f"--out {out!r} exists; pass --overwrite to replace it, or choose another")


def write_npz(out: Path, data: LoggedData, prediction: Prediction) -> None:
    arrays = {"reward_hat": prediction.reward_hat,
              "bag_sum_hat": data.in_input_order(prediction.bag_sum_hat),
              "bag_start": data.in_input_order(data.bag_start),
              "bag_end": data.in_input_order(data.bag_end),
              "bag_reward": data.in_input_order(data.bag_reward)}
    if prediction.reward_std is not None:
        arrays["reward_std"] = prediction.reward_std
    stream = io.BytesIO()
    np.savez(stream, **arrays)
    write_atomic(out, stream.getvalue())


def write_minari(name: str, data: LoggedData, reward: np.ndarray, method: str) -> None:
    """A new local Minari dataset: `data`'s episodes with rewards `reward`."""
    import gymnasium as gym
    from minari import create_dataset_from_buffers
    from minari.data_collector import EpisodeBuffer

    episodes = []
    for k, steps in enumerate(data.episodes()):
        episodes.append(EpisodeBuffer(
            id=k, observations=np.concatenate([data.obs[steps], data.next_obs[steps[-1:]]]),
            actions=data.actions[steps], rewards=reward[steps].astype(np.float64),
            terminations=data.terminated[steps], truncations=data.truncated[steps], infos={}))
    box = lambda d: gym.spaces.Box(-np.inf, np.inf, (d,), np.float32)
    with warnings.catch_warnings():  # minari asks for an env spec and metadata rlbr has not
        warnings.simplefilter("ignore", UserWarning)
        create_dataset_from_buffers(
            name, episodes, observation_space=box(data.obs.shape[1]),
            action_space=box(data.actions.shape[1]),
            algorithm_name=f"rlbr redistribute {method}",
            description=f"{data.source} with its rewards redistributed from bags by {method}")


def _trained(opts):
    """The run of --from-run, refused before any data is read when it cannot redistribute or
    when method settings are given (the run's are kept)."""
    from rlbr.train.trained import load_run

    if opts.set:
        raise RlbrError(f"--set {opts.set[0]}: --from-run keeps the run's settings")
    run = load_run(opts.from_run)
    try:
        check_redistributes(run.method)
    except RlbrError as e:
        raise RlbrError(f"--from-run: {e}") from None
    return run


def cmd_redistribute(args: list[str]) -> int:
    from rlbr.train.config import refuse_unread_section, with_assignment

    opts = parser().parse_args(args)
    if opts.steps is None:
        opts.steps = 1000 if opts.from_run is None else 0
    if opts.from_run is not None:
        run = _trained(opts)
        method, what = run.method.name, f"{run.method.name} of {run.directory}"
    else:
        try:
            check_offline(opts.method)
        except RlbrError as e:
            raise RlbrError(f"--method: {e}") from None
        config = offline_config()
        for item in opts.set:
            refuse_unread_section(opts.method, item.split(".", 1)[0], f"--set {item}")
            config = with_assignment(config, item)
        method = what = opts.method
    if opts.bag_reward is None:
        opts.bag_reward = "sum" if opts.from_run is None else run.method.bag_reward.text
    aggregate = parse_bag_reward(opts.bag_reward)
    if opts.from_run is None:
        from rlbr.train.loop import check_bag_reward

        check_bag_reward(aggregate.text, opts.method)
    if opts.exact_sum:
        check_exact(aggregate)
    check_out(opts.out, opts.overwrite)
    data = load(opts.data, opts.bags, opts.seed, aggregate)
    start = time.perf_counter()
    if opts.from_run is not None:
        model = from_run(run, data, steps=opts.steps, seed=opts.seed)
    else:
        model = fit(opts.method, data, steps=opts.steps, seed=opts.seed, config=config)
    prediction = model.predict(exact=opts.exact_sum)
    seconds = time.perf_counter() - start
    episodes = len(data.episodes())
    print(f"rlbr: fitted {what} on {data.num_steps} steps ({episodes} episodes), "
          f"{len(data.bag_start)} bags, {opts.steps} gradient steps in {seconds:.1f} s")
    if data.rewards is not None:
        print(f"rlbr: Pearson r of r̂ with the true step rewards: "
              f"{pearson(prediction.reward_hat, data.rewards):.4f}")
    error = np.abs(prediction.bag_sum_hat - data.bag_reward).mean()
    of = "sum" if aggregate.kind == "sum" else aggregate.text
    print(f"rlbr: mean |bag {of} of r̂ - bag reward|: {error:.4g}")
    if opts.out.startswith(MINARI):
        write_minari(opts.out[len(MINARI):], data, prediction.reward_hat, method)
    else:
        write_npz(Path(opts.out), data, prediction)
    print(f"rlbr: wrote {opts.out}")
    return 0
