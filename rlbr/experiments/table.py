"""The paper's per-task table: rows are (env, bag setting), columns are methods, as markdown,
LaTeX or CSV.

A cell is the mean (sample std over seeds, ddof 1) of the runs' scores and n, the seeds that
finished. A run's score is its final evaluation return: the last row of its eval.csv, i.e. the
mean true return of its evaluation episodes with the deterministic policy (with `--last K`, its
mean over its last K evaluations, which evens out a policy whose return swings from one evaluation
to the next, as Hopper's do). Bold marks the best mean of the row among the cells of at least two
seeds and every method that is not significantly worse: a one-sided paired t-test (H1: the best
is better), paired by seed over the seeds both finished, at 5% (differences that are the same on
every seed have no t statistic: such a method is worse exactly when it is behind). A cell of one
seed, and a method sharing fewer than 2 seeds with the best, is not tested and never bold; so is
the peer reference (sbx SAC on the dense reward), which is shown beside every row of its env.
Unfinished, failed and missing runs are counted in each cell and listed under the table.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import io
import math
import os
import typing

import numpy as np

from rlbr.errors import RlbrError
from rlbr.experiments.runs import RunRecord

ALPHA = 0.05
PAPER_ORDER = ("oracle", "sac", "uniform", "ircr", "rrd", "lirpg", "hc", "shaping", "rnd", "rbt",
               "rbt-nobidir", "rbt-nostate", "rbt-none", "sbx-sac")
"""Column order when no sweep manifest gives one."""


@dataclasses.dataclass
class Cell:
    scores: dict[int, float]
    """Seed -> score of the finished runs: the final return, or the mean of the last evaluations."""
    seeds: int
    """Seeds the cell has in all (finished or not)."""
    bold: bool = False
    tested: bool = True
    reference: bool = False
    """The peer's cell: shown for comparison, outside the bold test."""

    @property
    def n(self) -> int:
        return len(self.scores)

    @property
    def mean(self) -> float:
        return float(np.mean(list(self.scores.values())))

    @property
    def std(self) -> float:
        """Sample standard deviation over seeds (ddof 1); nan for one seed."""
        return float(np.std(list(self.scores.values()), ddof=1)) if self.n > 1 else math.nan


@dataclasses.dataclass
class Table:
    rows: list[tuple[str, str]]
    columns: list[str]
    cells: dict[tuple[tuple[str, str], str], Cell]
    records: list[RunRecord]
    last: int = 1
    """Evaluations per run averaged into its score."""
    title: str = ""
    group: str = ""

    def not_finished(self) -> list[RunRecord]:
        return [r for r in self.records if r.status != "finished"]

    def runs(self, row: tuple[str, str], column: str) -> list[RunRecord]:
        """The runs of one cell: a peer's cell holds its runs on the row's env."""
        cell = self.cells.get((row, column))
        return [r for r in self.records if r.label == column and r.config["env"] == row[0]
                and (r.row == row or (cell is not None and cell.reference))]

    def column_method(self, column: str) -> str:
        return next(r.config["method"] for r in self.records if r.label == column)


def _order(values: typing.Iterable) -> list:
    return list(dict.fromkeys(values))


def _paper_rank(method: str) -> int:
    return PAPER_ORDER.index(method) if method in PAPER_ORDER else len(PAPER_ORDER) - 1


def make_table(records: list[RunRecord], paper_order: bool = False, last: int = 1,
               peers: list[RunRecord] = (), title: str = "", group: str = "") -> Table:
    """Rows and columns in the order the records come (a manifest's), or methods in the paper's
    order with `paper_order`; each finished run scored by the mean of its last `last`
    evaluations. `peers` (runs of another library, on the dense reward) join every row of their
    env as a reference column; without other records they make rows of their own."""
    if last < 1:
        raise RlbrError(f"--last must be at least 1 (evaluations per run), got {last}")
    own = [r for r in records if not r.peer]
    peers = [*peers, *(r for r in records if r.peer)]
    rows = _order(r.row for r in (own or peers))
    peers = [p for p in peers if any(p.config["env"] == env for env, _ in rows)]
    columns = _order(r.label for r in (*own, *peers))
    method = {r.label: r.config["method"] for r in (*own, *peers)}
    if paper_order:
        columns.sort(key=lambda c: (_paper_rank(method[c]), c))
    cells = {}
    for row in rows:
        for column in columns:
            group_runs = [r for r in own if r.row == row and r.label == column]
            group_runs += [p for p in peers if p.config["env"] == row[0] and p.label == column
                           and (own or p.row == row)]
            if group_runs:
                cells[row, column] = Cell({r.config["seed"]: r.score(last) for r in group_runs
                                           if r.status == "finished"},
                                          len({r.config["seed"] for r in group_runs}),
                                          reference=bool(own) and method[column] == "sbx-sac")
        _bold(row, [c for c in columns if (row, c) in cells], cells)
    used = [*own, *(p for p in peers if p.label in columns)]
    return Table(rows, columns, cells, used, last, title, group)


