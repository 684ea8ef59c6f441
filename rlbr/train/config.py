"""Typed run configuration and the two profiles (`default`: ours, sized for a CPU; `paper`: the
published settings). Every run writes its resolved config into spec.json."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import types
import typing

import yaml

from rlbr.agents.sac import SACConfig
from rlbr.bags import BagSpec, parse_bag_reward, parse_bags
from rlbr.errors import RlbrError
from rlbr.methods import METHODS, Method, RunFacts, diaster, get_method, rbt, shaping
from rlbr.methods.diaster import DiasterConfig
from rlbr.methods.hc import HCConfig
from rlbr.methods.lirpg import LIRPGConfig
from rlbr.methods.lrr import LRRConfig
from rlbr.methods.rbt import RBTConfig
from rlbr.methods.rnd import RNDConfig
from rlbr.methods.rrd import RRDConfig
from rlbr.methods.shaping import ShapingConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run: environment, bag protocol, method, budget and schedule."""

    env: str = "Pendulum-v1"
    """Gymnasium id with a Box action space, or dmc:DOMAIN-TASK."""
    bags: str = "traj"
    """Bag protocol (dense, fixed:L, traj, range:LO-HI, arbitrary:LO-HI:GLO..GHI, short, long, narrow, broad)."""
    bag_reward: str = "sum"
    """What a bag reports of its step rewards: sum, mean, max, min or discounted:G (the
    G-discounted sum from the bag's first step). Methods that assume sums refuse what they cannot
    read; oracle and evaluation always use the true step return."""
    method: str = "uniform"
    """oracle, sac, uniform, ircr, rrd, rrd-unbiased, diaster, lrr, rbt, rbt-nobidir, rbt-nostate,
    rbt-none, hc, rnd, shaping, lirpg, or MODULE:NAME for a method that MODULE registers."""
    method_settings: tuple[str, ...] = ()
    """FIELD=VALUE settings, read as YAML, of a method of your own that declares a dataclass
    of them as Method.Settings; rlbr's methods take theirs as --SECTION.FIELD."""
    reward_norm: typing.Literal["none", "bag-rate"] = "none"
    """none, or bag-rate: SAC sees each per-step label r as (r - m) / (M - m), with m and M the
    running extrema of R(B)/|B| over every bag closed (ircr's min-max map on the per-step scale),
    for the methods whose agent is SAC on per-step labels."""
    seed: int = 0
    """Seeds everything random in the run (>= 0)."""
    steps: int = 20_000
    """Environment steps of the whole run."""
    profile: str = "default"
    """default (ours, tuned for a CPU) or paper (published hyper-parameters)."""
    out: str = "runs"
    """Root of the run directories: <out>/<env>/<bags>/<method>/seed<k>/, ':' written as '_'."""
    resume: bool = False
    """Continue the run from its checkpoint with its spec.json's flags (a larger --steps extends it)."""
    no_progress: bool = False
    """Plain log lines instead of a progress bar."""
    wandb: bool = False
    """Also log to Weights & Biases (pip install 'rlbr[wandb]'; WANDB_MODE=offline: no account)."""

    start_steps: int = 5_000
    """Uniformly random actions before the first update (at most --steps)."""
    update_every: int = 50
    """Environment steps between update bursts."""
    updates_per_step: float = 1.0
    """SAC gradient steps per environment step (update-to-data ratio)."""
    eval_every: int = 5_000
    eval_episodes: int = 10
    log_every: int = 1_000
    checkpoint_every: int | None = None
    """Steps between checkpoints (None: a tenth of --steps); also on SIGTERM/SIGINT and at the end."""
    checkpoint_minutes: float = 10.0
    """Wall-clock minutes between checkpoints, whichever cadence comes first."""
    buffer_size: int = 1_000_000
    sac: SACConfig = SACConfig()
    rrd: RRDConfig = RRDConfig()
    """Shared by rrd and rrd-unbiased (which forces bias_correction on)."""
    diaster: DiasterConfig = DiasterConfig()
    lrr: LRRConfig = LRRConfig()
    rbt: RBTConfig = RBTConfig()
    """Shared by rbt and its ablations (rbt-nobidir, rbt-nostate, rbt-none)."""
    hc: HCConfig = HCConfig()
    rnd: RNDConfig = RNDConfig()
    shaping: ShapingConfig = ShapingConfig()
    """Our BiPaRS-MGL variant (rlbr/methods/shaping.py)."""
    lirpg: LIRPGConfig = LIRPGConfig()
    """PPO with a learned intrinsic reward; run it with --start-steps 0 (rlbr/methods/lirpg.py)."""

    @property
    def checkpoint_steps(self) -> int:
        """The step cadence of checkpoints: checkpoint_every, or a tenth of the budget."""
        return self.checkpoint_every or max(self.steps // 10, 1)


NOT_RESULTS = ("out", "resume", "no_progress", "wandb", "checkpoint_every", "checkpoint_minutes")
"""Fields that change where and how a run is shown and saved, never what it computes: they are
no part of a run's identity, and a resumed run may change them."""

PROFILES = {
    "default": {},
    # methods.md §3.5 and §5: 1e4 random steps, bursts of 1000 updates every 1000 steps, 1e6 steps.
    "paper": {"steps": 1_000_000, "start_steps": 10_000, "update_every": 1000, "rbt": rbt.PAPER,
              "shaping": shaping.PAPER, "diaster": diaster.PAPER},
}


def apply_profile(config: TrainConfig, profile: str) -> TrainConfig:
    """The profile's values on top of the dataclass defaults (the command line goes on top)."""
    if profile not in PROFILES:
        raise RlbrError(f"unknown profile {profile!r} (choose from {', '.join(PROFILES)})")
    return dataclasses.replace(config, profile=profile, **PROFILES[profile])


def _number(value) -> float | int | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, str):  # YAML 1.1 reads 3e-4 and 1e6 as strings
        try:
            return float(value)
        except ValueError:
            return None
    return None


