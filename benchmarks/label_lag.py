"""How far the labels SAC trains on lag the reward model, from a run's checkpoint.

A learned method that writes its r̂ into the buffer (rbt and its ablations) relabels old steps
only when its rolling refresh comes by, so SAC trains on labels of older models. This prints the
Pearson r with the hidden step reward of the stored labels and of the checkpointed model's r̂
over every live settled step, in ten slices by age, with their mean absolute errors; for a
method that computes r̂ on the fly (rrd) only the model's.
Usage: python benchmarks/label_lag.py RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rlbr.methods.diagnostics import pearson
from rlbr.methods.rbt import RBT
from rlbr.train import checkpoint
from rlbr.train.config import build_method, from_saved


def label_lag(run: Path, slices: int = 10) -> dict:
    config = from_saved(json.loads((run / "spec.json").read_text())["config"])
    _, state, buffer = checkpoint.load(run)
    method = build_method(config, buffer.obs_dim, buffer.act_dim)
    method.load_state_dict(state["method"])
    idx = np.arange(buffer.oldest, buffer.settled)
    rows = buffer.rows(idx)
    truth, model = buffer.step_reward[rows], method.predict(buffer, buffer.oldest, buffer.settled)
    stored = buffer.reward[rows] if isinstance(method, RBT) else None  # rrd writes none
    out = {"run": str(run), "method": config.method, "steps": len(idx), "slices": []}
    for part in [slice(None)] + [slice(k * len(idx) // slices, (k + 1) * len(idx) // slices)
                                 for k in range(slices)]:
        row = {"from": int(idx[part][0]), "to": int(idx[part][-1]),
               "true_mean": round(float(truth[part].mean()), 4),
               "model_r": round(pearson(model[part], truth[part]), 3),
               "model_abs_error": round(float(np.abs(model[part] - truth[part]).mean()), 4)}
        if stored is not None:
            row["stored_r"] = round(pearson(stored[part], truth[part]), 3)
            row["stored_model_r"] = round(pearson(stored[part], model[part]), 3)
            row["stored_abs_error"] = round(float(np.abs(stored[part] - truth[part]).mean()), 4)
        out["slices"].append(row)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="run directories with a checkpoint")
    for run in parser.parse_args().runs:
        print(json.dumps(label_lag(run)))


if __name__ == "__main__":
    main()
