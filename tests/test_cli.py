"""The command line as a new user meets it: bad values refused before anything is written, a
short grouped `train --help`, the device named, and the names of run directories the same in
every message as on disk."""

from __future__ import annotations

import pytest

from rlbr.cli import main
from test_train import _error_line, _flags

BAD = [
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--start-steps", "5000", "--steps", "1000"], "--start-steps must be within [0, --steps = 1000]"),
    (["--eval-episodes", "0"], "--eval-episodes must be positive"),
    (["--checkpoint-every", "0"], "--checkpoint-every must be positive"),
    (["--checkpoint-minutes", "-1"], "--checkpoint-minutes must be positive"),
    (["--updates-per-step", "-0.5"], "--updates-per-step must not be negative"),
    (["--sac.gamma", "1.5"], "--sac.gamma must be within [0, 1]"),
    (["--sac.actor-lr", "0"], "--sac.actor-lr must be positive"),
    (["--sac.batch-size", "0"], "--sac.batch-size must be positive"),
    (["--sac.hidden-dims", "0", "32"], "--sac.hidden-dims takes positive sizes, got 0 32"),
    (["--method", "rbt", "--rbt.dropout", "nan"], "--rbt.dropout must be a finite number"),
    (["--method", "rrd", "--rrd.recovery-every", "-3"], "--rrd.recovery-every must not be negative"),
    (["--method", "no_such_module:mine"], "--method no_such_module:mine: cannot import"),
    (["--method", "nope"], "unknown method 'nope'; choose from oracle, sac, uniform"),
    (["--method", "uniform", "--rbt.layers", "4"],
     "--rbt.layers is a setting of rbt, rbt-nobidir, rbt-nostate, rbt-none, and --method uniform "
     "does not read it: give --method rbt or drop it"),
    (["--method", "rrd-unbiased", "--hc.reg-coef=5"], "--hc.reg-coef is a setting of hc"),
]


@pytest.mark.parametrize(("flags", "message"), BAD, ids=[" ".join(f) for f, _ in BAD])
def test_bad_values_are_one_line_and_leave_nothing_behind(tmp_path, capsys, flags, message):
    assert main(["train", *_flags(tmp_path / "out"), *flags]) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "out").exists()


def test_train_help_is_short_with_the_method_sections_by_name(capsys):
    assert main(["train", "--help"]) == 0
    short = capsys.readouterr().out
    assert len(short.splitlines()) < 80
    for text in ("--env", "--method", "oracle, sac, uniform, ircr, rrd", "MODULE:NAME", "--resume",
                 "method sections: sac, rrd,", "shaping, lirpg", "--help-all"):
        assert text in short
    assert "--rbt.width INT" not in short and "no-no-" not in short and "--no-resume" not in short
    assert main(["train", "--help", "rbt"]) == 0
    rbt = capsys.readouterr().out
    assert "--rbt.width" in rbt and "--env" not in rbt
    assert main(["train", "--help-all"]) == 0
    every = capsys.readouterr().out
    assert "--rbt.width" in every and "--lirpg.gamma" in every and "no-no-" not in every
    assert main(["train", "--help", "nope"]) == 2
    assert "no section 'nope'" in _error_line(capsys)


def test_help_gives_each_docstring_as_its_sentences(capsys, monkeypatch):
    """A field's help flows as its docstring's sentences, not broken where its source lines end."""
    monkeypatch.setenv("COLUMNS", "100")
    assert main(["train", "--help"]) == 0
    text = capsys.readouterr().out
    assert "discounted:G (the G-discounted sum" in text, text  # broke after "(the" before


def test_bench_describes_itself_and_names_its_device(capsys):
    with pytest.raises(SystemExit, match="0"):
        main(["bench", "--help"])
    assert "Time one method's training loop" in capsys.readouterr().out
    assert main(["bench", "--env", "Pendulum-v1", "--bags", "fixed:20", "--what", "env",
                 "--steps", "200", "--repeats", "1"]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "device=cpu:0 (no GPU found; on an NVIDIA GPU: pip install 'rlbr[cuda]')" in header or \
        "device=cuda" in header


def test_sweep_messages_name_runs_as_their_directories(tmp_path, capsys):
    """`fixed:25` and `dmc:cartpole-swingup` live in fixed_25/ and dmc_cartpole-swingup/; the
    dry run lists each run by that path under --out."""
    spec = tmp_path / "names.yaml"
    spec.write_text("envs: [dmc:cartpole-swingup]\nbags: [fixed:25]\nmethods: [uniform]\n"
                    "seeds: [0]\nsteps: 10000\n")
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    listing = capsys.readouterr().out
    assert "dmc_cartpole-swingup/fixed_25/uniform/seed0" in listing
    assert "dmc:" not in listing.split("\n", 1)[1] and "fixed:" not in listing
