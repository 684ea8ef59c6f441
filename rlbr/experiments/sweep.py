"""`rlbr sweep SPEC.yaml`: a grid of training runs, checked whole before any of it runs, then run
idempotently on this machine (`local`) or on a SLURM cluster (`slurm`, through submitit).

The spec (design.md, "Sweep spec"):

    name: table-a                      # optional; default: the file's stem
    envs: [Ant-v5, Hopper-v5]          # required, like bags, methods, seeds and steps
    bags: [narrow, broad]
    methods: [sac, ircr, rbt]
    seeds: [0, 1, 2]
    steps: 1000000
    profile: paper                     # optional: a TrainConfig profile (default: default)
    overrides: {eval_every: 5000, sac.hidden_dims: [256, 256]}   # any TrainConfig field, nested
    vary: {rbt.min_window: [100, 500]} # optional: a grid over fields; each value set gets its
                                       # own tree <out>/<field>=<value>,.../<env>/<bags>/...
    slurm: {time: 240, cpus: 4, gpus: 1, runs_per_job: 4}       # optional, see SlurmOptions

Every run is `<out>/[<variant>/]<env>/<bags>/<method>/seed<k>/`, with a stable id: a hash of its
resolved config (out and display flags aside). Rerunning a sweep skips finished runs, resumes
interrupted ones from their checkpoints (a run that died before its first checkpoint restarts
from scratch), and leaves failed ones alone unless `--retry-failed` (they resume from their last
checkpoint: the loop is deterministic, so only a fix or a transient fault changes the outcome).
A run directory that holds a different config refuses the whole sweep.

`--dry-run` lists every run with its status and runs nothing.

`--scale F` (or `--steps N`, i.e. F = N / steps) shrinks a spec for a CPU: steps, start_steps,
checkpoint_every and log_every are multiplied by F; eval_every too, but never below steps / 20,
so that a scaled run spends its time training rather than evaluating. update_every and the
methods' own cadences are not scaled: they shape the algorithm (e.g. the paper's 1000-update
bursts), not the budget.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import itertools
import json
import os
import signal
import subprocess
import sys
import time
import typing
from collections import deque
from pathlib import Path

import tyro
import yaml

from rlbr.errors import RlbrError
from rlbr.train.config import (NOT_RESULTS, PROFILES, TrainConfig, apply_profile, coerce,
                               flat, from_dict, saved_fields)
from rlbr.train.rundir import RESTARTED, run_path, start_over, write_json

REQUIRED = ("envs", "bags", "methods", "seeds", "steps")
OPTIONAL = ("name", "profile", "overrides", "vary", "slurm")
GRID_FIELDS = {"env": "envs", "bags": "bags", "method": "methods", "seed": "seeds",
               "steps": "steps", "profile": "profile"}
OWN_FIELDS = ("out", "resume", "no_progress")
"""Set by `rlbr sweep` itself."""
SCALED = ("steps", "start_steps", "checkpoint_every", "log_every", "eval_every")
MAX_SCALED_EVALS = 20
INTERRUPTED = {128 + signal.SIGINT, 128 + signal.SIGTERM, -signal.SIGINT, -signal.SIGTERM}
"""Exit codes of a run that stopped on a signal after writing its checkpoint."""
CACHE = ".jax-cache"
"""The sweep's XLA compilation cache, under --out."""
SIGNAL_GRACE_S = 150
"""How long a SLURM job whose runs were stopped from outside waits for submitit's requeue signal
(SIGUSR2 follows a preemption's SIGTERM, and the time-limit signal comes 90 s early)."""


# --------------------------------------------------------------------- typed values from YAML/JSON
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


def identity(config: TrainConfig) -> dict:
    """What makes a run this run: its resolved config without the fields that change only where
    and how it is shown and saved (config.NOT_RESULTS, e.g. its checkpoint cadence), as JSON."""
    data = json.loads(json.dumps(dataclasses.asdict(config)))
    return {k: v for k, v in data.items() if k not in NOT_RESULTS}


# --------------------------------------------------------------------------------- runs and the grid
@dataclasses.dataclass(frozen=True)
class SlurmOptions:
    """Resources of one SLURM job. From the spec's `slurm:` block, with the command line on top."""

    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    time: int = 60
    """Minutes per job; a job that runs out of time requeues itself and its runs resume."""
    cpus: int = 1
    """CPUs per job, shared by its runs (each pinned to its share)."""
    gpus: int = 0
    """GPUs per job, shared by its runs (JAX preallocation is off)."""
    mem: str | None = None
    """Memory per job in sbatch's form, e.g. 16G."""
    runs_per_job: int = 1
    """Runs side by side in one job, e.g. several small runs on one GPU."""
    array_parallelism: int = 256
    """Jobs of the array that may run at once."""


