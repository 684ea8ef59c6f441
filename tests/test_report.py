"""rlbr report: the paper's table from hand-made run directories with known final returns (sample
std, n, the paired t-test bolding, no bold for one seed), runs that did not finish, several sweep
outputs in one folder, the peer's column, the three formats and the figures. The aggregate's
statistics are in test_report_aggregate.py."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import ttest_ind, ttest_rel

from rlbr.cli import main
from rlbr.errors import RlbrError
from rlbr.experiments.report import make_tables
from rlbr.experiments.runs import gather
from rlbr.experiments.table import make_table, to_csv, to_latex, to_markdown

BEST = [100.0, 110.0, 120.0, 130.0]
CLOSE = [104.0, 100.0, 125.0, 124.0]  # lower mean, but the differences straddle 0
PAIRED = [99.0, 108.8, 119.1, 128.9]  # about 1 below the best on every seed: worse when paired
FAR = [50.0, 55.0, 52.0, 51.0]


def make_run(root: Path, env: str, bags: str, method: str, seed: int, final: float | None,
             status: str = "finished", steps: int = 1000, random_return: float | None = None,
             **settings) -> Path:
    """A run directory as the loop leaves it: spec.json, eval.csv (two evaluations, the last one
    `final`) and, unless unfinished, summary.json."""
    directory = root / env.replace(":", "_") / bags.replace(":", "_") / method / f"seed{seed}"
    directory.mkdir(parents=True)
    config = {"env": env, "bags": bags, "method": method, "seed": seed, "steps": steps,
              "out": str(root), "resume": False, "no_progress": True, **settings}
    (directory / "spec.json").write_text(json.dumps({"config": config}))
    rows = ["env_step,return_mean,return_std,returns"]
    if final is not None:
        rows += [f"{steps // 2},{final / 2},1.0,{final / 2}", f"{steps},{final},1.0,{final}"]
    (directory / "eval.csv").write_text("\n".join(rows) + "\n")
    if status != "unfinished":
        summary = {"status": status,
                   "error": "non-finite reward nan at step 30" if status == "failed" else None}
        if random_return is not None:
            summary["random_return"] = random_return
        (directory / "summary.json").write_text(json.dumps(summary))
    return directory


@pytest.fixture
def runs(tmp_path) -> Path:
    """Hopper-v5/narrow: rbt best, ircr close (bold), rrd worse when paired, sac far worse,
    hc with one finished seed of four; Ant-v5/narrow: everything ties but a method with no
    finished run; Ant-v5/broad has one run that never started (named by a sweep manifest)."""
    root = tmp_path / "runs"
    for method, finals in {"rbt": BEST, "ircr": CLOSE, "rrd": PAIRED, "sac": FAR}.items():
        for seed, final in enumerate(finals):
            make_run(root, "Hopper-v5", "narrow", method, seed, final)
    make_run(root, "Hopper-v5", "narrow", "hc", 0, 90.0)
    make_run(root, "Hopper-v5", "narrow", "hc", 1, 90.0, status="unfinished")
    make_run(root, "Hopper-v5", "narrow", "hc", 2, None, status="failed")
    make_run(root, "Hopper-v5", "narrow", "hc", 3, None, status="unfinished")
    for seed in range(2):
        make_run(root, "Ant-v5", "narrow", "rbt", seed, 10.0)
        make_run(root, "Ant-v5", "narrow", "ircr", seed, 10.0)
        make_run(root, "Ant-v5", "narrow", "sac", seed, 3.0, status="unfinished")
    make_run(root, "Ant-v5", "broad", "rbt", 0, 7.0)
    missing = {"env": "Ant-v5", "bags": "broad", "method": "rbt", "seed": 1, "steps": 1000,
               "out": str(root), "resume": True, "no_progress": True}
    (root / "t.sweep.json").write_text(json.dumps({"name": "t", "runs": [
        {"id": "x", "dir": "Ant-v5/broad/rbt/seed1", "variant": "", "config": missing}]}))
    return root


def test_paired_t_test_bolds_best_and_not_significantly_worse(runs):
    table = make_table(gather(runs), paper_order=True)
    assert table.columns == ["sac", "ircr", "rrd", "hc", "rbt"]
    hopper = {c: table.cells[("Hopper-v5", "narrow"), c] for c in table.columns}
    assert hopper["rbt"].mean == pytest.approx(115.0)
    assert hopper["rbt"].std == pytest.approx(np.std(BEST, ddof=1)) and hopper["rbt"].n == 4
    # the hand-made numbers do what they are meant to: check them against scipy directly
    assert ttest_rel(BEST, CLOSE, alternative="greater").pvalue > 0.05
    assert ttest_rel(BEST, PAIRED, alternative="greater").pvalue < 0.05
    assert ttest_ind(BEST, PAIRED, alternative="greater").pvalue > 0.05  # unpaired: no difference
    assert {c for c, cell in hopper.items() if cell.bold} == {"rbt", "ircr"}
    # hc: one finished seed of four, so one seed in common with the best: no test, not bold
    assert hopper["hc"].scores == {0: 90.0} and hopper["hc"].seeds == 4
    assert not hopper["hc"].tested and not hopper["hc"].bold


def test_the_best_is_the_highest_mean_among_cells_with_results(runs):
    table = make_table(gather(runs))
    ant = {c: table.cells.get((("Ant-v5", "narrow"), c)) for c in table.columns}
    assert ant["rbt"].bold and ant["ircr"].bold  # identical returns on every seed: not worse
    assert ant["sac"].scores == {} and not ant["sac"].bold and ant["hc"] is None
    broad = table.cells[("Ant-v5", "broad"), "rbt"]  # the only cell of its row, but one seed:
    assert broad.scores == {0: 7.0} and broad.seeds == 2 and not broad.bold  # not bold
    assert np.isnan(broad.std) and not broad.tested


def test_one_seed_is_never_bold_even_when_its_mean_is_highest(tmp_path):
    root = tmp_path / "runs"
    make_run(root, "Hopper-v5", "narrow", "rbt", 0, 500.0)
    for seed, final in enumerate([100.0, 104.0]):
        make_run(root, "Hopper-v5", "narrow", "ircr", seed, final)
    cells = make_table(gather(root)).cells
    rbt, ircr = cells[("Hopper-v5", "narrow"), "rbt"], cells[("Hopper-v5", "narrow"), "ircr"]
    assert not rbt.bold and rbt.n == 1
    assert ircr.bold and ircr.n == 2 and ircr.std == pytest.approx(np.sqrt(8.0))  # ddof 1


def test_markdown_marks_every_run_that_did_not_finish(runs):
    text = to_markdown(make_table(gather(runs), paper_order=True), "Table A")
    lines = text.splitlines()
    assert "| env | bags | sac | ircr | rrd | hc | rbt |" in lines
    hopper = next(line for line in lines if line.startswith("| Hopper-v5 | narrow |"))
    assert hopper.split(" | ")[2:] == ["52.00 (2.16) n=4", "**113.25 (13.10)** n=4",
                                       "113.95 (12.91) n=4", "90.00 (–) n=1/4 ‡",
                                       "**115.00 (12.91)** n=4 |"]
    ant = next(line for line in lines if line.startswith("| Ant-v5 | narrow |"))
    assert "— n=0/2" in ant and ant.endswith("| **10.00 (0.00)** n=2 |")
    assert "| Ant-v5 | broad |" in text and "| 7.00 (–) n=1/2 ‡ |" in text
    below = text[text.index("| Ant-v5 | broad |"):]  # what the numbers mean, under the table
    assert "sample standard deviation over seeds, ddof 1" in below and "n: the seeds" in below
    assert "last row of its eval.csv" in below and "one-sided paired t-test" in below
    assert "A cell of one seed is never bold" in below
    assert "Not finished (6 runs):" in text
    assert "hc on Hopper-v5 narrow seed 2: failed: non-finite reward nan at step 30" in text
    assert "hc on Hopper-v5 narrow seed 1: unfinished at step 1000 of 1000" in text
    assert "hc on Hopper-v5 narrow seed 3: unfinished, no evaluation yet" in text
    assert "rbt on Ant-v5 broad seed 1: missing (never started)" in text


def test_a_row_being_written_is_not_read_as_a_result(tmp_path):
    """A report of a run in progress may read eval.csv while a row is half written."""
    directory = make_run(tmp_path / "runs", "Pendulum-v1", "traj", "uniform", 0, -150.0,
                         status="unfinished")
    with open(directory / "eval.csv", "a") as f:
        f.write("1500,-1")  # no newline yet
    (record,) = gather(tmp_path / "runs")
    assert record.curve[0].tolist() == [500, 1000] and record.curve[1][-1] == -150.0


def test_the_table_says_which_commits_its_runs_were_made_at(tmp_path):
    """A campaign's runs come from several commits: the table counts the finished ones per
    commit, an extended run at each of its commits; unfinished runs are not counted."""
    root = tmp_path / "runs"
    shas = {0: "a" * 40, 1: "a" * 40, 2: "b" * 40 + "-dirty", 3: None}
    for seed, sha in shas.items():
        directory = make_run(root, "Hopper-v5", "narrow", "rbt", seed, 5.0 + seed)
        spec = json.loads((directory / "spec.json").read_text())
        if sha:
            spec["git_sha"] = sha
        if seed == 1:
            spec["extended"] = [{"steps": [500, 1000], "git_sha": "c" * 40}]
        (directory / "spec.json").write_text(json.dumps(spec))
    make_run(root, "Hopper-v5", "narrow", "sac", 0, None, status="unfinished")
    text = to_markdown(make_table(gather(root)))
    assert ("Code: the finished runs were made at 4 commits (spec.json's git_sha; an extended "
            "run counts at each of its commits): aaaaaaa (2), bbbbbbb-dirty (1), ccccccc (1), "
            "unknown (1).") in text
    one = tmp_path / "one"
    make_run(one, "Hopper-v5", "narrow", "rbt", 0, 5.0)
    assert "Code: the finished runs record no git SHA" in to_markdown(make_table(gather(one)))
    spec = json.loads((one / "Hopper-v5/narrow/rbt/seed0/spec.json").read_text())
    (one / "Hopper-v5/narrow/rbt/seed0/spec.json").write_text(json.dumps({**spec,
                                                                          "git_sha": "d" * 40}))
    assert "Code: every finished run was made at ddddddd" in to_markdown(make_table(gather(one)))


def test_many_runs_never_started_are_counted_per_column(tmp_path):
    """A campaign that has only begun: its runs never started are counted, not listed."""
    root = tmp_path / "runs"
    make_run(root, "Hopper-v5", "narrow", "rbt", 0, 5.0)
    (root / "c.sweep.json").write_text(json.dumps({"name": "c", "runs": [
        {"dir": f"Hopper-v5/narrow/{m}/seed{s}", "variant": "",
         "config": {"env": "Hopper-v5", "bags": "narrow", "method": m, "seed": s, "steps": 1000,
                    "out": str(root)}} for m in ("rbt", "sac") for s in range(4)]}))
    text = to_markdown(make_table(gather(root)))
    assert "Not finished (7 runs):" in text and "- 7 runs never started: rbt 3, sac 4" in text
    assert "missing (never started)" not in text


def test_latex_and_csv(runs):
    table = make_table(gather(runs), paper_order=True)
    latex = to_latex(table, "Table A")
    assert r"\textbf{115.00 (12.91)} n=4" in latex and r"\textbf{113.25 (13.10)}" in latex
    assert "113.95 (12.91) n=4 &" in latex and r"--- n=0/2" in latex and r"$^\ddagger$" in latex
    assert latex.count(r"\\") == 1 + len(table.rows)
    rows = list(csv.DictReader(io.StringIO(to_csv(table))))
    rrd = next(r for r in rows if r["env"] == "Hopper-v5" and r["method"] == "rrd")
    assert (float(rrd["mean"]), rrd["bold"], rrd["finished"], rrd["seeds"]) == (113.95, "0", "4", "4")
    hc = next(r for r in rows if r["env"] == "Hopper-v5" and r["method"] == "hc")
    assert (hc["finished"], hc["failed"], hc["unfinished"], hc["tested"]) == ("1", "1", "2", "0")
    broad = next(r for r in rows if r["bags"] == "broad")
    assert broad["missing"] == "1" and broad["scores"] == "0:7"


def sweep_with_variants(root: Path) -> None:
    """A sweep manifest at root: its variants (root/<variant>/<env>/...) make one table."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "v.sweep.json").write_text(json.dumps({"name": "v", "runs": []}))


