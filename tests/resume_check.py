"""An in-process resume check shared by the method tests: a tiny run stopped by a (simulated)
SIGTERM mid-way through an update interval, then resumed, must log what an uninterrupted run
logs. Cheaper than killing a subprocess, and it exercises the same checkpoint and restore."""

from __future__ import annotations

import dataclasses
import signal
from pathlib import Path

import pytest

from rlbr.train.loop import Interrupted, Trainer, train
from rlbr.train.rundir import read_csv
from test_train import run_dir, tiny

VOLATILE = ("wall_s", "steps_per_s")
"""train.csv columns that measure time, not learning."""


def assert_resumes_exactly(tmp_path: Path, monkeypatch, stop_at: int = 275, **overrides) -> None:
    """Run `tiny(**overrides)` whole and stopped at `stop_at` then resumed; both runs must give
    the same eval.csv and the same train.csv losses."""
    whole = tiny(tmp_path / "whole", **overrides)
    cut = tiny(tmp_path / "cut", **overrides)
    assert train(whole)["status"] == "finished"

    step_done = Trainer._on_step_done

    def stop(self, progress):
        step_done(self, progress)
        if self.step == stop_at:
            self.stop_signal = signal.SIGTERM

    with monkeypatch.context() as m:
        m.setattr(Trainer, "_on_step_done", stop)
        with pytest.raises(Interrupted):
            train(cut)
    assert train(dataclasses.replace(cut, resume=True))["status"] == "finished"
    assert (run_dir(cut) / "eval.csv").read_text() == (run_dir(whole) / "eval.csv").read_text()

    def losses(config):
        return [{k: v for k, v in row.items() if k not in VOLATILE}
                for row in read_csv(run_dir(config) / "train.csv")]

    assert losses(cut) == losses(whole) and len(losses(whole)) > 0
