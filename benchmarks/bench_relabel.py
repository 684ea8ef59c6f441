"""RBT's amortised cost at 1M steps (issue 5): a training round, labelling the new steps and the
rolling refresh slice, per 1000 env steps, against the 1000 SAC updates of the same 1000 steps.

With the defaults (train_every 1000, refresh_steps 10,000) each 1000 env steps cost one round of
`train_steps` gradient steps, a relabel of the ~1000 new steps, and a refresh of 10,000 steps
(the whole buffer with refresh_steps None, as the paper profile). Synthetic 1000-step episodes
with bags of 100 (obs 17, act 6, as bench_buffer.py), and the readout solve's share
(rbt.least_squares_readout, on in the default profile: one solve over `readout_steps` steps every
so many rounds). Also times the full refresh (every live step relabelled at once). With
`--profile paper` it times what the issue asks of the published model, one gradient step and the
full relabel (a round is `train_steps` such steps); `--micro-batches 8` slices each step's windows
(rbt.micro_batches), without which that step asks for 18.5 GB.

    python benchmarks/bench_relabel.py [--capacity 1000000] [--repeats 3] [--profile paper]
        [--micro-batches 8] [--no-step-inputs] [--relabel-batch 64]
"""

import argparse
import dataclasses
import time

import jax
import numpy as np
from bench_buffer import add_steps

from rlbr.agents import sac
from rlbr.buffer import DeviceMirror, ReplayBuffer
from rlbr.train.config import TrainConfig, apply_profile, build_method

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
    parser.add_argument("--micro-batches", type=int, default=1, help="rbt.micro_batches")
    parser.add_argument("--step-inputs", action=argparse.BooleanOptionalAction,
                        help="rbt.step_inputs (default: the profile's)")
    parser.add_argument("--relabel-batch", type=int, help="rbt.relabel_batch (default: the profile's)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(args.capacity, OBS, ACT)
    for _ in range(args.capacity // 100_000):
        add_steps(buf, rng, 100_000)
    config = apply_profile(TrainConfig(), args.profile)
    rbt = dataclasses.replace(config.rbt, micro_batches=args.micro_batches,
                              step_inputs=config.rbt.step_inputs if args.step_inputs is None
                              else args.step_inputs,
                              relabel_batch=args.relabel_batch or config.rbt.relabel_batch)
    config = dataclasses.replace(config, bags="fixed:100", rbt=rbt)
    c = config.rbt
    method = build_method(config, OBS, ACT)
    refresh = buf.size if c.refresh_steps is None else c.refresh_steps
    lo = buf.settled - c.train_every

    per = "" if args.profile == "paper" else f", per {c.train_every} env steps"
    print(f"RBT {args.profile} ({c.layers}x{c.width}, window {method.window}, "
          f"{c.relabel_batch} windows per relabel pass, "
          f"{c.micro_batches} micro-batches) on a {buf.size:,}-step buffer{per} "
          f"(best of {args.repeats}):", flush=True)

    def timed(label: str, fn, repeats: int = args.repeats) -> float:
        """Times fn and prints the line at once, so that a run cut short still reports."""
        s = best_of(fn, repeats)
        print(f"  {label:46s} {1e3 * s:11.1f} ms", flush=True)
        return s

    def full_relabel() -> float:
        return timed(f"full relabel of the {buf.size:,}-step buffer (once)",
                     lambda: method._relabel(buf, buf.oldest, buf.settled), 1)

    timed(f"one gradient step ({c.batch_size} windows)", lambda: method.fit(buf, rng, 1))
    if args.profile == "paper":
        full_relabel()
        return
    total = timed(f"training round ({c.train_steps} x {c.batch_size} windows)",
                  lambda: method.fit(buf, rng, c.train_steps))
    total += timed(f"relabel new steps ({c.train_every})",
                   lambda: method._relabel(buf, lo, buf.settled))
    total += timed(f"refresh slice ({refresh:,} steps)",
                   lambda: method._relabel(buf, buf.oldest, buf.oldest + refresh))
    if c.least_squares_readout:  # at a full buffer a solve is due every `rounds` rounds
        rounds = min(c.readout_interval / c.train_steps,
                     c.readout_growth * c.readout_steps / c.train_every)
        total += timed(f"readout solve ({c.readout_steps:,} steps), once in {rounds:g} rounds",
                       lambda: method._solve_readout(buf)) / rounds
    mirror = DeviceMirror(buf)
    agent = sac.SAC.create(jax.random.PRNGKey(0), OBS, ACT, config.sac)
    sac_s = timed(f"SAC updates ({c.train_every}, batch {config.sac.batch_size})",
                  lambda: sac.update(agent, mirror.arrays, mirror.oldest, mirror.settled,
                                     mirror.capacity, c.train_every)[0])
    full_relabel()
    print(f"  RBT per {c.train_every} env steps {1e3 * total:.1f} ms = {total / sac_s:.2f}x the "
          f"SAC updates; the loop with RBT costs about {1 + total / sac_s:.2f}x the SAC updates "
          "alone")


if __name__ == "__main__":
    main()
