"""RBT's amortised cost at 1M steps (issue 5): a training round, labelling the new steps and the
rolling refresh slice, per 1000 env steps, against the 1000 SAC updates of the same 1000 steps.

With the defaults (train_every 1000, refresh_steps 10,000) each 1000 env steps cost one round of
`train_steps` gradient steps, a relabel of the ~1000 new steps, and a refresh of 10,000 steps
(the whole buffer with refresh_steps None, as the paper profile). Synthetic 1000-step episodes with bags
of 100 (obs 17, act 6, as bench_buffer.py). Also times the full refresh (every live step
relabelled at once) and, with `--profile paper`, one gradient step of the published model.

    python benchmarks/bench_relabel.py [--capacity 1000000] [--repeats 3] [--profile paper]
"""

import argparse
import dataclasses
import time

import jax
import numpy as np
from bench_buffer import add_steps

from rlbr.agents import sac
from rlbr.buffer import DeviceMirror, ReplayBuffer
from rlbr.methods.rbt import RBT
from rlbr.train.config import TrainConfig, apply_profile

OBS, ACT = 17, 6


def best_of(fn, repeats: int) -> float:
    """Least-disturbed wall time of fn() in seconds (after one warm-up call for compilation)."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--capacity", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile", choices=("default", "paper"), default="default")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(args.capacity, OBS, ACT)
    for _ in range(args.capacity // 100_000):
        add_steps(buf, rng, 100_000)
    config = dataclasses.replace(apply_profile(TrainConfig(), args.profile), bags="fixed:100")
    c = config.rbt
    method = RBT(config, OBS, ACT)
    refresh = buf.size if c.refresh_steps is None else c.refresh_steps
    lo = buf.settled - c.train_every

    step_s = best_of(lambda: method.fit(buf, rng, 1), args.repeats)
    round_s = best_of(lambda: method.fit(buf, rng, c.train_steps), args.repeats)
    fresh_s = best_of(lambda: method._relabel(buf, lo, buf.settled), args.repeats)
    refresh_s = best_of(lambda: method._relabel(buf, buf.oldest, buf.oldest + refresh), args.repeats)
    mirror = DeviceMirror(buf)
    agent = sac.SAC.create(jax.random.PRNGKey(0), OBS, ACT, config.sac)
    sac_s = best_of(lambda: sac.update(agent, mirror.arrays, mirror.oldest, mirror.settled,
                                       mirror.capacity, c.train_every)[0], args.repeats)
    full_s = best_of(lambda: method._relabel(buf, buf.oldest, buf.settled), 1)
    total = round_s + fresh_s + refresh_s
    print(f"RBT {args.profile} ({c.layers}x{c.width}, window {method.window}) on a {buf.size:,}-step "
          f"buffer, per {c.train_every} env steps (best of {args.repeats}):")
    for label, s in [("one gradient step", step_s),
                     (f"training round ({c.train_steps} x {c.batch_size} windows)", round_s),
                     (f"relabel new steps ({c.train_every})", fresh_s),
                     (f"refresh slice ({refresh:,} steps)", refresh_s),
                     ("RBT total", total),
                     (f"SAC updates ({c.train_every}, batch {config.sac.batch_size})", sac_s)]:
        print(f"  {label:42s} {1e3 * s:9.1f} ms")
    print(f"  full relabel of the {buf.size:,}-step buffer (once) {full_s:9.2f} s")
    print(f"  RBT / SAC updates: {total / sac_s:.2f}x; the loop with RBT costs about "
          f"{1 + total / sac_s:.2f}x the SAC updates alone")


if __name__ == "__main__":
    main()