def test_settings_that_differ_get_their_own_columns(tmp_path):
    root = tmp_path / "runs"
    sweep_with_variants(root)
    for seed in range(2):
        make_run(root / "a", "Pendulum-v1", "traj", "uniform", seed, 1.0, steps=1000)
        make_run(root / "b", "Pendulum-v1", "traj", "uniform", seed, 2.0, steps=2000)
        make_run(root / "a", "Pendulum-v1", "traj", "sac", seed, 0.5, steps=1000)
    table = make_table(gather(root))
    assert table.columns == ["sac", "uniform, 1k steps", "uniform, 2k steps"]
    row = ("Pendulum-v1", "traj")
    assert table.cells[row, "uniform, 2k steps"].bold  # 1 above the others on both seeds:
    assert not table.cells[row, "uniform, 1k steps"].bold  # no spread, so worse
    assert not table.cells[row, "sac"].bold


def test_settings_of_how_a_run_computes_share_a_column(tmp_path):
    """Windows per relabelling pass, gradient micro-batches and the checkpoint interval do not
    change what a run computes, so they do not split a method's column; its learning rate does."""
    root = tmp_path / "runs"
    sweep_with_variants(root)
    how = [{"rbt": {"relabel_batch": 64, "micro_batches": 1}, "checkpoint_every": 20_000},
           {"rbt": {"relabel_batch": 8, "micro_batches": 2}, "checkpoint_every": 5_000}]
    for seed in range(2):
        make_run(root / "a", "Hopper-v5", "fixed:100", "rbt", seed, 1.0, **how[seed])
        make_run(root / "b", "Hopper-v5", "fixed:100", "rbt", seed, 2.0, rbt={"lr": 1e-3})
    assert make_table(gather(root)).columns == ["rbt, RBT lr 0.0003", "rbt, RBT lr 0.001"]


