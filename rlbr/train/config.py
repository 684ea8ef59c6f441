"""Typed run configuration and the two profiles (`default`: ours, sized for a CPU; `paper`: the
published settings). Every run writes its resolved config into spec.json."""

from __future__ import annotations

import dataclasses

from rlbr.agents.sac import SACConfig
from rlbr.methods.rrd import RRDConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run: environment, bag protocol, method, budget and schedule."""

    env: str = "Pendulum-v1"
    """Gymnasium id with a Box action space, or dmc:DOMAIN-TASK."""
    bags: str = "traj"
    """Bag protocol (dense, fixed:L, traj, range:LO-HI, arbitrary:LO-HI:GLO..GHI, short, long, narrow, broad)."""
    method: str = "uniform"
    """Reward redistribution method (see `rlbr.methods.METHODS`)."""
    seed: int = 0
    steps: int = 20_000
    """Environment steps of the whole run."""
    profile: str = "default"
    """default (ours, tuned for a CPU) or paper (published hyper-parameters)."""
    out: str = "runs"
    """Root of the run directories: <out>/<env>/<bags>/<method>/seed<k>/."""
    resume: bool = False
    """Continue the run directory from its checkpoint (a missing one starts fresh)."""
    no_progress: bool = False
    """Plain log lines instead of a progress bar."""

    start_steps: int = 5_000
    """Uniformly random actions before the first update."""
    update_every: int = 50
    """Environment steps between update bursts."""
    updates_per_step: float = 1.0
    """SAC gradient steps per environment step (update-to-data ratio)."""
    eval_every: int = 5_000
    eval_episodes: int = 10
    log_every: int = 1_000
    checkpoint_every: int = 20_000
    """Environment steps between checkpoints (one is also written on SIGTERM/SIGINT and at the end)."""
    buffer_size: int = 1_000_000
    sac: SACConfig = SACConfig()
    rrd: RRDConfig = RRDConfig()


PROFILES = {
    "default": {},
    # methods.md §3.5 and §5: 1e4 random steps, bursts of 1000 updates every 1000 steps, 1e6 steps.
    "paper": {"steps": 1_000_000, "start_steps": 10_000, "update_every": 1000},
}


def apply_profile(config: TrainConfig, profile: str) -> TrainConfig:
    """The profile's values on top of the dataclass defaults (the command line goes on top)."""
    from rlbr.errors import RlbrError

    if profile not in PROFILES:
        raise RlbrError(f"unknown profile {profile!r} (choose from {', '.join(PROFILES)})")
    return dataclasses.replace(config, profile=profile, **PROFILES[profile])


def config_from_dict(cls, values: dict):
    """Rebuild a (nested) config dataclass from its `dataclasses.asdict` form, e.g. spec.json;
    JSON lists become the tuples the fields are typed with."""
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in values:
            continue
        value = values[field.name]
        default = field.default
        if dataclasses.is_dataclass(default):
            value = config_from_dict(type(default), value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[field.name] = value
    return cls(**kwargs)
