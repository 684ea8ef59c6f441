"""Resume: a killed run (before or after its first checkpoint, with the default checkpoint
cadence) resumes to logs (eval.csv, train.csv, TensorBoard) identical to an uninterrupted run's;
a finished run extended to a larger --steps ends where a run of that budget ends; a resumed run
refuses flags that differ from its spec.json."""

from __future__ import annotations

import dataclasses
import json
import signal
import struct
import time
from pathlib import Path

import pytest
from tensorboardX.proto import event_pb2

from rlbr.cli import main
from rlbr.errors import RlbrError
from rlbr.train.loop import train
from rlbr.train.rundir import read_csv, run_path, scalars
from test_train import _cli, _error_line, _flags, _has_row, run_dir, tiny

VOLATILE = ("wall_s", "steps_per_s")
"""train.csv columns (and TensorBoard tags) that measure time, not learning."""


def tensorboard_scalars(directory: Path) -> list[tuple[str, int, float]]:
    """Every scalar of a run's tb/ folder as (tag, step, value), time measurements left out,
    read from the TFRecord framing of its event files (u64 length, u32 crc, data, u32 crc)."""
    found = []
    for path in sorted((directory / "tb").iterdir()):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (length,) = struct.unpack_from("<Q", data, at)
            event = event_pb2.Event.FromString(data[at + 12: at + 12 + length])
            at += 12 + length + 4
            for value in event.summary.value:
                if value.tag.rpartition("/")[2] not in VOLATILE:
                    found.append((value.tag, event.step, value.simple_value))
    return sorted(found)


def test_an_undefined_metric_stays_in_the_csv_only():
    """A nan (Pearson r while the true step reward is constant) and an empty cell reach neither
    TensorBoard nor W&B, which warn on a nan; the other values do."""
    row = {"env_step": "3000", "wall_s": "1.5", "rbt_loss": "0.25", "recovery_pearson": "nan",
           "recovery_bag_error": "66.8", "q": ""}
    assert scalars("train", row) == {"train/rbt_loss": 0.25, "train/recovery_bag_error": 66.8}


def logs(directory: Path) -> dict:
    """What a run logged: eval.csv as written, train.csv without its time columns, TensorBoard."""
    train_rows = [{k: v for k, v in row.items() if k not in VOLATILE}
                  for row in read_csv(directory / "train.csv")]
    return {"eval": (directory / "eval.csv").read_text(), "train": train_rows,
            "tb": tensorboard_scalars(directory)}


def test_killed_runs_resume_to_the_logs_of_an_uninterrupted_run(tmp_path, capsys):
    """SIGKILL before the first checkpoint (the resumed run says it starts over and starts its
    logs afresh), SIGKILL with the default cadence (a checkpoint every tenth of the budget) after
    its first checkpoint, and SIGTERM mid-episode (it writes its own checkpoint): each resumed run
    logs exactly what the run that was never interrupted logs, each row once. While a run trains,
    a second process on its directory is refused and changes nothing; its lock dies with it."""
    flags = _flags(Path("."), **{"--steps": "1200"})[2:]
    at = flags.index("--checkpoint-every")
    default_cadence = flags[:at] + flags[at + 2:]
    whole = _cli(["--out", "whole", *flags], tmp_path)
    cuts = {"early": (signal.SIGKILL, [*default_cadence, "--checkpoint-every", "1100"]),
            "killed": (signal.SIGKILL, default_cadence), "stopped": (signal.SIGTERM, flags)}
    procs = {name: _cli(["--out", name, *args], tmp_path) for name, (_, args) in cuts.items()}
    dirs = {name: run_path(str(tmp_path / name), "Pendulum-v1", "fixed:20", "uniform", 0)
            for name in cuts}

    def ready(name: str) -> bool:
        """`early` logged an evaluation, far from its first checkpoint (step 1100); the others
        hold a checkpoint and have gone on past it."""
        if name == "early":
            return _has_row(dirs[name] / "eval.csv", 300)
        return ((dirs[name] / "checkpoint" / "checkpoint.json").exists()
                and _has_row(dirs[name] / "train.csv", 400))

    # Each run is signalled as soon as it is ready, all watched at once, so that none runs on
    # to its end while the test waits for another.
    pending, deadline = set(cuts), time.time() + 240
    while pending:
        for name in sorted(pending):
            assert procs[name].poll() is None, (name, procs[name].communicate())
            if ready(name):
                if name == "killed":  # frozen (its lock held) while a second process tries it
                    # The try takes seconds: the runs still to be signalled are frozen too, so
                    # that none runs on past the point it is to be signalled at (or to its end).
                    frozen = [n for n in sorted(pending) if n != name]
                    for n in [name, *frozen]:
                        procs[n].send_signal(signal.SIGSTOP)
                    before = {p.name: p.read_bytes() for p in dirs[name].iterdir() if p.is_file()}
                    again = ["train", "--out", str(tmp_path / name), "--resume", *cuts[name][1]]
                    assert main(again) == 2
                    assert "is in use by another process" in _error_line(capsys)
                    after = {p.name: p.read_bytes() for p in dirs[name].iterdir() if p.is_file()}
                    assert after == before  # nothing written, nothing removed
                    for n in frozen:
                        procs[n].send_signal(signal.SIGCONT)
                procs[name].send_signal(cuts[name][0])
                pending.discard(name)
        assert time.time() < deadline, f"never ready: {sorted(pending)}"
        time.sleep(0.01)
    for name, (signum, _) in cuts.items():
        _, err = procs[name].communicate(timeout=120)
        assert procs[name].returncode == (-signum if signum == signal.SIGKILL else 128 + signum)
        checkpoint = dirs[name] / "checkpoint" / "checkpoint.json"
        if name == "early":
            assert not checkpoint.exists() and read_csv(dirs[name] / "eval.csv")
        else:
            step = json.loads(checkpoint.read_text())["step"]
            assert step > 0 and (name == "stopped" or step % 120 == 0)
        assert not (dirs[name] / "summary.json").exists()
    resumed = {name: _cli(["--out", name, "--resume", *args], tmp_path)
               for name, (_, args) in cuts.items()}
    assert whole.wait(timeout=300) == 0, whole.communicate()
    expected = logs(run_path(str(tmp_path / "whole"), "Pendulum-v1", "fixed:20", "uniform", 0))
    assert [int(r["env_step"]) for r in expected["train"]] == list(range(100, 1201, 100))
    assert len(expected["tb"]) > 12
    for name, proc in resumed.items():
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        assert ("starts over from step 0" in err) == (name == "early"), err
        assert logs(dirs[name]) == expected, name


