"""`rlbr report --aggregate`: every method across tasks, with the statistics of Agarwal et al.
(2021, "Deep RL at the edge of the statistical precipice"), computed by the `rliable` package.

A task is one row of a per-task table: (sweep output, env, bags). Each run's score is divided by
the task's reference: `(score - random) / (oracle - random)`, with `oracle` the mean score of the
task's `oracle` runs (SAC on the true dense reward; a row of another bag reward than the sum
takes the oracle of its env and bags under sums, as the oracle reads no bags) and `random` a
random policy's return where the task's runs record one (`random_return` in summary.json), else
0, so that the score is
`score / oracle`. A task without finished oracle runs, or whose oracle mean is not above its
random return (a ratio that would reverse the order), is left out and named in the notes.

For each method, over the seeds it finished on every one of its tasks: the IQM and the mean of the
normalised scores with 95% stratified bootstrap confidence intervals (percentile method, seeds
resampled within each task), the performance profile (the fraction of runs whose score exceeds
tau, with its bootstrap band), and for every pair of methods the probability of improvement
P(X > Y) (the Mann-Whitney U statistic per task, averaged over the tasks both have);
P(Y > X) = 1 - P(X > Y). Its independent stratified bootstrap interval is computed for the pairs
of the best method (highest IQM, the oracle and the peer aside): scipy's Mann-Whitney test costs
about a millisecond a task, so intervals of every pair would take many minutes. The bootstrap
draws from numpy's global generator, which rliable uses: it is seeded with SEED before each
estimate, so the report is the same on every call.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools

import numpy as np

from rlbr.experiments.runs import PEER
from rlbr.experiments.table import Table, tex

SEED = 0
REPS = 2000
TAUS = (0.25, 0.5, 0.75, 1.0)
"""The thresholds of the performance profile shown in the table (the figure draws all of it)."""


@dataclasses.dataclass
class Aggregate:
    tasks: list[tuple[str, str, str]]
    """(group, env, bags) of every task in the aggregate."""
    scores: dict[str, np.ndarray]
    """Method -> normalised scores, (seeds, the method's tasks)."""
    method_tasks: dict[str, list[int]]
    """Method -> indices into `tasks` of the columns of its scores."""
    left_out: list[str]
    random_recorded: bool
    reps: int
    references: set[str] = dataclasses.field(default_factory=set)
    """The methods that are references rather than contenders: the oracle and the peer."""
    interval: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    """Method -> [[IQM, mean], [lower, upper] x 2] as (3, 2): point, lower, upper."""
    taus: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    profiles: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    profile_cis: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    best: str = ""
    """The method of highest IQM, the references aside (unless there is nothing else)."""
    improvement: dict[tuple[str, str], np.ndarray] = dataclasses.field(default_factory=dict)
    """(X, Y) -> (point, lower, upper) of P(X > Y), for every ordered pair sharing a task; the
    interval (nan elsewhere) for the pairs of the best method."""

    @property
    def methods(self) -> list[str]:
        return list(self.scores)


def _oracles(table: Table, row: tuple[str, str]) -> list[str]:
    return [c for c in table.columns if table.column_method(c) == "oracle"
            and (row, c) in table.cells and table.cells[row, c].scores]


def _sum_row(table: Table, row: tuple[str, str]) -> tuple[str, str] | None:
    """The row of the same env and bags under sums, for a row of another bag reward."""
    bags = {r.config["bags"] for r in table.records if r.row == row}
    base = (row[0], bags.pop()) if len(bags) == 1 else None
    return base if base != row and base in table.rows else None


def normalise(tables: list[Table]) -> Aggregate:
    """Normalised scores of every method on every task with a reference (module docstring)."""
    tasks, per_method, left_out, random_recorded, references = [], {}, [], False, set()
    for table in tables:
        for row in table.rows:
            name = f"{row[0]} {row[1]}" + (f" ({table.group})" if table.group else "")
            oracle_row, oracles = row, _oracles(table, row)
            base = _sum_row(table, row)
            if not oracles and base is not None:  # the oracle reads no bags: the sums' serves
                oracle_row, oracles = base, _oracles(table, base)
            if len(oracles) != 1:
                why = "several oracle settings" if oracles else "no finished oracle run"
                left_out.append(f"{name}: {why}")
                continue
            randoms = [r.random_return for r in table.records
                       if r.row == row and r.random_return is not None]
            random = float(np.mean(randoms)) if randoms else 0.0
            random_recorded |= bool(randoms)
            oracle = table.cells[oracle_row, oracles[0]].mean
            if oracle <= random:
                left_out.append(f"{name}: oracle mean {oracle:.2f} not above the random return "
                                f"{random:.2f}")
                continue
            tasks.append((table.group, *row))
            for column in table.columns:
                cell = table.cells.get((row, column))
                if cell is not None and cell.scores:
                    if table.column_method(column) in ("oracle", PEER):
                        references.add(column)
                    per_method.setdefault(column, {})[len(tasks) - 1] = {
                        seed: (score - random) / (oracle - random)
                        for seed, score in cell.scores.items()}
    scores, method_tasks = {}, {}
    for method, by_task in per_method.items():
        seeds = sorted(set.intersection(*(set(s) for s in by_task.values())))
        if not seeds:
            left_out.append(f"{method}: no seed finished on all of its tasks")
            continue
        method_tasks[method] = sorted(by_task)
        scores[method] = np.array([[by_task[t][s] for t in method_tasks[method]] for s in seeds])
    return Aggregate(tasks, scores, method_tasks, left_out, random_recorded, REPS, references)


def estimate(aggregate: Aggregate, reps: int = REPS) -> Aggregate:
    """IQM, mean, performance profiles and probabilities of improvement, with rliable's
    stratified bootstrap intervals (module docstring)."""
    from rliable import library, metrics

    aggregate.reps = reps
    iqm_and_mean = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])  # noqa: E731
    for method, scores in aggregate.scores.items():
        np.random.seed(SEED)
        point, ci = library.get_interval_estimates({method: scores}, iqm_and_mean, reps=reps)
        aggregate.interval[method] = np.vstack([point[method], ci[method]])
    every = np.concatenate([s.ravel() for s in aggregate.scores.values()] or [np.zeros(1)])
    low, high = min(0.0, np.floor(every.min() * 4) / 4), max(1.5, np.ceil(every.max() * 4) / 4)
    aggregate.taus = np.round(np.arange(low, high + 1e-9, 0.05), 6)
    for method, scores in aggregate.scores.items():
        np.random.seed(SEED)
        profile, ci = library.create_performance_profile({method: scores}, aggregate.taus,
                                                         reps=reps)
        aggregate.profiles[method], aggregate.profile_cis[method] = profile[method], ci[method]
    contenders = ([m for m in aggregate.methods if m not in aggregate.references]
                  or aggregate.methods)
    aggregate.best = max(contenders, key=lambda m: aggregate.interval[m][0, 0], default="")
    for x, y in itertools.combinations(aggregate.methods, 2):
        common = sorted(set(aggregate.method_tasks[x]) & set(aggregate.method_tasks[y]))
        if not common:
            continue
        def pick(m: str) -> np.ndarray:
            return aggregate.scores[m][:, [aggregate.method_tasks[m].index(t) for t in common]]

        p = float(metrics.probability_of_improvement(pick(x), pick(y)))
        lower = upper = np.nan
        if aggregate.best in (x, y):
            np.random.seed(SEED)
            _, ci = library.get_interval_estimates(
                {"xy": [pick(x), pick(y)]},
                lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=reps)
            lower, upper = ci["xy"][:, 0]
        aggregate.improvement[x, y] = np.array([p, lower, upper])
        aggregate.improvement[y, x] = np.array([1 - p, 1 - upper, 1 - lower])
    return aggregate


