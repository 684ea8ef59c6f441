"""The paper's figures from a per-task table (table.py) and an aggregate (aggregate.py): PNGs
readable at a glance.

- `curves-<env>.png`: learning curves, one panel per bag setting, mean and std band over seeds;
- `bag-length.png`: final return against the bag length, for fixed:L and traj runs;
- `ablation.png`: bars of the RBT variants (rbt, rbt-nobidir, rbt-nostate, rbt-none);
- `redistribution-<run>.png`: r̂ against the hidden step reward along one episode;
- with `--aggregate`, `aggregate-intervals.png` (IQM and mean of the normalised scores with 95%
  bootstrap intervals), `performance-profiles.png` (the fraction of runs above each normalised
  score, with bands) and `probability-of-improvement.png` (P(best > X) for the method of highest
  IQM, the oracle and the peer aside, against every other), drawn with rliable's plot_utils.

Where DIR holds several sweep outputs, each table's figures are prefixed with its output's name.

The redistribution plot reads `redistribution.npz` from a run directory, which a learned method
may write (at the end of a run, say) for one evaluation episode:
    step_reward  (T,)   the hidden step reward r_t of each episode step
    predicted    (T,)   the method's r̂_t for the same steps
    bags         (K, 3) each bag's start, end (inclusive episode steps) and reward R(B)
    env_step     ()     optional: the training step the model had reached
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rlbr.experiments.aggregate import Aggregate
from rlbr.experiments.runs import RunRecord
from rlbr.experiments.table import Table

RBT_VARIANTS = {"rbt": "full", "rbt-nobidir": "no bidirectional attention",
                "rbt-nostate": "no next-state prediction", "rbt-none": "neither"}


def _safe(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-." else "_" for ch in text)


def _colors(table: Table) -> dict[str, str]:
    """One colour per column, the same in every figure."""
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return {column: cycle[i % len(cycle)] for i, column in enumerate(table.columns)}


def _grid(n: int, width: float = 4.5, height: float = 3.4):
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_all(table: Table, out_dir: Path, prefix: str = "") -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    colors = _colors(table)
    return [*learning_curves(table, out_dir, colors, prefix),
            *bag_length(table, out_dir, colors, prefix), *ablation(table, out_dir, colors, prefix),
            *redistribution(table.records, out_dir)]


def _mean_curve(group: list[RunRecord]):
    """Mean and std over runs at the evaluation steps they all have."""
    curves = [r.curve for r in group if r.curve is not None]
    if not curves:
        return None
    steps = curves[0][0]
    for s, _ in curves[1:]:
        steps = np.intersect1d(steps, s)
    if not len(steps):
        return None
    values = np.stack([v[np.searchsorted(s, steps)] for s, v in curves])
    std = values.std(0, ddof=1) if len(curves) > 1 else np.zeros(len(steps))
    return steps, values.mean(0), std, len(curves)


def learning_curves(table: Table, out_dir: Path, colors: dict[str, str],
                    prefix: str = "") -> list[Path]:
    paths = []
    for env in dict.fromkeys(row[0] for row in table.rows):
        rows = [row for row in table.rows if row[0] == env]
        fig, axes = _grid(len(rows), width=4.5 if len(rows) > 1 else 6.5)  # room for the title
        for ax, row in zip(axes, rows):
            for column in table.columns:
                curve = _mean_curve(table.runs(row, column))
                if curve is None:
                    continue
                steps, mean, std, n = curve
                ax.plot(steps, mean, color=colors[column], label=f"{column} ({n} seed{'s' if n != 1 else ''})")
                ax.fill_between(steps, mean - std, mean + std, color=colors[column], alpha=0.2)
            ax.set_title(f"bags: {row[1]}")
            ax.set_xlabel("environment steps")
            ax.set_ylabel("evaluation return")
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize="small")
        fig.suptitle(f"{env}: learning curves (mean ± sample std over seeds)")
        paths.append(_save(fig, out_dir / f"{prefix}curves-{_safe(env)}.png"))
    return paths


def _bag_length(bags: str) -> float | None:
    """L of fixed:L; traj sorts last."""
    if bags == "traj":
        return math.inf
    if bags.startswith("fixed:") and bags[6:].isdigit():
        return int(bags[6:])
    return None


def bag_length(table: Table, out_dir: Path, colors: dict[str, str], prefix: str = "") -> list[Path]:
    envs = {}
    for env, bags in table.rows:
        if _bag_length(bags) is not None:
            envs.setdefault(env, []).append(bags)
    envs = {env: sorted(b, key=_bag_length) for env, b in envs.items() if len(b) >= 2}
    if not envs:
        return []
    fig, axes = _grid(len(envs))
    for ax, (env, settings) in zip(axes, envs.items()):
        x = np.arange(len(settings))
        for column in table.columns:
            cells = [table.cells.get(((env, b), column)) for b in settings]
            points = [(i, c.mean, np.nan_to_num(c.std)) for i, c in zip(x, cells)
                      if c is not None and c.scores]
            if points:
                i, mean, std = map(np.array, zip(*points))
                ax.errorbar(i, mean, yerr=std, marker="o", capsize=3, color=colors[column],
                            label=column)
        ax.set_xticks(x, [b.removeprefix("fixed:") for b in settings])
        ax.set_title(env)
        ax.set_xlabel("bag length (traj: one bag per episode)")
        ax.set_ylabel("final evaluation return")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize="small")
    fig.suptitle("Final return vs bag length (mean ± sample std over seeds)")
    return [_save(fig, out_dir / f"{prefix}bag-length.png")]


def ablation(table: Table, out_dir: Path, colors: dict[str, str], prefix: str = "") -> list[Path]:
    variants = [c for c in table.columns if table.column_method(c) in RBT_VARIANTS]
    rows = [row for row in table.rows
            if sum(bool(table.cells.get((row, c)) and table.cells[row, c].scores)
                   for c in variants) >= 2]
    if not rows:
        return []
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(rows) * len(variants) / 2), 4.0))
    width = 0.8 / len(variants)
    for k, column in enumerate(variants):
        cells = [table.cells.get((row, column)) for row in rows]
        points = [(i, c.mean, np.nan_to_num(c.std)) for i, c in enumerate(cells)
                  if c is not None and c.scores]
        if points:
            i, mean, std = map(np.array, zip(*points))
            ax.bar(i + (k - (len(variants) - 1) / 2) * width, mean, width, yerr=std, capsize=3,
                   color=colors[column],
                   label=f"{column}: {RBT_VARIANTS[table.column_method(column)]}")
    ax.set_xticks(np.arange(len(rows)), [f"{env}\n{bags}" for env, bags in rows])
    ax.set_ylabel("final evaluation return")
    ax.set_title("RBT ablation (mean ± sample std over seeds)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize="small")
    return [_save(fig, out_dir / f"{prefix}ablation.png")]


def redistribution(records: list[RunRecord], out_dir: Path) -> list[Path]:
    paths = []
    for record in records:
        source = record.dir / "redistribution.npz"
        if not source.exists():
            continue
        data = np.load(source)
        true, predicted = data["step_reward"], data["predicted"]
        fig, ax = plt.subplots(figsize=(12, 4))
        for k, (start, end, reward) in enumerate(np.asarray(data["bags"], dtype=float)):
            if k % 2 == 0:
                ax.axvspan(start - 0.5, end + 0.5, color="0.92", lw=0)
            ax.hlines(reward / (end - start + 1), start - 0.5, end + 0.5, color="0.45",
                      label="bag reward R(B)/|B|" if k == 0 else None)
        steps = np.arange(len(true))
        ax.plot(steps, true, color="black", lw=1, label="hidden step reward $r_t$")
        ax.plot(steps, predicted, color="tab:red", lw=1, label=r"predicted $\hat r_t$")
        c = record.config
        at = f" at step {int(data['env_step'])}" if "env_step" in data else ""
        ax.set_title(f"Reward redistribution: {record.label} on {c['env']}, bags {c['bags']}, "
                     f"seed {c['seed']}{at} (one episode; shading marks bags)")
        ax.set_xlabel("episode step")
        ax.set_ylabel("reward")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", loc="upper right")
        name = _safe(f"{c['env']}-{c['bags']}-{record.label}-seed{c['seed']}")
        paths.append(_save(fig, out_dir / f"redistribution-{name}.png"))
    return paths


# ------------------------------------------------------------------------------ the aggregate
def plot_aggregate(agg: Aggregate, out_dir: Path) -> list[Path]:
    """The aggregate's three figures (module docstring), drawn with rliable's plot_utils."""
    from rliable import plot_utils

    if not agg.methods:
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colors = {m: cycle[i % len(cycle)] for i, m in enumerate(agg.methods)}
    order = sorted(agg.methods, key=lambda m: agg.interval[m][0, 0])
    # a method scored on fewer tasks than the others is named so: its interval is not theirs
    label = {m: m if len(agg.method_tasks[m]) == len(agg.tasks)
             else f"{m} ({len(agg.method_tasks[m])} of {len(agg.tasks)} tasks)" for m in order}
    fig, axes = plot_utils.plot_interval_estimates(
        {label[m]: agg.interval[m][0] for m in agg.methods},
        {label[m]: agg.interval[m][1:] for m in agg.methods}, metric_names=["IQM", "Mean"],
        algorithms=[label[m] for m in order], colors={label[m]: colors[m] for m in order},
        xlabel="normalised score (1 = oracle)", subfigure_width=4.0, row_height=0.45)
    fig.suptitle(f"{len(agg.tasks)} tasks: 95% stratified bootstrap intervals "
                 f"({agg.reps} resamples)", y=1.12)
    paths = [_save_wide(fig, out_dir / "aggregate-intervals.png")]

    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_utils.plot_performance_profiles(agg.profiles, agg.taus, agg.profile_cis, ax=ax,
                                         colors=colors, xlabel=r"normalised score $\tau$",
                                         ylabel=r"fraction of runs with score $> \tau$")
    ax.axvline(1.0, color="0.5", lw=0.8, ls="--")
    ax.legend([plt.Line2D([0], [0], color=colors[m], lw=2) for m in agg.methods],
              [label[m] for m in agg.methods], fontsize="small", loc="upper right")
    ax.set_title("Performance profiles (95% bootstrap bands)")
    paths.append(_save(fig, out_dir / "performance-profiles.png"))

    best = ([m for m in order if m not in agg.references] or order)[-1]
    pairs = {f"{best},{m}": [agg.improvement[best, m][0]] for m in reversed(order)
             if (best, m) in agg.improvement}
    if pairs:
        cis = {p: agg.improvement[tuple(p.split(","))][1:].reshape(2, 1) for p in pairs}
        fig, ax = plt.subplots(figsize=(5.5, 0.5 * len(pairs) + 1.5))
        plot_utils.plot_probability_of_improvement(
            pairs, cis, ax=ax, colors=[colors[p.split(",")[1]] for p in pairs],
            xlabel=f"P({best} > Y)", left_ylabel="", right_ylabel="")
        ax.set_title(f"Probability of improvement of {best} over Y\n"
                     "(highest IQM, oracle and peer aside; 95% bootstrap intervals)", pad=12)
        paths.append(_save_wide(fig, out_dir / "probability-of-improvement.png"))
    return paths


def _save_wide(fig, path: Path) -> Path:
    """A figure whose labels reach past its axes (rliable's interval plot)."""
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
