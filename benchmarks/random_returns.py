"""Fill in `random_return` in the summary.json of finished runs made before the training loop
recorded it, with the loop's own computation (rlbr.train.loop.random_returns: a uniformly random
policy from the run's evaluation start states, one episode per evaluation env), so that
`rlbr report --aggregate` normalises every run of a task alike. Runs that already record it are
left alone; the value depends only on the run's env, seed and eval_episodes.

    python benchmarks/random_returns.py benchmarks/results/cpu-tables
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rlbr.train.loop import evaluation_envs, random_returns
from rlbr.train.rundir import write_json


def fill(summary_path: Path) -> float | None:
    """The run's random return, written into its summary.json if it lacked one; None for a run
    that is not finished or already records it."""
    summary = json.loads(summary_path.read_text())
    if summary.get("status") != "finished" or "random_return" in summary:
        return None
    config = json.loads((summary_path.parent / "spec.json").read_text())["config"]
    envs = evaluation_envs(config["env"], config["seed"], config["eval_episodes"])
    summary["random_return"] = float(np.mean(random_returns(envs, config["seed"])))
    for env in envs:
        env.close()
    write_json(summary_path, summary)
    return summary["random_return"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+", type=Path, help="folders searched for summary.json")
    args = parser.parse_args()
    for folder in args.dirs:
        for path in sorted(folder.rglob("summary.json")):
            value = fill(path)
            if value is not None:
                print(f"{path.parent}: random_return {value:.2f}", flush=True)


if __name__ == "__main__":
    main()