def _type_name(hint) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


def coerce(value, hint):
    """`value` as a config field of type `hint`, or RlbrError saying what was expected."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is not type(None):
                with contextlib.suppress(RlbrError):
                    return coerce(value, arg)
    elif origin is tuple:
        if isinstance(value, (list, tuple)):
            kinds = [args[0]] * len(value) if args[1:] == (Ellipsis,) else list(args)
            if len(kinds) == len(value):
                return tuple(coerce(v, k) for v, k in zip(value, kinds))
    elif origin is typing.Literal:
        if value in args:
            return value
    elif dataclasses.is_dataclass(hint):
        if isinstance(value, dict):
            return from_dict(hint, value)
    elif hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        number = _number(value)
        if number is not None and float(number).is_integer():
            return int(number)
    elif hint is float:
        number = _number(value)
        if number is not None:
            return float(number)
    elif hint is str:
        if isinstance(value, str):
            return value
    else:
        raise RlbrError(f"fields of type {_type_name(hint)} cannot be set from a spec")
    raise RlbrError(f"expected {_type_name(hint)}, got {value!r}")


def from_dict(cls, data: dict):
    """A (nested) config dataclass from plain data, e.g. dataclasses.asdict of one."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    values = {}
    for key, value in data.items():
        if key not in names:
            raise RlbrError(f"unknown field {key!r} of {cls.__name__} (fields: {', '.join(names)})")
        try:
            values[key] = coerce(value, hints[key])
        except RlbrError as e:
            raise RlbrError(f"{key}: {e}") from None
    return cls(**values)


