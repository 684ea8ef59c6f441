"""Does a reward model learned online carry over to logged steps of other behaviour?

For each env, the r̂ model of each given method's training run (its final checkpoint, applied
through rlbr.offline.from_run as `rlbr redistribute --from-run` applies it, with no further
fitting) is scored on the complete episodes of every run's replay buffer under ROOT: each buffer
is one method's behaviour (5000 random steps, then its own learning policy), re-cut into bags of
the runs' protocol from the hidden step rewards (benchmarks/reward_recovery.py's `logged`). Score:
Pearson r of r̂ with the hidden step reward over all those steps, beside uniform's R(B)/|B| on the
same bags. A model scored on its own run's buffer is scored on the steps it was trained on (the
diagonal); every other buffer is behaviour it never saw. With `--further N`, on the buffers named
by `--further-buffers`, each model is also fitted N more gradient steps on those bags
(`from_run(..., steps=N)`, `rlbr redistribute --from-run --steps N`), beside a new model of the
same method fitted N steps from scratch (rlbr.offline.fit), scored on the same steps.

    python benchmarks/transfer_recovery.py benchmarks/results/cpu-tables/table-a \
        --env HalfCheetah-v5 Walker2d-v5 --models rbt rrd --out results.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from reward_recovery import git_sha, logged  # noqa: E402  (the benchmark next to this one)

import rlbr.offline as offline  # noqa: E402
from rlbr.methods.diagnostics import complete_episodes, pearson  # noqa: E402
from rlbr.train import checkpoint  # noqa: E402


def runs_of(root: Path, env: str, bags: str, seed: int) -> dict[str, Path]:
    """Every run of `env` and `bags` at `seed` under root that kept its checkpoint, by method."""
    base = root / env / bags.replace(":", "_")
    return {d.parent.name: d for d in sorted(base.glob(f"*/seed{seed}"))
            if checkpoint.exists(d)}


def behaviour(run: Path, bags: str) -> offline.LoggedData:
    """The complete episodes of the run's replay buffer as logged data, cut into `bags`."""
    _, _, source = checkpoint.load(run)
    episodes = [np.arange(s, e + 1) for s, e in zip(*complete_episodes(source))]
    return logged(source, episodes, bags)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path, help="a sweep output: ROOT/<env>/<bags>/<method>/seed<k>")
    p.add_argument("--env", nargs="+", required=True)
    p.add_argument("--bags", default="narrow", help="the runs' protocol (default narrow)")
    p.add_argument("--models", nargs="+", default=["rbt", "rrd"],
                   help="methods whose learned r̂ is applied (default rbt rrd)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--further", type=int, default=0, metavar="N",
                   help="also fit each model N more steps on --further-buffers, and a new one N")
    p.add_argument("--further-buffers", nargs="*", default=[], metavar="METHOD")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    results = {"git_sha": git_sha(), "further": a.further, "machine": platform.node(),
               "cpu": platform.processor() or platform.machine(), "jax": jax.__version__,
               "bags": a.bags, "seed": a.seed, "envs": {}}
    for env in a.env:
        runs = runs_of(a.root, env, a.bags, a.seed)
        models = {m: runs[m] for m in a.models if m in runs}
        table = {}
        for name, run in runs.items():
            data = behaviour(run, a.bags)
            row = {"steps": data.num_steps, "episodes": len(data.episodes()),
                   "uniform": pearson(offline.fit("uniform", data, steps=0).predict().reward_hat,
                                      data.rewards)}
            for model, trained in models.items():
                start = time.perf_counter()  # loaded afresh: the model is set on these data
                r_hat = offline.from_run(trained, data).predict().reward_hat
                row[model] = pearson(r_hat, data.rewards)
                row[f"{model}_s"] = time.perf_counter() - start
                if a.further and name in a.further_buffers:
                    tuned = offline.from_run(trained, data, steps=a.further, seed=a.seed)
                    row[f"{model}_further"] = pearson(tuned.predict().reward_hat, data.rewards)
                    new = offline.fit(model, data, steps=a.further, seed=a.seed)
                    row[f"{model}_new"] = pearson(new.predict().reward_hat, data.rewards)
            table[name] = row
            print(env, name, {k: round(v, 4) if isinstance(v, float) else v
                              for k, v in row.items()}, flush=True)
        results["envs"][env] = table
        a.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