def test_a_finished_run_extended_ends_where_the_longer_run_ends(tmp_path):
    """A 250-step run resumed with --steps 400 gives the logs of a 400-step run: the replay
    buffer grows to the new budget and the off-cadence final evaluation of the short run is
    dropped. Asking for fewer steps than the run's budget is refused."""
    whole = tiny(tmp_path / "whole", steps=400, eval_every=200, checkpoint_every=None)
    short = tiny(tmp_path / "short", steps=250, eval_every=200, checkpoint_every=None)
    assert train(whole)["env_step"] == 400
    assert train(short)["env_step"] == 250
    assert [int(r["env_step"]) for r in read_csv(run_dir(short) / "eval.csv")] == [200, 250]
    with pytest.raises(RlbrError, match="--steps 200 is below the run's budget of 250"):
        train(dataclasses.replace(short, steps=200, resume=True))
    summary = train(dataclasses.replace(short, steps=400, resume=True))
    assert summary["status"] == "finished" and summary["env_step"] == 400
    assert logs(run_dir(short)) == logs(run_dir(whole))
    spec = json.loads((run_dir(short) / "spec.json").read_text())
    assert spec["config"]["steps"] == 400 and spec["extended"][0]["steps"] == [250, 400]


def test_resume_refuses_a_flag_that_differs_from_the_run(tmp_path, capsys):
    """`--resume` keeps the run's config: a flag given with another value is refused, naming it;
    flags left out take the run's values; how a run is shown and saved may change. A flag of a
    section the run's method does not read is refused as it is without --resume."""
    flags = _flags(tmp_path, **{"--steps": "300"})
    assert main(["train", *flags, "--sac.gamma", "0.95"]) == 0
    directory = run_dir(tiny(tmp_path, steps=300))
    (directory / "summary.json").unlink()  # as if it had been stopped after its last checkpoint
    before = {p.name: p.read_bytes() for p in directory.iterdir() if p.is_file()}
    capsys.readouterr()
    for changed, named in ((["--sac.gamma", "0.9"], "--sac.gamma 0.9 differs from the run's 0.95"),
                           (["--profile", "paper"], "--profile paper differs"),
                           (["--bag-reward", "mean"],
                            "--bag-reward mean differs from the run's sum"),
                           (["--rbt.width", "8"], "--rbt.width is a setting of rbt")):
        assert main(["train", *flags, "--resume", *changed]) == 2
        assert named in _error_line(capsys)
        assert {p.name: p.read_bytes() for p in directory.iterdir() if p.is_file()} == before
    at = flags.index("--sac.hidden-dims")  # left out: the run's own (32, 32) and 0.95 are kept
    same = [*flags[:at], *flags[at + 3:], "--checkpoint-every", "50", "--resume"]
    assert main(["train", *same]) == 0
    assert json.loads((directory / "summary.json").read_text())["status"] == "finished"
    assert json.loads((directory / "spec.json").read_text())["config"]["sac"]["gamma"] == 0.95
