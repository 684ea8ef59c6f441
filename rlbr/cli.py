"""The `rlbr` command line: train, sweep, report, bench.

Bad input ends in one line, `rlbr: error: ...`, and exit code 2; an interrupted run ends after its
checkpoint with 128 + the signal number, as a shell would report it.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # osmesa crashes `import mujoco` on some machines

USAGE = """usage: rlbr COMMAND [options]

commands:
  train   train one run (rlbr train --help)
  sweep   run a grid of runs from a YAML spec, here or on SLURM (rlbr sweep --help)
  report  tables and plots of run directories (rlbr report --help)
  bench   time the env, the buffer, SAC updates and the whole loop (rlbr bench --help)
"""


def _profile_of(args: list[str]) -> str:
    for i, arg in enumerate(args):
        if arg == "--profile" and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith("--profile="):
            return arg.split("=", 1)[1]
    return "default"


def cmd_train(args: list[str]) -> int:
    import tyro

    from rlbr.train.config import TrainConfig, apply_profile
    from rlbr.train.loop import train

    defaults = apply_profile(TrainConfig(), _profile_of(args))
    config = tyro.cli(TrainConfig, args=args, default=defaults, prog="rlbr train",
                      description="Train SAC on rewards redistributed from bags.")
    summary = train(config)
    from rlbr.train.rundir import run_path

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


def cmd_bench(args: list[str]) -> int:
    import tyro

    from rlbr.bench import BenchConfig, run_bench

    run_bench(tyro.cli(BenchConfig, args=args, prog="rlbr bench"))
    return 0


def cmd_redistribute(args: list[str]) -> int:
    from rlbr.offline.command import cmd_redistribute as redistribute

    return redistribute(args)


COMMANDS = {"train": cmd_train, "sweep": cmd_sweep, "report": cmd_report, "bench": cmd_bench,
            "redistribute": cmd_redistribute}


def main(argv: list[str] | None = None) -> int:
    from rlbr.errors import RlbrError
    from rlbr.train.loop import Interrupted

    argv = sys.argv[1:] if argv is None else argv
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
