"""What do block and chunked causal attention save in rbt's gradient step?

Times rbt's jitted update (20 gradient steps a call, its default model) with dense attention
(`attention_chunk=0`, no tile list), with chunked causal attention (RBTConfig.attention_chunk,
the default on rows of over 512 tokens without a tile list) and with block attention forced on
(RBTConfig.attention_tile, whatever BLOCK_BELOW would choose), on the same batches in one
process, for three layouts:

- `packed`: the rows rlbr.offline packs for the generated log of benchmarks/offline_fit.py
  (48k steps, episodes of 20-996 steps, fixed:1000 bags: 2 rows of 1000 steps a step);
- `episodes`: 16 windows alone of whole 1000-step episodes (`traj` bags on DeepMind Control);
- `short`: 16 windows alone of 100 steps (fixed:100 bags), where dense attention is kept
  (its rows are one chunk: `chunked` is dense there).

    taskset -c 0 python benchmarks/rbt_attention.py --out benchmarks/results/offline/attention.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import numpy as np
from offline_fit import generate

from rlbr import offline
from rlbr.methods.rbt.learner import as_batch, update, with_pairs

STEPS = 20


def layout(name: str, seed: int):
    """(method, buffer, windows of STEPS x rows) of one layout."""
    if name == "packed":
        arrays = generate(48_000, 0.5, seed)
        bags = "fixed:1000"
    else:
        length = 1000 if name == "episodes" else 100
        arrays = generate(40 * length, 0.0, seed)
        n = len(arrays["rewards"])
        arrays["truncated"] = (np.arange(n) % length) == length - 1
        arrays["terminated"] = np.zeros(n, bool)
        bags = "traj" if name == "episodes" else "fixed:100"
    arrays.pop("lengths")
    model = offline.fit("rbt", offline.logged_data(**arrays, bags=bags, seed=seed), steps=0,
                        seed=seed, config=offline.offline_config())
    method, buffer, rng = model.method, model.buffer, np.random.default_rng(seed)
    method._fit_window(buffer)
    rows = method._pack_rows(buffer)
    if rows is None:
        rows = method.rbt.batch_size
        windows = buffer.sample_windows(rng, STEPS * rows, method.window)
    else:
        windows = buffer.pack_windows(rng, STEPS * rows, method.window)
    return method, windows, rows


def seconds_per_step(learner, batch, repeats: int) -> tuple[float, float]:
    """(first call with its compilation, best of `repeats` calls) in seconds a gradient step."""
    t = time.perf_counter()
    jax.block_until_ready(update(learner, batch))
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(update(learner, batch))
        best = min(best, time.perf_counter() - t)
    return first, best / STEPS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", nargs="+", default=["packed", "episodes", "short"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="results JSON")
    args = parser.parse_args()
    results = {"args": vars(args), "machine": platform.node(), "processor": platform.processor()}
    for name in args.layouts:
        method, windows, rows = layout(name, args.seed)
        config = method.rbt
        dense = as_batch(windows, (STEPS, rows))
        block = with_pairs(dense, config, force=True)
        chosen = "pairs" in as_batch(windows, (STEPS, rows), config)
        row = {"rows": rows, "window": method.window, "real": round(float(windows.mask.mean()), 3),
               "tiles_listed": int(block["pairs"].shape[1]),
               "tiles_open": round(float(block["pairs"][..., 3].sum(-1).mean()), 1),
               "dense_tiles": rows * (-(-2 * method.window // config.attention_tile)) ** 2,
               "default_uses_block": chosen}
        learner = method.learner
        dense_learner = learner.replace(model=learner.model.clone(attention_chunk=0))
        for label, model, batch in (("dense", dense_learner, dense), ("chunked", learner, dense),
                                    ("block", learner, block)):
            first, per_step = seconds_per_step(model, batch, args.repeats)
            row[f"{label}_first_call_s"] = round(first, 2)
            row[f"{label}_s_per_step"] = round(per_step, 4)
        for label in ("chunked", "block"):
            row[f"{label}_speedup"] = round(row["dense_s_per_step"] / row[f"{label}_s_per_step"], 2)
        results[name] = row
        print(name, json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