def aggregate(tables: list[Table], reps: int = REPS) -> Aggregate:
    return estimate(normalise(tables), reps)


# ------------------------------------------------------------------------------------ output
def _interval(values) -> str:
    if np.isnan(values[1]):
        return f"{values[0]:.2f}"
    return f"{values[0]:.2f} [{values[1]:.2f}, {values[2]:.2f}]"


def _profile_at(agg: Aggregate, method: str, tau: float) -> np.ndarray:
    i = int(np.argmin(np.abs(agg.taus - tau)))
    return np.array([agg.profiles[method][i], *agg.profile_cis[method][:, i]])


def notes(agg: Aggregate) -> list[str]:
    reference = ("(score − random) / (oracle − random), with the random policy's return recorded "
                 "by the runs (0 where a task's runs record none)" if agg.random_recorded else
                 "score / oracle: no run records a random policy's return, so it counts as 0")
    lines = [f"Scores normalised per task by the mean return of its oracle runs (SAC on the true "
             f"dense reward): {reference}. 1 is the oracle's level.",
             f"{len(agg.tasks)} tasks. IQM (interquartile mean) and mean over runs and tasks, "
             f"each with a 95% stratified bootstrap confidence interval (rliable, percentile "
             f"method, {agg.reps} resamples of the seeds within each task, numpy seed {SEED}); "
             f"runs: the seeds that finished every task of the method, times its tasks. "
             f"P(score > τ): the performance profile at τ, the fraction of runs above it.",
             "P(X > Y): the probability that a run of X scores above a run of Y on the same task "
             "(Mann-Whitney U over seeds, averaged over the tasks both have); in the pairs of "
             f"{agg.best} (the highest IQM other than the oracle's and the peer's, where there is "
             "one) with its 95% stratified bootstrap interval (same resamples and seed): an "
             "interval that excludes 0.5 says the two differ."]
    if agg.left_out:
        lines.append("Left out: " + "; ".join(agg.left_out) + ".")
    return lines