def _bold(row, columns: list[str], cells: dict) -> None:
    """Bold the best mean of at least two seeds and every cell not significantly worse
    (one-sided paired t-test)."""
    from scipy.stats import ttest_rel

    present = [c for c in columns if cells[row, c].scores and not cells[row, c].reference]
    for column in present:
        cells[row, column].tested = cells[row, column].n >= 2
    candidates = [c for c in present if cells[row, c].tested]
    if not candidates:
        return
    best = cells[row, max(candidates, key=lambda c: cells[row, c].mean)]
    best.bold = True
    for column in candidates:
        cell = cells[row, column]
        if cell is best:
            continue
        common = sorted(set(best.scores) & set(cell.scores))
        if len(common) < 2:
            cell.tested = False
            continue
        ours, theirs = [best.scores[s] for s in common], [cell.scores[s] for s in common]
        differences = np.subtract(ours, theirs)
        if np.ptp(differences) == 0:  # no spread, no t statistic: worse iff behind on every seed
            cell.bold = differences[0] <= 0
        else:
            cell.bold = ttest_rel(ours, theirs, alternative="greater").pvalue >= ALPHA


def notes(table: Table) -> list[str]:
    """What the numbers and marks mean, printed under the table."""
    score = ("the final evaluation return of each finished run (the last row of its eval.csv)"
             if table.last == 1 else
             f"each finished run's evaluation return averaged over its last {table.last} "
             f"evaluations (the last {table.last} rows of its eval.csv)")
    lines = [f"Each cell: mean (sample standard deviation over seeds, ddof 1) of {score}, the mean "
             "true return of its evaluation episodes with the deterministic policy; n: the seeds "
             "that finished (n=k/m: k of the cell's m seeds finished, the rest are left out). One "
             "seed has no standard deviation (–).",
             "Bold: the best mean of the row among cells of at least two seeds, and every method "
             "not significantly worse than it by a one-sided paired t-test at 5% "
             "(scipy.stats.ttest_rel, alternative='greater', paired by seed over the seeds both "
             "finished). A cell of one seed is never bold.",
             "—: no finished run. ‡: fewer than 2 seeds (or fewer than 2 in common with the best), "
             "so no test and not bold."]
    if any(c.reference for c in table.cells.values()):
        lines.append("sbx SAC (dense): SAC of the sbx library trained on the dense reward "
                     "(benchmarks/peer), a reference from outside rlbr, not in the bold test.")
    code = code_line(table.records)
    return lines + ([code] if code else [])


def code_line(records: list[RunRecord]) -> str:
    """Which commits the finished runs were made at (spec.json's git_sha), most runs first: a
    table gathered over weeks of a campaign mixes code versions, and a reader should see it."""
    counts = collections.Counter(
        sha[:7] + ("-dirty" if sha.endswith("-dirty") else "")
        for record in records if record.status == "finished" and not record.peer
        for sha in dict.fromkeys(record.code) or ("unknown",))
    if not counts:
        return ""
    if list(counts) == ["unknown"]:
        return "Code: the finished runs record no git SHA (spec.json's git_sha)."
    if len(counts) == 1:
        return f"Code: every finished run was made at {next(iter(counts))} (spec.json's git_sha)."
    ranked = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    return (f"Code: the finished runs were made at {len(counts)} commits (spec.json's git_sha; "
            "an extended run counts at each of its commits): "
            + ", ".join(f"{sha} ({n})" for sha, n in ranked) + ".")


def cell_text(cell: Cell | None, bold: tuple[str, str] = ("", "")) -> str:
    if cell is None:
        return ""
    if not cell.scores:
        text = "—"
    else:
        text = f"{cell.mean:.2f} ({cell.std:.2f})" if cell.n > 1 else f"{cell.mean:.2f} (–)"
        if cell.bold:
            text = bold[0] + text + bold[1]
    text += f" n={cell.n}" if cell.n == cell.seeds else f" n={cell.n}/{cell.seeds}"
    if not cell.tested:
        text += " ‡"
    return text