def with_field(obj, dotted: str, value):
    """A copy of the config dataclass `obj` with the (dotted, nested) field set to `value`."""
    head, _, rest = dotted.partition(".")
    names = [f.name for f in dataclasses.fields(obj)]
    if head not in names:
        raise RlbrError(f"unknown field {head!r} of {type(obj).__name__} (fields: {', '.join(names)})")
    current = getattr(obj, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise RlbrError(f"{head!r} is a single value, it has no field {rest!r}")
        return dataclasses.replace(obj, **{head: with_field(current, rest, value)})
    if dataclasses.is_dataclass(current):
        raise RlbrError(f"{head!r} is a group of settings: set its fields, e.g. {head}.NAME: VALUE")
    return dataclasses.replace(obj, **{head: coerce(value, typing.get_type_hints(type(obj))[head])})


def with_assignment(obj, item: str):
    """`with_field` from a command-line "FIELD=VALUE", the value read as YAML (as in a spec)."""
    dotted, sep, value = item.partition("=")
    if not sep:
        raise RlbrError(f"expected FIELD=VALUE, got {item!r}")
    return with_field(obj, dotted, yaml.safe_load(value))


METHOD_SECTIONS = ("rrd", "diaster", "lrr", "rbt", "hc", "rnd", "shaping", "lirpg")
"""The TrainConfig fields that hold one method's settings each (Method.section)."""
OWN_SETTINGS = "method_settings"
"""The TrainConfig field of the settings of a method of your own (Method.Settings)."""


def registered(method: str) -> type[Method] | None:
    """The class of a --method value that is registered already (MODULE:NAME by its NAME)."""
    return METHODS.get(method.rpartition(":")[2])


def uses_section(method: str, section: str) -> bool:
    """Whether a method reads a nested config section (`sac`, and its own: `rbt` for rbt-none)
    or, for OWN_SETTINGS, --method-settings. A method not registered (yet) reads only `sac`."""
    cls = registered(method)
    if section == OWN_SETTINGS:
        return cls is not None and cls.Settings is not None
    return section == "sac" or (cls is not None and cls.section == section)


def own_settings(cls: type[Method], items: tuple[str, ...]):
    """The settings a method of your own is built with: its `Settings` dataclass with each
    FIELD=VALUE of --method-settings applied (None for a method without one, which takes none)."""
    if cls.Settings is None:
        if items:
            takes = f"its settings are --{cls.section}.FIELD" if cls.section else "it has none"
            raise RlbrError(f"--method-settings {' '.join(items)}: method {cls.name} declares no "
                            f"Settings dataclass ({takes})")
        return None
    settings = cls.Settings()
    for item in items:
        try:
            settings = with_assignment(settings, item)
        except RlbrError as e:
            raise RlbrError(f"--method-settings {item}: {e}") from None
    return settings


def refuse_unread_section(method: str, section: str, given: str) -> None:
    """A setting of another method's section (--rbt.layers 4 with --method uniform) would be
    ignored without a word, and the run taken for one of that method: refuse it, naming the
    setting as the user gave it (`given`). A method not registered yet (MODULE:NAME before its
    import) is not checked."""
    if registered(method) and section in METHOD_SECTIONS and not uses_section(method, section):
        readers = [name for name, cls in METHODS.items() if cls.section == section]
        raise RlbrError(f"{given} is a setting of {', '.join(readers)}, and --method {method} "
                        f"does not read it: give --method {readers[0]} or drop it")


def recorded(config: TrainConfig) -> dict:
    """The config as spec.json records it: every run field, `sac`, and only the chosen method's
    own section (the other methods' sections take no part in the run)."""
    data = dataclasses.asdict(config)
    return {k: v for k, v in data.items()
            if k not in (*METHOD_SECTIONS, OWN_SETTINGS) or uses_section(config.method, k)}


def run_facts(config: TrainConfig, spec: BagSpec | None = None) -> RunFacts:
    """What a method reads of the run besides its section; `spec` is the parsed `config.bags`
    where the caller holds it already."""
    return RunFacts(seed=config.seed, bags=parse_bags(config.bags) if spec is None else spec,
                    bag_reward=parse_bag_reward(config.bag_reward), sac=config.sac,
                    reward_norm=config.reward_norm, update_every=config.update_every,
                    updates_per_step=config.updates_per_step, buffer_size=config.buffer_size)


def build_method(config: TrainConfig, obs_dim: int, act_dim: int,
                 spec: BagSpec | None = None) -> Method:
    """The run's method, built from its own config section and the run facts it reads."""
    cls = get_method(config.method)
    if cls.section:
        settings = getattr(config, cls.section)
    else:
        settings = own_settings(cls, config.method_settings)
    return cls(settings, run_facts(config, spec), obs_dim, act_dim)


SAVED_BEFORE_FIELD = {"rbt": {"time_embedding": True, "readout_interval": 1,
                              "least_squares_readout": False, "step_inputs": False}}
"""Fields whose default changed after runs were saved without them: the value those runs had."""


def saved_fields(data: dict) -> dict:
    """A run's saved config (spec.json) with the fields of SAVED_BEFORE_FIELD it lacks filled in,
    in the sections its method reads (elsewhere they were never used)."""
    data = dict(data)
    for section, fields in SAVED_BEFORE_FIELD.items():
        if isinstance(data.get(section), dict) and uses_section(data.get("method", ""), section):
            data[section] = {**fields, **data[section]}
    return data


def from_saved(data: dict) -> TrainConfig:
    """A TrainConfig from a run's spec.json: fields added since it was written take their
    defaults, except as saved_fields says."""
    return from_dict(TrainConfig, saved_fields(data))


POSITIVE = ("steps", "update_every", "eval_every", "eval_episodes", "log_every", "buffer_size",
            "checkpoint_every", "checkpoint_minutes")
UNIT_INTERVAL = ("gamma", "tau", "gae_lambda", "dropout")


def flag(name: str) -> str:
    """The command-line flag of a (dotted) config field."""
    return "--" + name.replace("_", "-")


def check_values(config: TrainConfig) -> None:
    """Refuse values that would crash a run later or train nothing, one line naming the flag:
    the budget and cadences, the seed, and in every section finite numbers, non-negative counts,
    positive layer widths, batch sizes and learning rates, and discounts within [0, 1]."""
    for name in POSITIVE:
        value = getattr(config, name)
        if value is not None and not value > 0:
            raise RlbrError(f"{flag(name)} must be positive, got {value}")
    if config.seed < 0:
        raise RlbrError(f"--seed must be >= 0, got {config.seed}")
    if not 0 <= config.start_steps <= config.steps:
        raise RlbrError(f"--start-steps must be within [0, --steps = {config.steps}] (the run "
                        f"acts at random for that many steps before it learns), got "
                        f"{config.start_steps}")
    if not config.updates_per_step >= 0:
        raise RlbrError(f"--updates-per-step must not be negative, got {config.updates_per_step}")
    for section in dataclasses.fields(config):
        value = getattr(config, section.name)
        if dataclasses.is_dataclass(value):
            for field in dataclasses.fields(value):
                _check_section_value(f"{section.name}.{field.name}", getattr(value, field.name))


def _check_section_value(name: str, value) -> None:
    field = name.rpartition(".")[2]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return
    if isinstance(value, tuple):
        if any(isinstance(v, int) and v < 1 for v in value):
            raise RlbrError(f"{flag(name)} takes positive sizes, got {' '.join(map(str, value))}")
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise RlbrError(f"{flag(name)} must be a finite number, got {value}")
    if isinstance(value, int) and value < 0:
        raise RlbrError(f"{flag(name)} must not be negative, got {value}")
    if (field.endswith("lr") or field == "batch_size") and value <= 0:
        raise RlbrError(f"{flag(name)} must be positive, got {value}")
    if field in UNIT_INTERVAL and not 0 <= value <= 1:
        raise RlbrError(f"{flag(name)} must be within [0, 1], got {value}")


def flat(data: dict, prefix: str = "") -> dict:
    """Nested config data as {dotted.name: value}."""
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(flat(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def resumed_config(config: TrainConfig, saved: dict) -> TrainConfig:
    """The config a run resumes with: its saved one (`saved`, spec.json's), with this session's
    fields of NOT_RESULTS and its --steps where that is larger (the run is extended). Any other
    field of `config` that differs from the saved run is refused, naming its flag (the sections
    of methods other than the run's are never read, and not compared)."""
    restored = from_saved(saved)
    ours, theirs = flat(recorded(config)), flat(recorded(restored))  # other methods' sections: unused
    changed = [name for name, value in ours.items() if name not in NOT_RESULTS + ("steps",)
               and value != theirs[name]]
    if changed:
        name = changed[0]
        raise RlbrError(f"{flag(name)} {_shown(ours[name])} differs from the run's "
                        f"{_shown(theirs[name])} (its spec.json); a resumed run keeps its "
                        "config: drop the flag, or choose another --out for a new run"
                        + (f" ({len(changed) - 1} more differ)" if len(changed) > 1 else ""))
    if config.steps < restored.steps:
        raise RlbrError(f"--steps {config.steps} is below the run's budget of {restored.steps} "
                        "steps; a run is extended, never shortened")
    return dataclasses.replace(restored, steps=config.steps,
                               **{name: getattr(config, name) for name in NOT_RESULTS})


def _shown(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
