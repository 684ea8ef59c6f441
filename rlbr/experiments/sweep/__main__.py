"""One run of a sweep in its own process, as the executors start it:
`python -m rlbr.experiments.sweep [--cpus 0,1] CONFIG_JSON` (CONFIG_JSON: a TrainConfig as JSON).
Exit codes: 0 when the run finished, 2 on a refused config or a run the loop stopped with an
error, 75 when another process trains the run (its directory's lock is held), 128 + the signal
when it checkpointed and stopped on SIGTERM or SIGINT."""

from __future__ import annotations

import json
import os
import sys

from rlbr.errors import RlbrError
from rlbr.train.config import TrainConfig, from_dict


def main(argv: list[str]) -> int:
    """One run in its own process: `python -m rlbr.experiments.sweep [--cpus 0,1] CONFIG_JSON`."""
    if argv[0] == "--cpus":
        os.sched_setaffinity(0, {int(c) for c in argv[1].split(",")})  # before jax makes threads
        argv = argv[2:]
    from rlbr.train.loop import Interrupted, train
    from rlbr.train.rundir import IN_USE_EXIT, RunInUse

    try:
        config = from_dict(TrainConfig, json.loads(argv[0]))
        summary = train(config)
    except RunInUse as e:  # not this run's failure: the sweep leaves the run to that process
        print(f"rlbr: {e}", file=sys.stderr)
        return IN_USE_EXIT
    except RlbrError as e:
        print(f"rlbr: error: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"rlbr: {e}; checkpoint written", file=sys.stderr)
        return 128 + e.signum
    print(f"rlbr: {summary['status']} at step {summary['env_step']}: final eval return "
          f"{summary['final_return']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