LISTED_MISSING = 5
"""Runs never started that are named one by one; more are counted per column."""


def status_lines(table: Table) -> list[str]:
    """A line per failed or unfinished run, and per run never started (counted per column where
    more than LISTED_MISSING are, as in a campaign that has only begun)."""
    lines, missing = [], [r for r in table.not_finished() if r.status == "missing"]
    for record in table.not_finished():
        if record.status == "missing" and len(missing) > LISTED_MISSING:
            continue
        c = record.config
        what = {"failed": f"failed: {record.error}" if record.error else "failed",
                "unfinished": (f"unfinished at step {int(record.curve[0][-1])} of {c['steps']}"
                               if record.curve is not None else "unfinished, no evaluation yet"),
                "missing": "missing (never started)"}[record.status]
        lines.append(f"{record.label} on {c['env']} {record.row[1]} seed {c['seed']}: {what} "
                     f"({os.path.relpath(record.dir)})")
    if len(missing) > LISTED_MISSING:
        counts = collections.Counter(record.label for record in missing)
        lines.append(f"{len(missing)} runs never started: "
                     + ", ".join(f"{label} {n}" for label, n in counts.items()))
    return lines


def to_markdown(table: Table, title: str | None = None) -> str:
    out = [f"**{title or table.title}.**", "",
           "| env | bags | " + " | ".join(table.columns) + " |",
           "|---|---|" + "---|" * len(table.columns)]
    for row in table.rows:
        texts = [cell_text(table.cells.get((row, c)), ("**", "**")) for c in table.columns]
        out.append(f"| {row[0]} | {row[1]} | " + " | ".join(texts) + " |")
    out += ["", *notes(table)]
    lines = status_lines(table)
    if lines:
        out += ["", f"Not finished ({len(table.not_finished())} runs):", ""]
        out += [f"- {line}" for line in lines]
    return "\n".join(out) + "\n"


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "—": "---", "–": "--", "‡": r"$^\ddagger$"}


def tex(text: str) -> str:
    return "".join(_TEX.get(ch, ch) for ch in text)


def to_latex(table: Table, title: str | None = None) -> str:
    unfinished = status_lines(table)
    text = " ".join([f"{title or table.title}.", *notes(table)])
    if unfinished:
        text += f" {len(table.not_finished())} runs did not finish."
    out = [r"% needs \usepackage{booktabs}", r"\begin{table}[t]", r"\centering",
           rf"\caption{{{tex(text)}}}", r"\begin{tabular}{ll" + "r" * len(table.columns) + "}",
           r"\toprule", "env & bags & " + " & ".join(tex(c) for c in table.columns) + r" \\",
           r"\midrule"]
    for row in table.rows:
        texts = [tex(cell_text(table.cells.get((row, c)), ("\x01", "\x02")))
                 .replace("\x01", r"\textbf{").replace("\x02", "}") for c in table.columns]
        out.append(f"{tex(row[0])} & {tex(row[1])} & " + " & ".join(texts) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    out += [f"% not finished: {tex(line)}" for line in unfinished]
    return "\n".join(out) + "\n"


CSV_COLUMNS = ["env", "bags", "method", "mean", "std", "finished", "seeds", "bold", "tested",
               "failed", "unfinished", "missing", "scores", "group"]


def csv_rows(table: Table) -> list[list]:
    rows = []
    for row in table.rows:
        for column in table.columns:
            cell = table.cells.get((row, column))
            if cell is None:
                continue
            group = table.runs(row, column)
            count = {s: sum(r.status == s for r in group)
                     for s in ("failed", "unfinished", "missing")}
            rows.append([*row, column, f"{cell.mean:.6g}" if cell.scores else "",
                         f"{cell.std:.6g}" if cell.n > 1 else "", cell.n, cell.seeds,
                         int(cell.bold), int(cell.tested), count["failed"], count["unfinished"],
                         count["missing"],
                         " ".join(f"{s}:{v:.6g}" for s, v in sorted(cell.scores.items())),
                         table.group])
    return rows


def to_csv(tables: list[Table] | Table) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(CSV_COLUMNS)
    for table in tables if isinstance(tables, list) else [tables]:
        writer.writerows(csv_rows(table))
    return buffer.getvalue()
