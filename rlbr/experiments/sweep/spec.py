"""A sweep spec: parsed, checked whole (every refusal names its line and key) and expanded into
the runs of its grid.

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

A method section set under `overrides` or `vary` must be read by one of the spec's methods (a
setting no run would read is a mistake, not a no-op); so must `method_settings` (the FIELD=VALUE
list of --method-settings), which goes to the runs of the methods that declare Settings only.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import yaml

from rlbr.errors import RlbrError
from rlbr.experiments.sweep.grid import Run, SlurmOptions, Sweep, scaled
from rlbr.train.config import (METHOD_SECTIONS, OWN_SETTINGS, PROFILES, TrainConfig, apply_profile,
                               coerce, own_settings, with_field)

REQUIRED = ("envs", "bags", "methods", "seeds", "steps")
OPTIONAL = ("name", "profile", "overrides", "vary", "slurm")
GRID_FIELDS = {"env": "envs", "bags": "bags", "method": "methods", "seed": "seeds",
               "steps": "steps", "profile": "profile"}
OWN_FIELDS = ("out", "resume", "no_progress")
"""Set by `rlbr sweep` itself."""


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

    def checked(key: str, check) -> list:
        """The strings listed under `key`, each passed to `check` (which raises RlbrError)."""
        items = doc.items(top[key][1], key, str)
        for text, node in items:
            try:
                check(text)
            except RlbrError as e:
                raise doc.error(node, key, str(e)) from None
        return items

    envs = checked("envs", lambda env: make_env(env).close())
    bags = checked("bags", parse_bags)
    methods = checked("methods", get_method)
    read_sections = {get_method(m).section for m, _ in methods}
    if any(get_method(m).Settings is not None for m, _ in methods):
        read_sections.add(OWN_SETTINGS)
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
        if field in (*METHOD_SECTIONS, OWN_SETTINGS) and field not in read_sections:
            what = "--method-settings" if field == OWN_SETTINGS else f"the {field} section"
            raise doc.error(node, where, f"no method of this sweep reads {what} "
                            f"(methods: {', '.join(m for m, _ in methods)})")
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
            validate(dataclasses.replace(config, env=envs[0][0], bags=bags[0][0], method="sac",
                                         method_settings=()))
        except RlbrError as e:
            raise RlbrError(f"{doc.path}:{settings_line.start_mark.line + 1}: "
                            f"{settings_line.value}: {e}") from None
        # method_settings go to the methods that declare Settings; the others get none
        own = {m: config.method_settings if get_method(m).Settings else () for m, _ in methods}
        for method, node in methods:
            try:
                check_reward_norm(config.reward_norm, method)
                check_bag_reward(config.bag_reward, method)
                own_settings(get_method(method), own[method])
            except RlbrError as e:
                raise doc.error(node, "methods", str(e)) from None
        for (env, _), (bag, _), (method, _), (seed, _) in itertools.product(envs, bags, methods, seeds):
            runs.append(Run(dataclasses.replace(
                config, env=env, bags=bag, method=method, seed=seed, method_settings=own[method],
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
