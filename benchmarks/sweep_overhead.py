"""What the sweep machinery costs beside the runs (issue 4): one small grid run with
`rlbr sweep --max-parallel 1` and again with 2; for each, the grid's wall time against the sum
of its runs' own wall times (summary.json `wall_s`, the training loop alone) and the per-run
start-up cost (each run's process wall time minus its own: Python and JAX import, env and
network construction, compilation), as `rlbr sweep` itself reports them.

    python benchmarks/sweep_overhead.py [--steps 2000] [--out /tmp/sweep-overhead]
"""

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

SPEC = """name: overhead
envs: [Pendulum-v1]
bags: [fixed:20]
methods: [oracle, sac, uniform, ircr]
seeds: [0]
steps: {steps}
overrides:
  start_steps: 500
  eval_every: {steps}
  eval_episodes: 2
  sac: {{hidden_dims: [64, 64]}}
"""


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=Path("/tmp/sweep-overhead"))
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    spec = args.out / "overhead.yaml"
    spec.write_text(SPEC.format(steps=args.steps))
    for parallel in (1, 2):
        out = args.out / f"parallel{parallel}"
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "rlbr.cli", "sweep", str(spec), "--out",
                               str(out), "--max-parallel", str(parallel)],
                              check=True, capture_output=True, text=True)
        timing = [line.strip() for line in done.stderr.splitlines() if "timing:" in line]
        print(f"--max-parallel {parallel} ({time.perf_counter() - start:.1f} s with the sweep's "
              f"own start-up): {timing[-1]}")

if __name__ == "__main__":
    main()