@dataclasses.dataclass(frozen=True)
class Run:
    config: TrainConfig
    variant: str = ""
    """The `vary` values of this run ("" without `vary`): also the first level under --out."""

    @property
    def dir(self) -> Path:
        c = self.config
        return run_path(c.out, c.env, c.bags, c.method, c.seed)

    @property
    def name(self) -> str:
        """The run's directory under --out, as on disk (dmc:cheetah-run is dmc_cheetah-run)."""
        c = self.config
        return str(run_path(self.variant, c.env, c.bags, c.method, c.seed))

    @property
    def id(self) -> str:
        text = json.dumps(identity(self.config), sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:10]


@dataclasses.dataclass
class Sweep:
    name: str
    spec: Path
    out: Path
    runs: list[Run]
    slurm: SlurmOptions


class _Doc:
    """The spec file composed by PyYAML: nodes carry the line they came from."""

    def __init__(self, path: Path):
        self.path = path
        try:
            text = path.read_text()
        except OSError as e:
            raise RlbrError(f"cannot read sweep spec {path}: {e.strerror}") from None
        self.loader = yaml.SafeLoader(text)
        try:
            self.root = self.loader.get_single_node()
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            line = mark.line + 1 if mark else 1
            raise RlbrError(f"{path}:{line}: not valid YAML: {getattr(e, 'problem', e)}") from None
        if not isinstance(self.root, yaml.MappingNode):
            raise RlbrError(f"{path}:1: a sweep spec is a mapping with keys {', '.join(REQUIRED)}")

    def error(self, node, key: str, problem: str) -> RlbrError:
        return RlbrError(f"{self.path}:{node.start_mark.line + 1}: {key}: {problem}")

    def value(self, node, key: str):
        try:
            return self.loader.construct_object(node, deep=True)
        except yaml.YAMLError as e:
            raise self.error(node, key, f"not valid YAML: {getattr(e, 'problem', e)}") from None

    def mapping(self, node, key: str) -> dict[str, tuple]:
        """{key: (key node, value node)}, refusing non-string and repeated keys."""
        if not isinstance(node, yaml.MappingNode):
            raise self.error(node, key, "expected a mapping of keys to values")
        out = {}
        for k, v in node.value:
            name = self.value(k, key)
            where = f"{key}.{name}" if key else str(name)
            if not isinstance(name, str):
                raise self.error(k, where, "keys must be names")
            if name in out:
                raise self.error(k, where, "given twice")
            out[name] = (k, v)
        return out

    def leaves(self, node, key: str, prefix: str = "") -> list[tuple[str, object, object]]:
        """(dotted key, key node, value node) of a nested mapping such as `overrides`."""
        out = []
        for name, (k, v) in self.mapping(node, key + ("." + prefix[:-1] if prefix else "")).items():
            if isinstance(v, yaml.MappingNode):
                out += self.leaves(v, key, f"{prefix}{name}.")
            else:
                out.append((prefix + name, k, v))
        seen = set()
        for dotted, k, _ in out:
            if dotted in seen:
                raise self.error(k, f"{key}.{dotted}", "given twice")
            seen.add(dotted)
        return out

    def items(self, node, key: str, kind: type) -> list[tuple[object, object]]:
        """(value, node) of each item of a non-empty list of `kind`s without repeats."""
        if not isinstance(node, yaml.SequenceNode):
            raise self.error(node, key, f"expected a list, e.g. {key}: [...]")
        if not node.value:
            raise self.error(node, key, "empty list: the grid has no runs")
        out, seen = [], set()
        for item in node.value:
            value = self.value(item, key)
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise self.error(item, key, f"expected {kind.__name__} items, got {value!r}")
            if json.dumps(value) in seen:
                raise self.error(item, key, f"{value!r} is listed twice")
            seen.add(json.dumps(value))
            out.append((value, item))
        return out