def _rows(agg: Aggregate) -> tuple[list[str], list[list[str]]]:
    header = ["method", "tasks", "runs", "IQM [95% CI]", "mean [95% CI]",
              *(f"P(score > {tau:g})" for tau in TAUS)]
    rows = [[m, str(len(agg.method_tasks[m])), str(agg.scores[m].size),
             _interval(agg.interval[m][:, 0]), _interval(agg.interval[m][:, 1]),
             *(_interval(_profile_at(agg, m, tau)) for tau in TAUS)] for m in agg.methods]
    return header, rows


def _improvement_rows(agg: Aggregate) -> tuple[list[str], list[list[str]]]:
    header = ["P(row > column)", *agg.methods]
    rows = [[x, *(_interval(agg.improvement[x, y]) if (x, y) in agg.improvement else ""
                  for y in agg.methods)] for x in agg.methods]
    return header, rows


def _md(header, rows) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows)]


def _nothing(agg: Aggregate) -> str:
    return ("Aggregate over tasks: no task to aggregate, since every task was left out ("
            + "; ".join(agg.left_out) + ").")


def to_markdown(agg: Aggregate) -> str:
    if not agg.tasks:
        return _nothing(agg) + "\n"
    out = ["**Aggregate over tasks (normalised scores).**", "", *_md(*_rows(agg)), "",
           "**Probability of improvement.**", "", *_md(*_improvement_rows(agg)), "", *notes(agg)]
    return "\n".join(out) + "\n"


def _tex_table(caption: str, header, rows) -> list[str]:
    return [r"\begin{table}[t]", r"\centering", rf"\caption{{{tex(caption)}}}",
            r"\begin{tabular}{l" + "r" * (len(header) - 1) + "}", r"\toprule",
            " & ".join(tex(h) for h in header) + r" \\", r"\midrule",
            *(" & ".join(tex(c) for c in r) + r" \\" for r in rows),
            r"\bottomrule", r"\end{tabular}", r"\end{table}"]


def to_latex(agg: Aggregate) -> str:
    if not agg.tasks:
        return f"% {tex(_nothing(agg))}\n"
    text = " ".join(notes(agg))
    out = [*_tex_table(f"Aggregate over tasks (normalised scores). {text}", *_rows(agg)),
           *_tex_table("Probability of improvement P(row > column), with 95% bootstrap intervals.",
                       *_improvement_rows(agg))]
    return "\n".join(out) + "\n"


def _num(value: float) -> str:
    return "" if np.isnan(value) else f"{value:.6g}"


def to_csv(agg: Aggregate) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["statistic", "method", "other", "estimate", "lower", "upper", "tasks", "runs"])
    for m in agg.methods:
        size = (len(agg.method_tasks[m]), agg.scores[m].size)
        for k, name in enumerate(("iqm", "mean")):
            writer.writerow([name, m, "", *map(_num, agg.interval[m][:, k]), *size])
        for tau in TAUS:
            writer.writerow([f"profile>{tau:g}", m, "", *map(_num, _profile_at(agg, m, tau)),
                             *size])
    for (x, y), values in agg.improvement.items():
        writer.writerow(["p_improvement", x, y, *map(_num, values), "", ""])
    return buffer.getvalue()
