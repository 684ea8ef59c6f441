"""rlbr report --aggregate on hand-made run sets with known answers: oracle (and random-return)
normalisation, tasks left out, the IQM and mean of a known set with intervals that bracket them,
the probability of improvement of a clearly better method, the same numbers on every call, and
the command line's tables and figures. Few bootstrap resamples keep it fast."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
from test_report import make_run

from rlbr.cli import main
from rlbr.experiments import aggregate as agg
from rlbr.experiments.report import make_tables
from rlbr.experiments.runs import gather

REPS = 100


def tables(root):
    return make_tables(root, gather(root))


def test_scores_are_normalised_by_the_oracle_and_a_recorded_random_return(tmp_path):
    root = tmp_path / "runs"
    for seed, (oracle, uniform) in enumerate([(100.0, 75.0), (200.0, 150.0)]):
        make_run(root, "Hopper-v5", "narrow", "oracle", seed, oracle)  # mean 150
        make_run(root, "Hopper-v5", "narrow", "uniform", seed, uniform)
        # Ant: random return 10 recorded, oracle 110: (60 - 10) / (110 - 10) = 0.5
        make_run(root, "Ant-v5", "narrow", "oracle", seed, 110.0, random_return=10.0)
        make_run(root, "Ant-v5", "narrow", "uniform", seed, 60.0 + seed, random_return=10.0)
        make_run(root, "Pendulum-v1", "traj", "oracle", seed, -150.0)  # oracle below 0: left out
        make_run(root, "Pendulum-v1", "traj", "uniform", seed, -300.0)
        make_run(root, "Walker2d-v5", "narrow", "uniform", seed, 30.0)  # no oracle: left out
    result = agg.normalise(tables(root))
    assert [t[1] for t in result.tasks] == ["Ant-v5", "Hopper-v5"]
    assert result.method_tasks["uniform"] == [0, 1]
    np.testing.assert_allclose(result.scores["uniform"], [[0.5, 0.5], [0.51, 1.0]])
    np.testing.assert_allclose(result.scores["oracle"], [[1.0, 2 / 3], [1.0, 4 / 3]])
    assert result.random_recorded and result.references == {"oracle"}
    assert any("Pendulum-v1 traj: oracle mean -150.00 not above the random return 0.00" in line
               for line in result.left_out)
    assert any("Walker2d-v5 narrow: no finished oracle run" in line for line in result.left_out)
    notes = " ".join(agg.notes(result))
    assert "(score − random) / (oracle − random)" in notes and "Walker2d-v5" in notes


def test_without_a_random_return_the_note_says_oracle_only(tmp_path):
    root = tmp_path / "runs"
    for seed in range(2):
        make_run(root, "Hopper-v5", "narrow", "oracle", seed, 100.0)
        make_run(root, "Hopper-v5", "narrow", "rbt", seed, 50.0)
    result = agg.aggregate(tables(root), reps=REPS)
    assert not result.random_recorded
    np.testing.assert_allclose(result.scores["rbt"], [[0.5], [0.5]])
    assert "score / oracle: no run records a random policy's return" in agg.to_markdown(result)


def test_a_row_of_another_bag_reward_takes_the_oracle_of_its_sums(tmp_path):
    """The oracle reads the true step reward, not the bags: one oracle, in the sums' row, serves
    the rows of mean bags too."""
    root = tmp_path / "runs"
    (root / "v.sweep.json").parent.mkdir(parents=True)
    (root / "v.sweep.json").write_text('{"name": "v", "runs": []}')  # the variants: one table
    for seed in range(2):
        make_run(root / "sum", "Hopper-v5", "fixed:100", "oracle", seed, 200.0)
        make_run(root / "sum", "Hopper-v5", "fixed:100", "rrd", seed, 100.0)
        make_run(root / "mean", "Hopper-v5", "fixed:100", "rrd", seed, 50.0, bag_reward="mean")
    result = agg.normalise(tables(root))
    expected = {"fixed:100": 0.5, "fixed:100, mean": 0.25}  # 100 / 200 and 50 / 200
    columns = [result.tasks[i][2] for i in result.method_tasks["rrd"]]
    assert sorted(columns) == sorted(expected)
    np.testing.assert_allclose(result.scores["rrd"], [[expected[c] for c in columns]] * 2)
    assert not result.left_out


def test_iqm_and_mean_of_a_known_set_with_intervals_that_bracket_them(tmp_path):
    """Normalised scores 1..7 and 100: the IQM drops the two lowest and two highest (4.5), the
    mean does not (16)."""
    root = tmp_path / "runs"
    make_run(root, "Hopper-v5", "narrow", "oracle", 0, 10.0)
    for seed, final in enumerate([10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 1000.0]):
        make_run(root, "Hopper-v5", "narrow", "rbt", seed, final)
    result = agg.aggregate(tables(root), reps=REPS)
    point, lower, upper = result.interval["rbt"]
    np.testing.assert_allclose(point, [4.5, 16.0])
    assert np.all(lower <= point) and np.all(point <= upper) and np.all(lower < upper)
    assert result.reps == REPS
    at_half = agg._profile_at(result, "rbt", 0.5)  # every run above tau = 0.5, 7 of 8 above 1
    assert at_half[0] == 1.0 and agg._profile_at(result, "rbt", 1.0)[0] == pytest.approx(7 / 8)


def test_a_clearly_better_method_improves_with_probability_one(tmp_path):
    root = tmp_path / "runs"
    for env in ("Hopper-v5", "Ant-v5"):
        for seed in range(3):
            make_run(root, env, "narrow", "oracle", seed, 100.0 + seed)
            make_run(root, env, "narrow", "rbt", seed, 90.0 + seed)
            make_run(root, env, "narrow", "ircr", seed, 40.0 + 3 * seed)
            make_run(root, env, "narrow", "sac", seed, 60.0 - seed)
    result = agg.aggregate(tables(root), reps=REPS)
    assert result.best == "rbt"  # highest IQM but the oracle
    assert result.improvement["rbt", "ircr"].tolist() == [1.0, 1.0, 1.0]
    assert result.improvement["ircr", "rbt"].tolist() == [0.0, 0.0, 0.0]
    assert result.improvement["oracle", "rbt"][0] == 1.0
    p, lower, upper = result.improvement["rbt", "sac"]
    assert p == 1.0 and lower <= p <= upper
    mixed = result.improvement["sac", "ircr"]  # 60, 59, 58 against 40, 43, 46: sac ahead
    assert mixed[0] == 1.0 and np.isnan(mixed[1])  # intervals only for the best's pairs
    assert agg.to_markdown(result) == agg.to_markdown(agg.aggregate(tables(root), reps=REPS))


def test_command_line_aggregate_tables_and_figures(tmp_path, capsys, monkeypatch):
    from rliable import plot_utils

    drawn = {}  # the interval figure's method names: one scored on fewer tasks says so
    real = plot_utils.plot_interval_estimates
    monkeypatch.setattr(plot_utils, "plot_interval_estimates",
                        lambda *a, **k: drawn.update(k) or real(*a, **k))
    root = tmp_path / "cpu-tables"
    for seed in range(2):
        for group, env, bags in (("table-a", "Hopper-v5", "narrow"),
                                 ("table-b", "dmc:reacher-hard", "traj")):
            make_run(root / group, env, bags, "oracle", seed, 100.0 + seed)
            make_run(root / group, env, bags, "rbt", seed, 80.0 + 5 * seed)
            make_run(root / group, env, bags, "sac", seed, 10.0 + seed)
        make_run(root / "peer", "Hopper-v5", "dense", "sbx-sac", seed, 120.0 + seed)
    assert main(["report", str(root), "--aggregate", "--reps", str(REPS), "--plots",
                 "--plots-dir", str(tmp_path / "figures")]) == 0
    text = capsys.readouterr().out
    assert "**table-a.**" in text and "**table-b.**" in text
    assert "| method | tasks | runs | IQM [95% CI] | mean [95% CI] |" in text
    assert "| sbx SAC (dense) | 1 | 2 |" in text and "| rbt | 2 | 4 |" in text
    assert f"{REPS} resamples" in text and "numpy seed 0" in text
    figures = sorted(p.name for p in (tmp_path / "figures").glob("*.png"))
    assert {"aggregate-intervals.png", "performance-profiles.png",
            "probability-of-improvement.png"} <= set(figures)
    assert "table-a-curves-Hopper-v5.png" in figures
    assert set(drawn["algorithms"]) == {"oracle", "rbt", "sac", "sbx SAC (dense) (1 of 2 tasks)"}
    assert main(["report", str(root), "--aggregate", "--reps", str(REPS), "--format", "csv"]) == 0
    per_task, aggregate = capsys.readouterr().out.split("\n\n")
    assert per_task.startswith("env,bags,method,mean")
    rows = list(csv.DictReader(io.StringIO(aggregate)))
    iqm = next(r for r in rows if r["statistic"] == "iqm" and r["method"] == "rbt")
    assert float(iqm["lower"]) <= float(iqm["estimate"]) <= float(iqm["upper"])
    assert main(["report", str(root), "--aggregate", "--reps", str(REPS), "--format", "latex"]) == 0
    assert r"IQM [95\% CI]" in capsys.readouterr().out
    assert main(["report", str(root), "--aggregate", "--reps", "0"]) == 2
    assert "--reps must be at least 1" in capsys.readouterr().err