def load_sweep(spec: str | Path, out: str | Path | None = None, scale: float | None = None,
               steps: int | None = None) -> Sweep:
    """Parse and check a sweep spec, and expand it into runs. Every refusal names the line and key.
    Environments are built once each to check them."""
    from rlbr.bags import parse_bags
    from rlbr.envs import make_env
    from rlbr.methods import get_method
    from rlbr.train.loop import check_bag_reward, check_reward_norm, validate

    doc = _Doc(Path(spec))
    top = doc.mapping(doc.root, "")
    for key, (k, _) in top.items():
        if key not in REQUIRED + OPTIONAL:
            raise doc.error(k, key, f"unknown key (a sweep spec has {', '.join(REQUIRED + OPTIONAL)})")
    for key in REQUIRED:
        if key not in top:
            raise RlbrError(f"{doc.path}:1: {key}: missing (required: {', '.join(REQUIRED)})")

    envs = doc.items(top["envs"][1], "envs", str)
    for env, node in envs:
        try:
            make_env(env).close()
        except RlbrError as e:
            raise doc.error(node, "envs", str(e)) from None
    bags = doc.items(top["bags"][1], "bags", str)
    for text, node in bags:
        try:
            parse_bags(text)
        except RlbrError as e:
            raise doc.error(node, "bags", str(e)) from None
    methods = doc.items(top["methods"][1], "methods", str)
    for method, node in methods:
        try:
            get_method(method)
        except RlbrError as e:
            raise doc.error(node, "methods", str(e)) from None
    seeds = doc.items(top["seeds"][1], "seeds", int)
    for seed, node in seeds:
        if seed < 0:
            raise doc.error(node, "seeds", f"seeds are >= 0, got {seed}")

    def scalar(key: str, hint, default):
        if key not in top:
            return default
        node = top[key][1]
        try:
            return coerce(doc.value(node, key), hint)
        except RlbrError as e:
            raise doc.error(node, key, str(e)) from None

    spec_steps = scalar("steps", int, None)
    if spec_steps <= 0:
        raise doc.error(top["steps"][1], "steps", f"must be positive, got {spec_steps}")
    name = scalar("name", str, doc.path.stem)
    if not name or "/" in name:
        raise doc.error(top["name"][1], "name", f"a name without '/', got {name!r}")
    profile = scalar("profile", str, "default")
    if profile not in PROFILES:
        raise doc.error(top["profile"][1], "profile", f"unknown profile {profile!r} "
                        f"(choose from {', '.join(PROFILES)})")

    def override(config: TrainConfig, block: str, key: str, value, node) -> TrainConfig:
        field, where = key.partition(".")[0], f"{block}.{key}"
        if field in GRID_FIELDS:
            raise doc.error(node, where, f"set by the grid: use the spec's key {GRID_FIELDS[field]!r}")
        if field in OWN_FIELDS:
            raise doc.error(node, where, "set by rlbr sweep itself")
        try:
            return with_field(config, key, value)
        except RlbrError as e:
            raise doc.error(node, where, str(e)) from None

    base = dataclasses.replace(apply_profile(TrainConfig(), profile), steps=spec_steps)
    settings_line = top["steps"][0]
    if "overrides" in top:
        settings_line = top["overrides"][0]
        for key, k, v in doc.leaves(top["overrides"][1], "overrides"):
            base = override(base, "overrides", key, doc.value(v, key), k)

    variants = [("", base)]
    if "vary" in top:
        axes = []
        for key, k, v in doc.leaves(top["vary"][1], "vary"):
            axes.append([(f"{key}={json.dumps(value, separators=(',', ':'))}",
                          key, value, node) for value, node in doc.items(v, f"vary.{key}", object)])
        variants = []
        for combination in itertools.product(*axes):
            config = base
            for _, key, value, node in combination:
                config = override(config, "vary", key, value, node)
            variants.append((",".join(label for label, *_ in combination), config))

    if steps is not None:
        if steps <= 0:
            raise RlbrError(f"--steps must be positive, got {steps}")
        scale = steps / spec_steps
    if scale is not None and scale <= 0:
        raise RlbrError(f"--scale must be positive, got {scale}")
    root = Path(out) if out is not None else Path("runs") / name
    runs = []
    for label, config in variants:
        if scale is not None:
            config = scaled(config, scale)
        try:  # cadences and budget; env, bags and methods were checked above, with their lines
            validate(dataclasses.replace(config, env=envs[0][0], bags=bags[0][0], method="sac"))
        except RlbrError as e:
            raise RlbrError(f"{doc.path}:{settings_line.start_mark.line + 1}: "
                            f"{settings_line.value}: {e}") from None
        for method, node in methods:
            try:
                check_reward_norm(config.reward_norm, method)
                check_bag_reward(config.bag_reward, method)
            except RlbrError as e:
                raise doc.error(node, "methods", str(e)) from None
        for (env, _), (bag, _), (method, _), (seed, _) in itertools.product(envs, bags, methods, seeds):
            runs.append(Run(dataclasses.replace(
                config, env=env, bags=bag, method=method, seed=seed,
                out=str(root / label if label else root), resume=True, no_progress=True), label))

    slurm = SlurmOptions()
    if "slurm" in top:
        for key, (k, v) in doc.mapping(top["slurm"][1], "slurm").items():
            try:
                slurm = with_field(slurm, key, doc.value(v, key))
            except RlbrError as e:
                raise doc.error(k, f"slurm.{key}", str(e)) from None
            least = 0 if key == "gpus" else 1
            if isinstance(getattr(slurm, key), int) and getattr(slurm, key) < least:
                raise doc.error(k, f"slurm.{key}", f"must be >= {least}, got {getattr(slurm, key)}")
    return Sweep(name, doc.path, root, runs, slurm)


