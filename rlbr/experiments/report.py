"""`rlbr report DIR`: run directories as the paper's tables (markdown, LaTeX or CSV) and figures.

Every run directory under DIR (one with a spec.json; symlinked folders are followed) is gathered,
and so is every run named by a sweep manifest under DIR (`<name>.sweep.json`, written by `rlbr
sweep`), so that runs that never started show as missing instead of vanishing. Rows are (env, bag
setting), columns are methods; a method run with several settings (a sweep's `vary`, or two budgets
in one DIR) gets a column per setting, labelled with what differs.

A cell is the mean (std over seeds, ddof=0) of the final evaluation return: the last row of each
finished run's eval.csv, i.e. the mean true return of its evaluation episodes with the
deterministic policy (with `--last K`, each run's mean over its last K evaluations, which evens out
a policy whose return swings from one evaluation to the next, as Hopper's do). Bold marks the best
mean of the row and every method that is not significantly worse: a one-sided paired t-test (H1:
the best is better), paired by seed over the seeds both finished, at 5% (differences that are the
same on every seed have no t statistic: such a method is worse exactly when it is behind). A method
sharing fewer than 2 seeds with the best is not tested and not bold. Unfinished, failed and missing
runs are counted in each cell and listed under the table.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fnmatch
import io
import json
import os
import typing
from pathlib import Path

import numpy as np
import tyro

from rlbr.errors import RlbrError
from rlbr.train.config import TrainConfig, from_dict, saved_fields, uses_section

ALPHA = 0.05
GRID = ("env", "bags", "method", "seed")
NOT_SETTINGS = (*GRID, "out", "resume", "no_progress")
HOW_NOT_WHAT = ("checkpoint_every", "rbt.relabel_batch", "rbt.micro_batches")
"""Settings that change how a run computes, not what it computes (resume equals an uninterrupted
run; windows per forward pass; gradient slices that add up to the whole batch's): runs that differ
only in them share a column."""
PAPER_ORDER = ("oracle", "sac", "uniform", "ircr", "rrd", "lirpg", "hc", "shaping", "rnd", "rbt",
               "rbt-nobidir", "rbt-nostate", "rbt-none")
"""Column order when no sweep manifest gives one."""


@dataclasses.dataclass
class RunRecord:
    dir: Path
    config: dict
    status: str
    """finished, failed, unfinished (started, no final summary) or missing (never started)."""
    curve: tuple[np.ndarray, np.ndarray] | None = None
    """(env_step, return_mean) of every evaluation so far."""
    error: str = ""
    label: str = ""
    """Its column: the method, plus the settings that set it apart from the method's other runs."""

    @property
    def row(self) -> tuple[str, str]:
        return self.config["env"], self.config["bags"]

    def score(self, last: int = 1) -> float:
        """The mean of the last `last` evaluation returns (all of them if there are fewer)."""
        return float(np.mean(self.curve[1][-last:]))


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def read_run(directory: Path, config: dict) -> RunRecord:
    summary = _read_json(directory / "summary.json") or {}
    status = {"finished": "finished", "failed": "failed"}.get(summary.get("status"), "unfinished")
    curve = None
    try:
        with open(directory / "eval.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        if rows:
            curve = (np.array([int(r["env_step"]) for r in rows]),
                     np.array([float(r["return_mean"]) for r in rows]))
    except (OSError, KeyError, ValueError):
        pass
    if status == "finished" and curve is None:
        status = "unfinished"  # a summary without evaluations is not a result
    return RunRecord(directory, config, status, curve, summary.get("error", ""))


def find_files(root: Path, pattern: str) -> list[Path]:
    """Files under `root` matching `pattern`, sorted. Symlinked folders are followed (a table
    is often gathered from links to runs kept elsewhere), each real folder once."""
    found, seen = [], set()
    for folder, subfolders, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:  # a link cycle, or a second link to the same folder
            subfolders.clear()
            continue
        seen.add(real)
        found += [Path(folder) / f for f in fnmatch.filter(files, pattern)]
    return sorted(found)


def gather(root: Path) -> list[RunRecord]:
    """The runs under `root`, in the order of the sweep manifests, then by path."""
    root = Path(root)
    if not root.is_dir():
        raise RlbrError(f"{root} is not a directory")
    records: dict[Path, RunRecord] = {}
    for manifest in find_files(root, "*.sweep.json"):
        for entry in (_read_json(manifest) or {}).get("runs", []):
            directory = (manifest.parent / entry["dir"]).resolve()
            spec = _read_json(directory / "spec.json")
            records.setdefault(directory, read_run(directory, spec["config"]) if spec
                               else RunRecord(directory, entry["config"], "missing"))
    for spec_file in find_files(root, "spec.json"):
        directory = spec_file.parent.resolve()
        spec = _read_json(spec_file)
        if directory not in records and spec and "config" in spec:
            records[directory] = read_run(directory, spec["config"])
    if not records:
        raise RlbrError(f"no run directories (spec.json) or sweep manifests under {root}")
    found = list(records.values())
    _label(found)
    return found


def _settings(config: dict) -> dict:
    """The run's settings, flattened: fields added to TrainConfig after the run was made count
    as their defaults or as config.saved_fields says (the latter also where the config no
    longer parses); other methods' config sections and HOW_NOT_WHAT are left out."""
    config = saved_fields(config)
    with contextlib.suppress(RlbrError, TypeError):
        config = dataclasses.asdict(from_dict(TrainConfig, config))
    own = {k: v for k, v in config.items() if k not in NOT_SETTINGS
           and (not isinstance(v, dict) or uses_section(config["method"], k))}
    flat, stack = {}, [("", own)]
    while stack:
        prefix, data = stack.pop()
        for key, value in data.items():
            if isinstance(value, dict):
                stack.append((f"{prefix}{key}.", value))
            elif prefix + key not in HOW_NOT_WHAT:
                flat[prefix + key] = json.dumps(value)
    return flat


def _label(records: list[RunRecord]) -> None:
    by_method: dict[str, list[RunRecord]] = {}
    for record in records:
        by_method.setdefault(record.config["method"], []).append(record)
    for method, group in by_method.items():
        settings = [_settings(r.config) for r in group]
        keys = sorted({k for s in settings for k in s})
        differ = [k for k in keys if len({s.get(k) for s in settings}) > 1]
        for record, s in zip(group, settings):
            varied = ", ".join(f"{k}={s.get(k, '?')}" for k in differ)
            record.label = f"{method} ({varied})" if varied else method


# ------------------------------------------------------------------------------------- the table
@dataclasses.dataclass
class Cell:
    scores: dict[int, float]
    """Seed -> score of the finished runs: the final return, or the mean of the last evaluations."""
    seeds: int
    """Seeds the cell has in all (finished or not)."""
    bold: bool = False
    tested: bool = True

    @property
    def mean(self) -> float:
        return float(np.mean(list(self.scores.values())))

    @property
    def std(self) -> float:
        return float(np.std(list(self.scores.values())))


@dataclasses.dataclass
class Table:
    rows: list[tuple[str, str]]
    columns: list[str]
    cells: dict[tuple[tuple[str, str], str], Cell]
    records: list[RunRecord]
    last: int = 1
    """Evaluations per run averaged into its score."""

    def not_finished(self) -> list[RunRecord]:
        return [r for r in self.records if r.status != "finished"]


def _order(values: typing.Iterable) -> list:
    return list(dict.fromkeys(values))


def make_table(records: list[RunRecord], paper_order: bool = False, last: int = 1) -> Table:
    """Rows and columns in the order the records come (a manifest's), or methods in the paper's
    order with `paper_order`; each finished run scored by the mean of its last `last`
    evaluations."""
    if last < 1:
        raise RlbrError(f"--last must be at least 1 (evaluations per run), got {last}")
    rows = _order(r.row for r in records)
    columns = _order(r.label for r in records)
    if paper_order:
        columns.sort(key=lambda c: (PAPER_ORDER.index(c.split(" ")[0])
                                    if c.split(" ")[0] in PAPER_ORDER else len(PAPER_ORDER), c))
    cells = {}
    for row in rows:
        for column in columns:
            group = [r for r in records if r.row == row and r.label == column]
            if group:
                cells[row, column] = Cell({r.config["seed"]: r.score(last) for r in group
                                           if r.status == "finished"},
                                          len({r.config["seed"] for r in group}))
        _bold(row, [c for c in columns if (row, c) in cells], cells)
    return Table(rows, columns, cells, records, last)


def _bold(row, columns: list[str], cells: dict) -> None:
    """Bold the best mean and every cell not significantly worse (one-sided paired t-test)."""
    from scipy.stats import ttest_rel

    present = [c for c in columns if cells[row, c].scores]
    if not present:
        return
    best = cells[row, max(present, key=lambda c: cells[row, c].mean)]
    best.bold = True
    for column in present:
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


def caption(last: int) -> str:
    score = ("Final evaluation return, mean (std over seeds): the last row of each finished run's "
             "eval.csv" if last == 1 else
             f"Evaluation return averaged over the last {last} evaluations of each finished run, "
             f"mean (std over seeds): the last {last} rows of its eval.csv")
    return (f"{score} (mean true return of its evaluation episodes, deterministic policy). Bold: "
            "the best mean of the row and every method not significantly worse by a one-sided "
            "paired t-test at 5% (scipy.stats.ttest_rel, alternative='greater', paired by seed "
            "over the seeds both finished).")
MARKS = ("[k/n]: only k of the cell's n seeds finished, the rest are left out. —: no finished "
         "run. ‡: fewer than 2 seeds in common with the best, so no test and not bold.")


def _cell_text(cell: Cell | None, bold: tuple[str, str]) -> str:
    if cell is None:
        return ""
    if not cell.scores:
        text = "—"
    else:
        text = f"{cell.mean:.2f} ({cell.std:.2f})"
        if cell.bold:
            text = bold[0] + text + bold[1]
    if len(cell.scores) < cell.seeds:
        text += f" [{len(cell.scores)}/{cell.seeds}]"
    if not cell.tested:
        text += " ‡"
    return text


def _status_lines(table: Table) -> list[str]:
    lines = []
    for record in table.not_finished():
        c = record.config
        what = {"failed": f"failed: {record.error}" if record.error else "failed",
                "unfinished": (f"unfinished at step {int(record.curve[0][-1])} of {c['steps']}"
                               if record.curve is not None else "unfinished, no evaluation yet"),
                "missing": "missing (never started)"}[record.status]
        lines.append(f"{record.label} on {c['env']} {c['bags']} seed {c['seed']}: {what} "
                     f"({os.path.relpath(record.dir)})")
    return lines


def to_markdown(table: Table, title: str) -> str:
    out = [f"**{title}.** {caption(table.last)}", "",
           "| env | bags | " + " | ".join(table.columns) + " |",
           "|---|---|" + "---|" * len(table.columns)]
    for row in table.rows:
        texts = [_cell_text(table.cells.get((row, c)), ("**", "**")) for c in table.columns]
        out.append(f"| {row[0]} | {row[1]} | " + " | ".join(texts) + " |")
    out += ["", MARKS]
    lines = _status_lines(table)
    if lines:
        out += ["", f"Not finished ({len(lines)} runs):", ""] + [f"- {line}" for line in lines]
    return "\n".join(out) + "\n"


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "—": "---", "‡": r"$^\ddagger$"}


def _tex(text: str) -> str:
    return "".join(_TEX.get(ch, ch) for ch in text)


def to_latex(table: Table, title: str) -> str:
    notes = _status_lines(table)
    text = f"{title}. {caption(table.last)} {MARKS}"
    if notes:
        text += f" {len(notes)} runs did not finish."
    out = [r"% needs \usepackage{booktabs}", r"\begin{table}[t]", r"\centering",
           rf"\caption{{{_tex(text)}}}", r"\begin{tabular}{ll" + "r" * len(table.columns) + "}",
           r"\toprule", "env & bags & " + " & ".join(_tex(c) for c in table.columns) + r" \\",
           r"\midrule"]
    for row in table.rows:
        texts = [_tex(_cell_text(table.cells.get((row, c)), ("\x01", "\x02")))
                 .replace("\x01", r"\textbf{").replace("\x02", "}") for c in table.columns]
        out.append(f"{_tex(row[0])} & {_tex(row[1])} & " + " & ".join(texts) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    out += [f"% not finished: {_tex(line)}" for line in notes]
    return "\n".join(out) + "\n"


def to_csv(table: Table) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["env", "bags", "method", "mean", "std", "finished", "seeds", "bold", "tested",
                     "failed", "unfinished", "missing", "scores"])
    for row in table.rows:
        for column in table.columns:
            cell = table.cells.get((row, column))
            if cell is None:
                continue
            group = [r for r in table.records if r.row == row and r.label == column]
            count = {s: sum(r.status == s for r in group) for s in ("failed", "unfinished", "missing")}
            writer.writerow([*row, column, f"{cell.mean:.6g}" if cell.scores else "",
                             f"{cell.std:.6g}" if cell.scores else "", len(cell.scores), cell.seeds,
                             int(cell.bold), int(cell.tested), count["failed"],
                             count["unfinished"], count["missing"],
                             " ".join(f"{s}:{v:.6g}" for s, v in sorted(cell.scores.items()))])
    return buffer.getvalue()


# --------------------------------------------------------------------------------- command line
@dataclasses.dataclass
class ReportArgs:
    """Tables (and with --plots, figures) of the runs under a directory."""

    dir: typing.Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """A sweep's --out, or any directory holding run directories."""
    format: typing.Literal["md", "latex", "csv"] = "md"
    plots: bool = False
    """Also draw learning curves, return vs bag length, ablation bars and redistribution plots."""
    out: str | None = None
    """Write the table here instead of printing it."""
    plots_dir: str | None = None
    """Where the PNGs go (default: DIR/plots)."""
    title: str | None = None
    """Table title (default: the sweep names, or DIR's name)."""
    last: int = 1
    """Score each run by the mean of its last K evaluations (1: its final one; a run with fewer
    averages all it has)."""


def cmd_report(argv: list[str]) -> int:
    import sys

    args = tyro.cli(ReportArgs, args=argv, prog="rlbr report")
    root = Path(args.dir)
    records = gather(root)
    manifests = find_files(root, "*.sweep.json")
    title = args.title or ", ".join(m.name.removesuffix(".sweep.json") for m in manifests) or root.name
    table = make_table(records, paper_order=not manifests, last=args.last)
    text = {"md": lambda: to_markdown(table, title), "latex": lambda: to_latex(table, title),
            "csv": lambda: to_csv(table)}[args.format]()
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        print(text, end="")
    if args.plots:
        from rlbr.experiments.plots import plot_all

        for path in plot_all(table, Path(args.plots_dir) if args.plots_dir else root / "plots"):
            print(f"wrote {path}", file=sys.stderr)
    return 0
