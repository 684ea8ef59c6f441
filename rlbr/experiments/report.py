"""`rlbr report DIR`: run directories as the paper's tables (markdown, LaTeX or CSV) and figures.

runs.py finds the runs and names their columns; table.py makes one per-task table per sweep
output under DIR (a DIR holding `table-a/` and `table-b/` gives two); with `--aggregate`,
aggregate.py adds every method across all those tasks (normalised scores, IQM and mean with
bootstrap intervals, performance profiles, probabilities of improvement, from `rliable`); with
`--plots`, plots.py draws the figures.
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from pathlib import Path

import tyro

from rlbr.errors import RlbrError
from rlbr.experiments import aggregate as agg
from rlbr.experiments.runs import RunRecord, find_files, gather
from rlbr.experiments.table import Table, make_table, to_csv, to_latex, to_markdown


def make_tables(root: Path, records: list[RunRecord], last: int = 1,
                title: str | None = None) -> list[Table]:
    """One table per sweep output (group) under root, the peer's runs beside every row of their
    env; columns in a manifest's order, or the paper's where the group has no manifest."""
    peers = [r for r in records if r.peer]
    groups = list(dict.fromkeys(r.group for r in records if not r.peer)) or \
        list(dict.fromkeys(r.group for r in peers))
    tables = []
    for group in groups:
        folder = root / group if group else root
        manifests = find_files(folder, "*.sweep.json") if folder.is_dir() else []
        manifests = [m for m in manifests if m.parent == folder]
        name = (title if title and len(groups) == 1 else
                ", ".join(m.name.removesuffix(".sweep.json") for m in manifests)
                or group or root.resolve().name)
        own = [r for r in records if r.group == group and not r.peer]
        tables.append(make_table(own or [r for r in peers if r.group == group],
                                 paper_order=not manifests, last=last,
                                 peers=peers if own else [], title=name, group=group))
    return tables


@dataclasses.dataclass
class ReportArgs:
    """Tables (and with --plots, figures) of the runs under a directory."""

    dir: typing.Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """A sweep's --out, a folder of several sweeps' outputs, or any folder of run directories."""
    format: typing.Literal["md", "latex", "csv"] = "md"
    """md or latex: one table per sweep output, then the aggregate's; csv: one row per cell,
    then (after a blank line, with its own header) one per aggregate statistic."""
    aggregate: bool = False
    """Also aggregate across tasks: oracle-normalised IQM and mean with 95% stratified bootstrap
    intervals, performance profiles, probability of improvement (rliable)."""
    reps: int = agg.REPS
    """Bootstrap resamples of --aggregate's intervals."""
    plots: bool = False
    """Also draw learning curves, return vs bag length, ablation bars, redistribution plots and,
    with --aggregate, the aggregate's interval, profile and improvement figures."""
    out: str | None = None
    """Write the tables here instead of printing them."""
    plots_dir: str | None = None
    """Where the PNGs go (default: DIR/plots)."""
    title: str | None = None
    """Table title where DIR holds one sweep output (default: the sweep names, or DIR's name)."""
    last: int = 1
    """Score each run by the mean of its last K evaluations (1: its final one; a run with fewer
    averages all it has)."""


def cmd_report(argv: list[str]) -> int:
    args = tyro.cli(ReportArgs, args=argv, prog="rlbr report")
    if args.reps < 1:
        raise RlbrError(f"--reps must be at least 1 (bootstrap resamples), got {args.reps}")
    root = Path(args.dir)
    tables = make_tables(root, gather(root), args.last, args.title)
    result = agg.aggregate(tables, args.reps) if args.aggregate else None
    if args.format == "csv":
        parts = [to_csv(tables)] + ([agg.to_csv(result)] if result else [])
    else:
        per_task = to_markdown if args.format == "md" else to_latex
        parts = [per_task(t) for t in tables]
        if result:
            parts.append((agg.to_markdown if args.format == "md" else agg.to_latex)(result))
    text = "\n".join(parts)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        print(text, end="")
    if args.plots:
        from rlbr.experiments import plots

        out_dir = Path(args.plots_dir) if args.plots_dir else root / "plots"
        paths = [p for t in tables for p in plots.plot_all(t, out_dir, prefix=_prefix(t, tables))]
        if result:
            paths += plots.plot_aggregate(result, out_dir)
        for path in paths:
            print(f"wrote {path}", file=sys.stderr)
    return 0


def _prefix(table: Table, tables: list[Table]) -> str:
    """File name prefix of a table's figures where DIR holds several sweep outputs."""
    return "" if len(tables) == 1 or not table.group else table.group.replace("/", "-") + "-"
