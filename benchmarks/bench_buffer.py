"""Replay buffer timings on a full 1M-step buffer (obs 17, act 6; 1000-step episodes, bags of 100).

Times sample_windows(batch=64, length=100), tile_windows over 100k steps, device-mirror syncs, and
a full save vs an incremental one after 5k new steps (plus a verified load).

    python benchmarks/bench_buffer.py [--capacity 1000000]
"""

import argparse
import tempfile
import time

import numpy as np

from rlbr.buffer import DeviceMirror, ReplayBuffer

OBS, ACT, EPISODE, BAG = 17, 6, 1000, 100


def add_steps(buf: ReplayBuffer, rng: np.random.Generator, n: int) -> None:
    """Append n steps of 1000-step episodes with bags of 100, settled, in one vectorised batch."""
    idx = np.arange(buf.total, buf.total + n)
    step = (idx % EPISODE).astype(np.int32)
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    action = rng.uniform(-1, 1, (n, ACT)).astype(np.float32)
    buf.add_batch(obs, action, np.roll(obs, -1, axis=0), rng.normal(size=n).astype(np.float32),
                  step == EPISODE - 1, np.zeros(n, bool), idx // EPISODE, step)
    for start in idx[idx % BAG == 0]:
        buf.add_bag(start, start + BAG - 1, 1.0)
    buf.mark_settled(buf.total)


def timed(fn, repeats: int) -> float:
    """Median wall time of fn() in milliseconds."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--capacity", type=int, default=1_000_000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(args.capacity, OBS, ACT)
    t = time.perf_counter()
    for _ in range(args.capacity // 100_000):
        add_steps(buf, rng, 100_000)
    print(f"fill {buf.size:,} steps, {buf.num_bags:,} bags: {time.perf_counter() - t:.2f} s")

    ms = timed(lambda: buf.sample_windows(rng, 64, 100), 500)
    print(f"sample_windows(64, 100): {ms:.3f} ms (median of 500)")
    print(f"tile_windows over 100k steps, length 100: "
          f"{timed(lambda: buf.tile_windows(buf.oldest, buf.oldest + 100_000, 100), 10):.1f} ms")
    print(f"sample_transitions(256): {timed(lambda: buf.sample_transitions(rng, 256), 500):.3f} ms")

    t = time.perf_counter()
    mirror = DeviceMirror(buf)
    mirror.obs.block_until_ready()
    print(f"DeviceMirror of {buf.size:,} rows: {time.perf_counter() - t:.2f} s (with compiling)")

    def sync_after(n_new: int, n_rewards: int) -> float:
        add_steps(buf, rng, n_new)
        buf.write_rewards(np.arange(buf.total - n_rewards, buf.total), np.ones(n_rewards))
        t = time.perf_counter()
        mirror.sync(buf)
        mirror.reward.block_until_ready()
        return 1e3 * (time.perf_counter() - t)

    for n_new, n_rewards in [(1000, 1000), (1000, buf.size)]:
        sync_after(n_new, n_rewards)  # compile
        ms = np.median([sync_after(n_new, n_rewards) for _ in range(10)])
        print(f"mirror sync of {n_new} new rows and {n_rewards:,} rewritten rewards: {ms:.2f} ms")

    with tempfile.TemporaryDirectory() as directory:
        t = time.perf_counter()
        buf.save(directory)
        print(f"save, full: {time.perf_counter() - t:.2f} s")
        times = []
        for _ in range(3):
            add_steps(buf, rng, 5000)
            t = time.perf_counter()
            buf.save(directory)
            times.append(time.perf_counter() - t)
        print(f"save, incremental after 5k new steps: {1e3 * np.median(times):.0f} ms (median of 3)")
        t = time.perf_counter()
        ReplayBuffer.load(directory)
        print(f"load (verified): {time.perf_counter() - t:.2f} s")


if __name__ == "__main__":
    main()
