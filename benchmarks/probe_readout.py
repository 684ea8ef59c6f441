"""Is training stable under a solved readout? (issue 5, RBTConfig.least_squares_readout)

Loads an rbt run's checkpoint (model, optimiser state and buffer), solves r̂'s readout on the
newest `readout_steps` settled steps as the run does, then takes `--rounds` training rounds of
`train_steps` gradient steps each with the readout frozen, at each learning rate of `--lr`, and
prints after each round the mean squared bag-sum error on 256 fixed windows drawn from the
buffer. The data do not grow here, so a rising error comes from the gradient steps alone.

    python benchmarks/probe_readout.py RUN_DIR [--lr 1e-3 3e-4] [--rounds 10] [--ridge R]
"""

import argparse
import dataclasses
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from rlbr.methods import rbt
from rlbr.train import checkpoint
from rlbr.train.config import build_method, from_saved


def bag_error(learner: rbt.RBTLearner, windows) -> float:
    """Mean squared Σ_B r̂ − R(B) over the target bags of `windows`."""
    reward = rbt.predict_windows(learner, windows)
    sums = np.asarray(rbt.bag_sums(jnp.asarray(reward), windows.mask, windows.bag_lo,
                                   windows.bag_hi))
    return float(np.mean(np.square(sums - windows.bag_reward)[windows.bag_mask]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--lr", type=float, nargs="+", default=[1e-3, 3e-4])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--ridge", type=float, default=None, help="readout_ridge (None: chosen)")
    args = parser.parse_args()
    _, state, buffer = checkpoint.load(args.run)
    config = from_saved(json.loads((args.run / "spec.json").read_text())["config"])
    config = dataclasses.replace(config, rbt=dataclasses.replace(
        config.rbt, least_squares_readout=True, readout_ridge=args.ridge))
    for lr in args.lr:
        method = build_method(config, buffer.obs.shape[1], buffer.action.shape[1])
        method.load_state_dict(state["method"])
        method._solve_readout(buffer)
        learner = method.learner.replace(config=dataclasses.replace(method.rbt, lr=lr))
        c, rng = learner.config, np.random.default_rng(0)
        probe = buffer.sample_windows(rng, 256, method.window)
        errors = [bag_error(learner, probe)]
        for _ in range(args.rounds):
            windows = buffer.sample_windows(rng, c.train_steps * c.batch_size, method.window)
            learner, _ = rbt.update(learner, rbt.as_batch(windows, (c.train_steps, c.batch_size)))
            errors.append(bag_error(learner, probe))
        print(f"lr {lr:g}: squared bag-sum error after the solve, then after each round of "
              f"{c.train_steps} steps: " + " ".join(f"{e:.1f}" for e in errors), flush=True)


if __name__ == "__main__":
    main()