def test_a_bag_reward_other_than_the_sum_makes_a_row_of_its_own(tmp_path):
    """What a bag reports is part of the task, as its bags are: runs under --bag-reward mean (a
    sweep's `vary`) are a row beside the sums', under the same method columns."""
    root = tmp_path / "runs"
    sweep_with_variants(root)
    for seed in range(2):
        for variant, bag_reward, final in (("a", "sum", 3.0), ("b", "mean", 1.0)):
            for method in ("uniform", "rrd"):
                make_run(root / variant, "Hopper-v5", "fixed:100", method, seed, final + seed,
                         bag_reward=bag_reward)
    table = make_table(gather(root))
    assert sorted(table.columns) == ["rrd", "uniform"]
    assert sorted(table.rows) == [("Hopper-v5", "fixed:100"), ("Hopper-v5", "fixed:100, mean")]
    assert table.cells[("Hopper-v5", "fixed:100, mean"), "rrd"].mean == 1.5
    make_run(root / "b", "Hopper-v5", "fixed:100", "lrr", 0, None, status="unfinished",
             bag_reward="mean")
    assert "lrr on Hopper-v5 fixed:100, mean seed 0: unfinished" in to_markdown(
        make_table(gather(root)))


def test_a_method_of_your_own_gets_a_column_per_method_settings(tmp_path):
    root = tmp_path / "runs"
    sweep_with_variants(root)
    for seed in range(2):
        for share in ("0.25", "1"):
            make_run(root / share, "Pendulum-v1", "traj", "mine:last-half", seed, 1.0,
                     method_settings=[f"share={share}"])
    assert make_table(gather(root)).columns == ["mine:last-half, settings share=0.25",
                                                "mine:last-half, settings share=1"]