def scaled(config: TrainConfig, factor: float) -> TrainConfig:
    """The run `factor` times as long, its step cadences alike (see the module docstring)."""
    values = {name: max(round(getattr(config, name) * factor), 1) for name in SCALED
              if getattr(config, name) is not None}  # checkpoint_every None: a tenth of steps
    values["start_steps"] = round(config.start_steps * factor)
    values["eval_every"] = max(values["eval_every"], -(-values["steps"] // MAX_SCALED_EVALS))
    return dataclasses.replace(config, **values)


# ------------------------------------------------------------------------------ state on disk
def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_status(run: Run) -> str:
    """done, failed, partial (started: it resumes or restarts), new, or conflict (the directory
    holds a run with another config)."""
    spec = _read_json(run.dir / "spec.json")
    if spec is not None and _differences(run, spec.get("config", {})):
        return "conflict"
    summary = _read_json(run.dir / "summary.json") or {}
    if summary.get("status") == "finished":
        return "done"
    if summary.get("status") == "failed":
        return "failed"
    if spec is not None or (run.dir / "checkpoint" / "checkpoint.json").exists():
        return "partial"
    return "new"


def _differences(run: Run, saved: dict) -> list[str]:
    """Fields where a saved config differs from the run's (fields it does not record are new
    since it was written, and do not count, unless config.saved_fields knows their old value)."""
    ours = flat(identity(run.config))
    theirs = flat({k: v for k, v in saved_fields(saved).items() if k not in NOT_RESULTS})
    return [f"{k}: {ours[k]!r} here, {theirs[k]!r} there"
            for k in ours if k in theirs and ours[k] != theirs[k]]


def _prepare(run: Run) -> None:
    """Make a run directory ready to (re)start: a run without a checkpoint starts over (its
    partial logs would otherwise be appended to), and a retried failure loses its failed summary."""
    if not (run.dir / "checkpoint" / "checkpoint.json").exists():
        start_over(run.dir, ("spec.json", *RESTARTED))
    elif (_read_json(run.dir / "summary.json") or {}).get("status") == "failed":
        (run.dir / "summary.json").unlink()


def _tail(path: Path, lines: int = 5) -> list[str]:
    try:
        with open(path, "rb") as f:
            f.seek(max(f.seek(0, os.SEEK_END) - 8192, 0))
            text = f.read().decode(errors="replace")
    except OSError:
        return []
    # tqdm and the live line redraw with \r: keep what a terminal would show
    shown = [part.rsplit("\r", 1)[-1].rstrip() for part in text.splitlines()]
    return [line for line in shown if line.strip()][-lines:]


def _last_step(run: Run) -> int:
    """How far a run has got, from the last rows of its logs."""
    step = 0
    for name in ("train.csv", "eval.csv"):
        for line in _tail(run.dir / name, 1):
            with contextlib.suppress(ValueError):
                step = max(step, int(line.split(",", 1)[0]))
    return step


def write_manifest(sweep: Sweep) -> Path:
    """<out>/<name>.sweep.json: every run of the grid, so that `rlbr report` can show the runs
    that never started instead of silently leaving them out."""
    path = sweep.out / f"{sweep.name}.sweep.json"
    sweep.out.mkdir(parents=True, exist_ok=True)
    write_json(path, {"name": sweep.name, "spec": str(sweep.spec), "runs": [
        {"id": r.id, "name": r.name, "dir": str(r.dir.relative_to(sweep.out)),
         "variant": r.variant, "config": dataclasses.asdict(r.config)} for r in sweep.runs]})
    return path


# ------------------------------------------------------------------------- the local executor
@dataclasses.dataclass
class Outcome:
    run: Run
    status: str
    """done, failed or partial."""
    exit_code: int
    process_s: float
    """Wall time of the run's process, start-up included."""
    fresh: bool
    """The run started from nothing (its summary's wall_s is then this session's)."""


@dataclasses.dataclass
class _Child:
    run: Run
    proc: subprocess.Popen
    log: typing.IO
    cpus: list[int] | None
    started: float
    fresh: bool


@contextlib.contextmanager
def _usr2_blocked():
    """Children start with SIGUSR2 blocked: SLURM signals every process of a job step, and
    SIGUSR2 (submitit's requeue signal) would kill a run before it could checkpoint. The job
    stops its runs itself, with SIGTERM."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR2})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _run_env(threads: int, cache: Path | None) -> dict[str, str]:
    """The environment of one run: thread pools sized to its share of the cores, no GPU memory
    preallocation (so that runs can share a device), and a persistent XLA compilation cache
    shared by the sweep's runs: a run whose shapes an earlier run compiled starts in a second or
    two instead of ten (a user's own JAX_COMPILATION_CACHE_DIR wins)."""
    env = dict(os.environ)
    if cache is not None:
        env.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache))
        env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        env.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(threads)
    if threads == 1:
        flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return env


class LocalPool:
    """Runs as child processes, at most `max_parallel` at a time. When they fit, each child is
    pinned to its own share of this process's cores; its output goes to <run dir>/stdout.log."""

    def __init__(self, runs: list[Run], max_parallel: int, cache: Path | None = None,
                 label: str = "sweep", live: bool | None = None, done_before: int = 0):
        if max_parallel < 1:
            raise RlbrError(f"--max-parallel must be >= 1, got {max_parallel}")
        self.pending = deque(runs)
        self.max_parallel = max_parallel
        cores = sorted(os.sched_getaffinity(0))
        per_run = len(cores) // max_parallel
        self.slots: list[list[int] | None] = (
            [cores[i * per_run:(i + 1) * per_run] for i in range(max_parallel)] if per_run
            else [None] * max_parallel)
        self.threads = max(per_run, 1)
        self.cache = cache
        self.running: dict[int, _Child] = {}
        self.outcomes: list[Outcome] = []
        self.stop_signal: int | None = None
        self.label, self.done_before = label, done_before
        self.live = sys.stderr.isatty() if live is None else live
        self.total_steps = sum(r.config.steps for r in runs)
        self.steps_before = {r.id: _last_step(r) for r in runs}
        self.started = time.perf_counter()
        self.last_line = 0.0

    # --- control ----------------------------------------------------------------------------
    def run(self) -> list[Outcome]:
        while self.pending or self.running:
            free = [i for i in range(self.max_parallel) if i not in self.running]
            while free and self.pending and self.stop_signal is None:
                self._start(self.pending.popleft(), free.pop(0))
            self._reap()
            if self.stop_signal is not None and not self.running:
                break
            self._show()
            time.sleep(0.2)
        self._show(force=True)
        if self.live:
            print(file=sys.stderr)
        return self.outcomes

    def stop(self, signum: int) -> None:
        """Ask every running run to checkpoint and stop; start no new ones."""
        self.stop_signal = signum
        for child in self.running.values():
            child.proc.send_signal(signal.SIGTERM)

    def wait(self) -> None:
        for child in list(self.running.values()):
            child.proc.wait()
        self._reap()

    # --- children ---------------------------------------------------------------------------
    def _start(self, run: Run, slot: int) -> None:
        fresh = run_status(run) == "new"
        _prepare(run)
        run.dir.mkdir(parents=True, exist_ok=True)
        cpus = self.slots[slot]
        log = open(run.dir / "stdout.log", "a")  # noqa: SIM115 (closed when the run ends)
        log.write(f"=== rlbr sweep {time.strftime('%Y-%m-%d %H:%M:%S')}: {run.name} [{run.id}]"
                  f"{' on cpus ' + ','.join(map(str, cpus)) if cpus else ''}\n")
        log.flush()
        command = [sys.executable, "-m", "rlbr.experiments.sweep",
                   *(["--cpus", ",".join(map(str, cpus))] if cpus else []),
                   json.dumps(dataclasses.asdict(run.config))]
        with _usr2_blocked():
            proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, env=_run_env(self.threads, self.cache),
                                    start_new_session=True)
        self.running[slot] = _Child(run, proc, log, cpus, time.perf_counter(), fresh)

    def _reap(self) -> None:
        for slot, child in list(self.running.items()):
            code = child.proc.poll()
            if code is None:
                continue
            del self.running[slot]
            child.log.close()
            self.outcomes.append(self._outcome(child, code))
            self._event(self.outcomes[-1])

    def _outcome(self, child: _Child, code: int) -> Outcome:
        run = child.run
        summary = _read_json(run.dir / "summary.json") or {}
        if code == 0 and summary.get("status") == "finished":
            status = "done"
        elif code in INTERRUPTED:
            status = "partial"
        else:
            status = "failed"
            if summary.get("status") != "failed":  # a crash, not an error the loop reported
                why = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
                lines = _tail(run.dir / "stdout.log", 1)
                write_json(run.dir / "summary.json", {
                    "status": "failed", "error": f"{why}: {lines[-1] if lines else 'no output'}",
                    "exit_code": code, "env_step": _last_step(run)})
        return Outcome(run, status, code, time.perf_counter() - child.started, child.fresh)

    # --- what the user sees ---------------------------------------------------------------
    def _event(self, outcome: Outcome) -> None:
        if outcome.status == "failed":
            text = f"failed  {outcome.run.name} (exit {outcome.exit_code}); log {outcome.run.dir}/stdout.log"
        elif outcome.status == "partial":
            text = f"stopped {outcome.run.name} at step {_last_step(outcome.run)} (checkpointed)"
        else:
            summary = _read_json(outcome.run.dir / "summary.json") or {}
            text = (f"done    {outcome.run.name}: final return {summary.get('final_return', float('nan')):.2f}"
                    f" in {outcome.process_s:.0f} s")
        print(("\r\x1b[K" if self.live else "") + text, file=sys.stderr, flush=True)
        self._show(force=self.live)

    def _show(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last_line < (1.0 if self.live else 30.0):
            return
        self.last_line = now
        counts = {s: sum(o.status == s for o in self.outcomes) for s in ("done", "failed", "partial")}
        progress = {o.run.id: o.run.config.steps if o.status == "done" else _last_step(o.run)
                    for o in self.outcomes}
        progress.update({c.run.id: _last_step(c.run) for c in self.running.values()})
        steps = sum(progress.get(r, before) for r, before in self.steps_before.items())
        elapsed = now - self.started
        rate = (steps - sum(self.steps_before.values())) / max(elapsed, 1e-9)
        eta = f", ETA {_duration((self.total_steps - steps) / rate)}" if rate > 0 else ""
        stopped = f", {counts['partial']} stopped" if counts["partial"] else ""
        line = (f"[{self.label}] {counts['done'] + self.done_before} done, {len(self.running)} "
                f"running, {counts['failed']} failed, {len(self.pending)} pending{stopped} | "
                f"{steps / max(self.total_steps, 1):.0%} of steps, {_duration(elapsed)}{eta}")
        print(("\r\x1b[K" + line) if self.live else line, end="" if self.live else "\n",
              file=sys.stderr, flush=True)


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"


# ------------------------------------------------------------------------- the SLURM executor
class SlurmJob:
    """One SLURM job: its runs side by side, sharing the job's CPUs and GPUs. When the job is
    preempted or about to run out of time, submitit calls `checkpoint`: the runs checkpoint and
    stop, and the job is requeued as a copy of itself, whose runs resume."""

    def __init__(self, runs: list[tuple[dict, str]], cache: str):
        self.runs, self.cache = runs, cache
        self._pool: LocalPool | None = None

    def __call__(self) -> dict[str, str]:
        runs = [Run(from_dict(TrainConfig, config), variant) for config, variant in self.runs]
        todo = [r for r in runs if run_status(r) in ("new", "partial")]
        self._pool = LocalPool(todo, max(len(todo), 1), Path(self.cache), live=False)
        outcomes = self._pool.run()
        if any(o.status == "partial" for o in outcomes):
            time.sleep(SIGNAL_GRACE_S)  # stopped from outside: let submitit's signal requeue us
        return {o.run.name: o.status for o in outcomes}

    def checkpoint(self, *args, **kwargs):
        import submitit

        if self._pool is not None:
            self._pool.stop(signal.SIGTERM)
            self._pool.wait()
        return submitit.helpers.DelayedSubmission(SlurmJob(self.runs, self.cache))


def submit_slurm(sweep: Sweep, runs: list[Run], options: SlurmOptions) -> list:
    """One job array: `runs_per_job` runs per job. Returns the submitit jobs."""
    import submitit

    executor = submitit.SlurmExecutor(folder=str(sweep.out / ".submitit" / "%j"))
    params = {"job_name": f"rlbr-{sweep.name}", "time": options.time,
              "cpus_per_task": options.cpus, "array_parallelism": options.array_parallelism,
              "partition": options.partition, "account": options.account, "qos": options.qos,
              "mem": options.mem, "gpus_per_node": options.gpus or None}
    executor.update_parameters(**{k: v for k, v in params.items() if v is not None})
    size = options.runs_per_job
    with executor.batch():
        jobs = [executor.submit(SlurmJob([(_absolute(r.config), r.variant) for r in runs[i:i + size]],
                                         str((sweep.out / CACHE).resolve())))
                for i in range(0, len(runs), size)]
    return jobs


def _absolute(config: TrainConfig) -> dict:
    """A config for a job, which need not start in this directory."""
    return dataclasses.asdict(dataclasses.replace(config, out=str(Path(config.out).resolve())))


def _queued(job_ids: set[str]) -> bool:
    """Whether SLURM still lists any of these jobs (pending, running, requeued)."""
    result = subprocess.run(["squeue", "-h", "-o", "%i", "-j", ",".join(sorted(job_ids))],
                            capture_output=True, text=True, check=False)
    return bool(result.stdout.strip())


def watch_slurm(sweep: Sweep, runs: list[Run], jobs: list, poll_s: float = 5.0) -> None:
    """Show progress from the run directories until SLURM has no job of this sweep left."""
    ids = {job.job_id.split("_")[0] for job in jobs}
    print(f"submitted {len(jobs)} job(s) as {', '.join(sorted(ids))}; logs in "
          f"{sweep.out / '.submitit'}", file=sys.stderr, flush=True)
    gone = 0
    while gone < 2:  # twice in a row: a requeued job can be briefly unlisted
        time.sleep(poll_s)
        gone = gone + 1 if not _queued(ids) else 0
        counts: dict[str, int] = {}
        for run in runs:
            status = run_status(run)
            counts[status] = counts.get(status, 0) + 1
        print(f"[{sweep.name}] " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())),
              file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------ command line
