"""The `rlbr` command line: train, eval, sweep, report, bench, redistribute.

Bad input ends in one line, `rlbr: error: ...`, and exit code 2; an interrupted run ends after its
checkpoint with 128 + the signal number, as a shell would report it.
"""

from __future__ import annotations

import dataclasses
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # osmesa crashes `import mujoco` on some machines

USAGE = """usage: rlbr COMMAND [options]

commands:
  train   train one run (rlbr train --help)
  eval    run a trained run's policy: returns, videos (rlbr eval --help)
  sweep   run a grid of runs from a YAML spec, here or on SLURM (rlbr sweep --help)
  report  tables and plots of run directories (rlbr report --help)
  bench   time the env, the buffer, SAC updates and the whole loop (rlbr bench --help)
  redistribute  fit a method on logged steps with bag rewards, no env (rlbr redistribute --help)
"""


def _profile_of(args: list[str]) -> str:
    for i, arg in enumerate(args):
        if arg == "--profile" and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith("--profile="):
            return arg.split("=", 1)[1]
    return "default"


TRAIN_DESCRIPTION = "Train SAC on rewards redistributed from bags."
SECTION_HELP = """
method sections: {sections}
  each method's own settings, as --SECTION.FIELD (e.g. --sac.batch-size 128, --hc.reg-coef 5);
  rlbr train --help SECTION lists one section's flags, rlbr train --help-all every flag.
"""


def train_config(args: list[str]):
    """The TrainConfig of `rlbr train ARGS`. With --resume on a run that has a spec.json, flags
    not given take the run's saved values, so that only the flags given are checked against it."""
    import tyro

    from rlbr.train.config import TrainConfig, apply_profile, from_saved
    from rlbr.train.rundir import run_path

    def parse(defaults: TrainConfig) -> TrainConfig:
        return tyro.cli(TrainConfig, args=args, default=defaults, prog="rlbr train",
                        description=TRAIN_DESCRIPTION, config=(tyro.conf.FlagCreatePairsOff,))

    config = parse(apply_profile(TrainConfig(), _profile_of(args)))
    _refuse_unread_sections(args, config.method)
    spec = run_path(config.out, config.env, config.bags, config.method, config.seed) / "spec.json"
    if config.resume and spec.exists():
        import json

        saved = from_saved(json.loads(spec.read_text())["config"])
        switches = {name: False for name in ("resume", "no_progress", "wandb")}  # flags turn on
        config = parse(dataclasses.replace(saved, out=config.out, **switches))
    return config


def _refuse_unread_sections(args: list[str], method: str) -> None:
    import re

    from rlbr.train.config import refuse_unread_section

    for arg in args:
        flag = re.match(r"--(\w+)\.[\w-]+", arg)
        if flag:
            refuse_unread_section(method, flag.group(1), flag.group(0))


def train_help(args: list[str]) -> str:
    """`rlbr train --help`: the common flags and the method sections by name; `--help SECTION`:
    one section's flags; `--help-all`: tyro's help of every flag."""
    import contextlib
    import io
    import re

    import tyro

    from rlbr.errors import RlbrError
    from rlbr.train.config import TrainConfig

    text = io.StringIO()
    with contextlib.redirect_stdout(text), contextlib.suppress(SystemExit):
        tyro.cli(TrainConfig, args=["--help"], prog="rlbr train", description=TRAIN_DESCRIPTION,
                 config=(tyro.conf.FlagCreatePairsOff,))
    full = text.getvalue()
    if "--help-all" in args:
        return full
    # tyro prints one group per config section, headed "╭─ NAME options ─..." on a terminal
    # and " NAME options" elsewhere; the common flags' group comes first, without a name
    top, sections, name = [], {}, None
    for line in full.splitlines(keepends=True):
        header = re.match(r"(?:╭─ | )(\w+) options[ ─]", line)
        if header:
            name = header.group(1)
        (sections.setdefault(name, []) if name else top).append(line)
    sections = {name: "".join(lines) for name, lines in sections.items()}
    at = next(i for i, arg in enumerate(args) if arg in ("-h", "--help")) + 1
    asked = args[at] if at < len(args) and not args[at].startswith("-") else None
    if asked is None:
        return "".join(top) + SECTION_HELP.format(sections=", ".join(sections))
    if asked not in sections:
        raise RlbrError(f"no section {asked!r} of rlbr train (sections: {', '.join(sections)})")
    return sections[asked]


def cmd_train(args: list[str]) -> int:
    from rlbr.train.loop import train
    from rlbr.train.rundir import run_path

    if {"-h", "--help", "--help-all"} & set(args):
        print(train_help(args), end="")
        return 0
    config = train_config(args)
    summary = train(config)
    where = run_path(config.out, config.env, config.bags, config.method, config.seed)
    print(f"rlbr: {summary['status']} at step {summary['env_step']}: final eval return "
          f"{summary['final_return']:.2f}; results in {where}")
    return 0


def cmd_sweep(args: list[str]) -> int:
    from rlbr.experiments.sweep import cmd_sweep as sweep

    return sweep(args)


def cmd_report(args: list[str]) -> int:
    from rlbr.experiments.report import cmd_report as report

    return report(args)