def test_runs_linked_in_from_elsewhere_are_gathered_once(tmp_path):
    """Runs kept in two places, linked into one tree; a link back up the tree is no cycle."""
    for seed in range(2):
        make_run(tmp_path / "store-a", "Hopper-v5", "fixed:100", "rbt", seed, 10.0 + seed)
        make_run(tmp_path / "store-b", "Hopper-v5", "fixed:100", "ircr", seed, 5.0 + seed)
    root = tmp_path / "table"
    root.mkdir()
    (root / "a").symlink_to(tmp_path / "store-a")
    (root / "b").symlink_to(tmp_path / "store-b" / "Hopper-v5")
    (root / "b-again").symlink_to(tmp_path / "store-b" / "Hopper-v5")
    (root / "loop").symlink_to(root)
    found = sorted((r.config["method"], r.config["seed"], r.score()) for r in gather(root))
    assert found == [("ircr", 0, 5.0), ("ircr", 1, 6.0), ("rbt", 0, 10.0), ("rbt", 1, 11.0)]


def test_last_k_scores_each_run_by_its_last_evaluations(tmp_path, capsys):
    """A spike at the last evaluation wins the final-return table, not the last-3 one."""
    root = tmp_path / "runs"
    curves = {"rbt": [[10, 20, 90], [12, 18, 80]], "ircr": [[50, 50, 50], [52, 48, 50]]}
    for method, per_seed in curves.items():
        for seed, returns in enumerate(per_seed):
            run = make_run(root, "Hopper-v5", "fixed:100", method, seed, 0.0)
            (run / "eval.csv").write_text("env_step,return_mean,return_std,returns\n" + "".join(
                f"{1000 * (i + 1)},{r},0.0,{r}\n" for i, r in enumerate(returns)))
    row = ("Hopper-v5", "fixed:100")
    final = make_table(gather(root))
    assert final.cells[row, "rbt"].scores == {0: 90.0, 1: 80.0}
    last3 = make_table(gather(root), last=3)
    assert last3.cells[row, "rbt"].scores == {0: 40.0, 1: 110 / 3}
    assert last3.cells[row, "ircr"].scores == {0: 50.0, 1: 50.0}
    assert last3.cells[row, "ircr"].bold and not last3.cells[row, "rbt"].bold
    assert "averaged over its last 3 evaluations" in to_markdown(last3, "t")
    assert make_table(gather(root), last=10).cells[row, "rbt"].scores == {0: 40.0, 1: 110 / 3}
    with pytest.raises(RlbrError, match="--last must be at least 1"):
        make_table(gather(root), last=0)
    assert main(["report", str(root), "--last", "0"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "--last must be at least 1" in error


def test_command_line_formats_and_plots(runs, tmp_path, capsys):
    for seed in range(2):  # a bag-length axis and RBT variants, for those figures
        for bags in ("fixed:25", "fixed:100", "traj"):
            make_run(runs, "Pendulum-v1", bags, "rbt", seed, -100.0 - seed - len(bags))
            make_run(runs, "Pendulum-v1", bags, "rbt-none", seed, -300.0 + seed)
    case = runs / "Pendulum-v1" / "fixed_25" / "rbt" / "seed0"
    rng = np.random.default_rng(0)
    np.savez(case / "redistribution.npz", step_reward=rng.normal(size=200),
             predicted=rng.normal(size=200), bags=[(s, s + 24, 1.0) for s in range(0, 200, 25)],
             env_step=5000)
    assert main(["report", str(runs), "--format", "csv", "--out", str(tmp_path / "t.csv"), "--plots"]) == 0
    assert (tmp_path / "t.csv").read_text().startswith("env,bags,method,mean")
    assert main(["report", str(runs), "--format", "latex"]) == 0
    assert r"\begin{tabular}" in capsys.readouterr().out
    plots = runs / "plots"
    names = sorted(p.name for p in plots.glob("*.png"))
    assert names == ["ablation.png", "bag-length.png", "curves-Ant-v5.png", "curves-Hopper-v5.png",
                     "curves-Pendulum-v1.png", "redistribution-Pendulum-v1-fixed_25-rbt-seed0.png"]
    assert all((plots / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)


def test_a_directory_without_runs_is_refused(tmp_path, capsys):
    """One line saying what was expected, a non-zero exit, nothing written."""
    (tmp_path / "pendulum").mkdir()
    (tmp_path / "pendulum" / "table.md").write_text("| a |\n")
    with pytest.raises(RlbrError, match="no runs under"):
        gather(tmp_path)
    assert main(["report", str(tmp_path), "--plots"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("rlbr: error: no runs under")
    assert "<env>/<bags>/<method>/seed<k>/ with spec.json and eval.csv" in error
    assert not (tmp_path / "plots").exists()
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "is not a directory" in capsys.readouterr().err


def test_several_sweep_outputs_give_a_table_each_and_the_peer_a_column(tmp_path, capsys):
    """table-a/ and table-b/ each hold <out>/<env>/<bags>/<method>/seed<k>; the peer's dense
    runs (sbx-sac) sit beside every row of their env, outside the bold test."""
    root = tmp_path / "cpu-tables"
    for seed in range(2):
        make_run(root / "table-a", "Hopper-v5", "narrow", "oracle", seed, 100.0 + seed)
        make_run(root / "table-a", "Hopper-v5", "narrow", "rbt", seed, 90.0 + seed, steps=2000)
        make_run(root / "table-b", "dmc:reacher-hard", "traj", "oracle", seed, 50.0 + seed)
        make_run(root / "table-b", "dmc:reacher-hard", "traj", "rbt", seed, 40.0 + seed)
        make_run(root / "peer", "Hopper-v5", "dense", "sbx-sac", seed, 500.0 + seed)
    tables = make_tables(root, gather(root))
    assert [(t.title, t.rows) for t in tables] == [
        ("table-a", [("Hopper-v5", "narrow")]), ("table-b", [("dmc:reacher-hard", "traj")])]
    a, b = tables
    assert a.columns == ["oracle", "rbt", "sbx SAC (dense)"]  # steps differ across groups only
    assert b.columns == ["oracle", "rbt"]
    peer = a.cells[("Hopper-v5", "narrow"), "sbx SAC (dense)"]
    assert peer.scores == {0: 500.0, 1: 501.0} and peer.reference and not peer.bold
    assert a.cells[("Hopper-v5", "narrow"), "oracle"].bold
    assert main(["report", str(root)]) == 0
    text = capsys.readouterr().out
    assert "**table-a.**" in text and "**table-b.**" in text
    assert ("| Hopper-v5 | narrow | **100.50 (0.71)** n=2 | 90.50 (0.71) n=2 "
            "| 500.50 (0.71) n=2 |") in text
    assert "sbx SAC (dense): SAC of the sbx library" in text
    rows = list(csv.DictReader(io.StringIO(to_csv(tables))))
    assert [(r["group"], r["method"]) for r in rows] == [
        ("table-a", "oracle"), ("table-a", "rbt"), ("table-a", "sbx SAC (dense)"),
        ("table-b", "oracle"), ("table-b", "rbt")]
    only_peer = make_tables(root / "peer", gather(root / "peer"))  # the peer's folder alone
    assert only_peer[0].rows == [("Hopper-v5", "dense")]
    assert only_peer[0].cells[("Hopper-v5", "dense"), "sbx SAC (dense)"].bold


def test_run_directories_kept_elsewhere_are_grouped_by_their_folder(tmp_path):
    """Runs copied into folders of their own (probe-a/seed0, ...) make a table per folder, so a
    results tree of several studies is not one wide table."""
    root = tmp_path / "learning"
    for study, steps in (("probe-a", 1000), ("probe-b", 2000)):
        for seed in range(2):
            run = make_run(tmp_path / "store" / study, "Hopper-v5", "fixed:100", "rbt", seed,
                           1.0 + seed, steps=steps)
            (root / study).mkdir(parents=True, exist_ok=True)
            run.rename(root / study / f"rbt-seed{seed}")
    tables = make_tables(root, gather(root))
    assert [(t.title, t.columns) for t in tables] == [("probe-a", ["rbt"]), ("probe-b", ["rbt"])]