@dataclasses.dataclass
class SweepArgs:
    """Run a grid of training runs from a YAML spec; rerunning it continues where it stopped."""

    spec: typing.Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SPEC.yaml")]
    """The sweep spec (see experiments/*.yaml)."""
    out: str | None = None
    """Root of the run directories (default: runs/<spec name>)."""
    executor: typing.Literal["local", "slurm"] = "local"
    max_parallel: int | None = None
    """local: runs at a time (default: one per CPU core of this process)."""
    dry_run: bool = False
    """List every run and its status (done, partial, failed, new, ...) and run nothing."""
    scale: float | None = None
    """Shrink the budget and the step cadences by this factor (e.g. 0.01 for a CPU)."""
    steps: int | None = None
    """Scale so that each run has this many steps."""
    retry_failed: bool = False
    """Rerun failed runs (from their last checkpoint)."""
    partition: str | None = None
    """slurm: overrides the spec's slurm block, like the options below."""
    time: int | None = None
    """slurm: minutes per job."""
    cpus: int | None = None
    """slurm: CPUs per job."""
    gpus: int | None = None
    """slurm: GPUs per job."""
    mem: str | None = None
    """slurm: memory per job, e.g. 16G."""
    runs_per_job: int | None = None
    """slurm: runs side by side in one job."""