BENCH_DESCRIPTION = ("Time one method's training loop and its parts (raw and bagged env steps, "
                     "SAC update bursts, a checkpoint) per 1000 steps, beside a baseline method, "
                     "on the device JAX finds.")


def cmd_bench(args: list[str]) -> int:
    import tyro

    from rlbr.bench import BenchConfig, run_bench

    run_bench(tyro.cli(BenchConfig, args=args, prog="rlbr bench", description=BENCH_DESCRIPTION,
                       config=(tyro.conf.FlagCreatePairsOff,)))
    return 0


def cmd_redistribute(args: list[str]) -> int:
    from rlbr.offline.command import cmd_redistribute as redistribute

    return redistribute(args)


def cmd_eval(args: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="rlbr eval",
        description="Run the deterministic policy of a run's latest checkpoint on the true "
                    "reward: its return per episode, and videos with --video. On a finished "
                    "run's defaults the returns are those of the last row of its eval.csv.")
    p.add_argument("run", metavar="RUN_DIR",
                   help="a run directory (<out>/<env>/<bags>/<method>/seed<k>)")
    p.add_argument("--episodes", type=int, help="episodes (default: the run's eval_episodes)")
    p.add_argument("--seed", type=int, help="evaluation seed: the start states (default: the "
                                            "run's, those of its evaluations)")
    p.add_argument("--video", metavar="DIR", help="record episode i as DIR/eval<i>-episode-0.mp4 "
                                                  "(a new or empty folder; needs moviepy: "
                                                  "pip install 'rlbr[video]')")
    a = p.parse_args(args)
    from pathlib import Path

    import numpy as np

    from rlbr.errors import RlbrError
    from rlbr.train.rundir import device
    from rlbr.train.trained import check_video, load_run

    if a.episodes is not None and a.episodes < 1:
        raise RlbrError(f"--episodes {a.episodes}: expected at least 1")
    if a.seed is not None and a.seed < 0:
        raise RlbrError(f"--seed {a.seed}: expected a seed of at least 0")
    if a.video is not None:
        check_video(Path(a.video))
    run = load_run(a.run)
    c = run.config
    state = "finished" if run.finished else "not finished"
    bags = c.bags if c.bag_reward == "sum" else f"{c.bags}, bag reward {c.bag_reward}"
    print(f"rlbr: {run.directory}: {c.method} on {c.env}, {bags}, seed {c.seed}, checkpoint at "
          f"step {run.env_step} ({state}), on device {device()}", flush=True)
    returns = run.evaluate(episodes=a.episodes, seed=a.seed, video=a.video)
    std = f"sample std {np.std(returns, ddof=1):.2f}" if len(returns) > 1 else "one episode"
    print("returns: " + " ".join(f"{r:.2f}" for r in returns))
    print(f"return {np.mean(returns):.2f} ({std}) over {len(returns)} episodes"
          + (f"; videos in {a.video}" if a.video else ""))
    return 0


COMMANDS = {"train": cmd_train, "eval": cmd_eval, "sweep": cmd_sweep, "report": cmd_report,
            "bench": cmd_bench, "redistribute": cmd_redistribute}


def _docstring_paragraphs() -> None:
    """Help text that reads as its docstring's paragraphs: tyro joins a field docstring's lines,
    but keeps a break before every line that starts with a non-letter, which the indentation of a
    docstring's continuation lines is, so a sentence broke wherever its source line did. Each line
    is stripped of that indentation first, and one that opens with a bracket or a quote is joined
    to the line before (a line that starts with '-' or a digit still starts a new line). Where
    tyro's helper is not found, help is left as tyro writes it."""
    try:
        from tyro import _strings
    except ImportError:
        return
    tyro_join = getattr(_strings, "remove_single_line_breaks", None)
    if tyro_join is None or getattr(tyro_join, "rlbr_strips", False):
        return

    def join(text: str) -> str:
        lines: list[str] = []
        for line in (line.strip() for line in text.split("\n")):
            if lines and lines[-1] and line[:1] in ("(", "[", "`", "'", '"'):
                lines[-1] += " " + line  # a bracket or quote at a line's start goes on with it
            else:
                lines.append(line)
        return tyro_join("\n".join(lines))

    join.rlbr_strips = True
    _strings.remove_single_line_breaks = join


_docstring_paragraphs()  # before any help is made: tyro caches each field's text


def main(argv: list[str] | None = None) -> int:
    from rlbr.errors import RlbrError
    from rlbr.train.loop import Interrupted

    argv = sys.argv[1:] if argv is None else argv
    if os.getcwd() not in sys.path:  # MODULE:NAME of --env and --method, as with `python -m`;
        sys.path.append(os.getcwd())  # last, so that no folder here shadows an installed package
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE, end="")
        return 0 if argv else 2
    command = COMMANDS.get(argv[0])
    if command is None:
        print(f"rlbr: error: unknown command {argv[0]!r}\n{USAGE}", end="", file=sys.stderr)
        return 2
    try:
        return command(argv[1:])
    except RlbrError as e:
        print(f"rlbr: error: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"rlbr: {e}; checkpoint written, continue with --resume", file=sys.stderr)
        return 128 + e.signum


if __name__ == "__main__":
    sys.exit(main())