def cmd_sweep(argv: list[str]) -> int:
    args = tyro.cli(SweepArgs, args=argv, prog="rlbr sweep")
    sweep = load_sweep(args.spec, args.out, args.scale, args.steps)
    statuses = {r.id: run_status(r) for r in sweep.runs}
    if args.dry_run:
        print(f"sweep {sweep.name} ({sweep.spec}): {len(sweep.runs)} runs under {sweep.out}")
        for run in sweep.runs:
            print(f"  {statuses[run.id]:<8} {run.id}  {run.name}")
        print(_counts(statuses.values()))
        return 0
    conflicts = [r for r in sweep.runs if statuses[r.id] == "conflict"]
    if conflicts:
        spec = _read_json(conflicts[0].dir / "spec.json") or {}
        raise RlbrError(f"{len(conflicts)} run director{'ies hold runs' if len(conflicts) > 1 else 'y holds a run'}"
                        f" of another config, e.g. {conflicts[0].dir} "
                        f"({'; '.join(_differences(conflicts[0], spec.get('config', {}))[:3])}); "
                        "give another --out")
    wanted = {"new", "partial"} | ({"failed"} if args.retry_failed else set())
    # seed by seed: a sweep stopped part-way holds every cell of its grid at fewer seeds
    todo = sorted((r for r in sweep.runs if statuses[r.id] in wanted), key=lambda r: r.config.seed)
    for run in todo:
        if statuses[run.id] == "failed":
            _prepare(run)
    write_manifest(sweep)
    print(f"sweep {sweep.name}: {len(sweep.runs)} runs under {sweep.out}: {_counts(statuses.values())}; "
          f"running {len(todo)}", file=sys.stderr, flush=True)
    started = time.perf_counter()
    interrupted = None
    outcomes: list[Outcome] = []
    if args.executor == "local" and todo:
        pool = LocalPool(todo, args.max_parallel or len(os.sched_getaffinity(0)),
                         sweep.out / CACHE, sweep.name,
                         done_before=sum(s == "done" for s in statuses.values()))
        handlers = {s: signal.signal(s, lambda signum, _: pool.stop(signum))
                    for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            outcomes = pool.run()
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
        interrupted = pool.stop_signal
    elif todo:
        options = sweep.slurm
        for name in ("partition", "time", "cpus", "gpus", "mem", "runs_per_job"):
            if getattr(args, name) is not None:
                options = dataclasses.replace(options, **{name: getattr(args, name)})
        jobs = submit_slurm(sweep, todo, options)
        try:
            watch_slurm(sweep, todo, jobs)
        except KeyboardInterrupt:
            print(f"\nstopped watching; the jobs go on (squeue -n rlbr-{sweep.name}); rerun "
                  "this command to see where they are", file=sys.stderr)
            return 128 + signal.SIGINT
    return _finish(sweep, outcomes, time.perf_counter() - started, interrupted)


def _counts(statuses) -> str:
    counts: dict[str, int] = {}
    for status in statuses:
        counts[status] = counts.get(status, 0) + 1
    order = ("done", "partial", "failed", "new", "conflict")
    return ", ".join(f"{counts[s]} {s}" for s in order if s in counts)


def _finish(sweep: Sweep, outcomes: list[Outcome], wall_s: float, interrupted: int | None) -> int:
    """Print where the sweep stands, with the last lines of every failure, and its timing."""
    statuses = {r.id: run_status(r) for r in sweep.runs}
    print(f"sweep {sweep.name}: {_counts(statuses.values())}", file=sys.stderr)
    for run in sweep.runs:
        if statuses[run.id] == "failed":
            summary = _read_json(run.dir / "summary.json") or {}
            print(f"  failed {run.name} [{run.id}]: {summary.get('error', '?')}\n"
                  f"    log {run.dir / 'stdout.log'}:", file=sys.stderr)
            for line in _tail(run.dir / "stdout.log"):
                print(f"    | {line}", file=sys.stderr)
    if statuses and "failed" in statuses.values():
        print("  (failed runs are kept as they are; rerun with --retry-failed to retry them)",
              file=sys.stderr)
    done = [o for o in outcomes if o.status == "done"]
    if done:
        run_wall = sum((_read_json(o.run.dir / "summary.json") or {}).get("wall_s", 0.0) for o in done)
        fresh = [o for o in done if o.fresh]
        startup = (sum(o.process_s - (_read_json(o.run.dir / "summary.json") or {}).get("wall_s", 0.0)
                       for o in fresh) / len(fresh)) if fresh else float("nan")
        print(f"  timing: {len(done)} runs in {wall_s:.1f} s of sweep wall time; their own wall "
              f"times (summary.json) sum to {run_wall:.1f} s, their processes to "
              f"{sum(o.process_s for o in done):.1f} s; start-up {startup:.1f} s per new run",
              file=sys.stderr)
    if interrupted is not None:
        print("  interrupted: rerun the same command to resume", file=sys.stderr)
        return 128 + interrupted
    unfinished = [s for s in statuses.values() if s != "done"]
    return 1 if unfinished else 0


def _worker(argv: list[str]) -> int:
    """One run in its own process: `python -m rlbr.experiments.sweep [--cpus 0,1] CONFIG_JSON`."""
    if argv[0] == "--cpus":
        os.sched_setaffinity(0, {int(c) for c in argv[1].split(",")})  # before jax makes threads
        argv = argv[2:]
    from rlbr.train.loop import Interrupted, train

    try:
        config = from_dict(TrainConfig, json.loads(argv[0]))
        summary = train(config)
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
    sys.exit(_worker(sys.argv[1:]))
