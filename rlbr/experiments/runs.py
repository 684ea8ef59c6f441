"""Finding and reading run directories for `rlbr report`, and naming their table columns.

Every run directory under DIR (one with a spec.json; symlinked folders are followed) is gathered,
and so is every run named by a sweep manifest under DIR (`<name>.sweep.json`, written by `rlbr
sweep`), so that runs that never started show as missing instead of vanishing. A run lives at
`<out>/<env>/<bags>/<method>/seed<k>/`; its group is `<out>` relative to DIR, so that a DIR holding
several sweep outputs (`table-a/`, `table-b/`) gives one table per output. Within a group, a method
run with several settings (a sweep's `vary`, or two budgets) gets a column per setting, labelled
with what differs in words ("uniform, 50k steps").

Runs of the method `sbx-sac` (benchmarks/peer/sbx_sac.py: SAC of the sbx library on the dense
reward) are a peer reference, labelled "sbx SAC (dense)".
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fnmatch
import json
import os
from pathlib import Path

import numpy as np

from rlbr.errors import RlbrError
from rlbr.train.config import TrainConfig, from_dict, saved_fields, uses_section

PEER = "sbx-sac"
PEER_LABEL = "sbx SAC (dense)"
LAYOUT = "<dir>/[<sweep out>/]<env>/<bags>/<method>/seed<k>/ with spec.json and eval.csv"
GRID = ("env", "bags", "method", "seed")
NOT_SETTINGS = (*GRID, "bag_reward", "out", "resume", "no_progress")
"""Fields that never split a column: the grid's, the bag reward (its row says it), and how a run is
shown."""
HOW_NOT_WHAT = ("checkpoint_every", "rbt.relabel_batch", "rbt.micro_batches")
"""Settings that change how a run computes, not what it computes (resume equals an uninterrupted
run; windows per forward pass; gradient slices that add up to the whole batch's): runs that differ
only in them share a column."""
WORDS = {"steps": "{} steps", "start_steps": "{} random steps first", "profile": "profile {}",
         "reward_norm": "reward normalisation {}", "update_every": "updates every {} steps",
         "updates_per_step": "{} updates per step", "eval_every": "evaluation every {} steps",
         "eval_episodes": "{} evaluation episodes", "buffer_size": "buffer of {}",
         "log_every": "log every {} steps"}
"""How a differing top-level setting reads in a column header; a method section's field reads as
"<SECTION> <field> <value>" (e.g. "RBT lr 0.001")."""


@dataclasses.dataclass
class RunRecord:
    dir: Path
    config: dict
    status: str
    """finished, failed, unfinished (started, no final summary) or missing (never started)."""
    curve: tuple[np.ndarray, np.ndarray] | None = None
    """(env_step, return_mean) of every evaluation so far."""
    error: str = ""
    label: str = ""
    """Its column: the method, plus the settings that set it apart from the method's other runs."""
    group: str = ""
    """The sweep output it belongs to: `<out>` relative to DIR ('' for DIR itself)."""
    random_return: float | None = None
    """A random policy's return on its task, where the run's summary.json records one."""
    code: tuple[str, ...] = ()
    """The git SHAs the run was made at (spec.json's git_sha, then those of its extensions)."""

    @property
    def row(self) -> tuple[str, str]:
        """(env, bag setting): the bag protocol, and the bag reward where it is not the sum (what
        a bag reports is part of the task, as its bags are)."""
        bag_reward = self.config.get("bag_reward", "sum")
        bags = self.config["bags"] if bag_reward == "sum" else f"{self.config['bags']}, {bag_reward}"
        return self.config["env"], bags

    @property
    def peer(self) -> bool:
        return self.config["method"] == PEER

    def score(self, last: int = 1) -> float:
        """The mean of the last `last` evaluation returns (all of them if there are fewer)."""
        return float(np.mean(self.curve[1][-last:]))


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def read_run(directory: Path, spec: dict) -> RunRecord:
    """The record of a run directory whose spec.json holds `spec`."""
    config = spec["config"]
    code = tuple(sha for sha in [spec.get("git_sha"),
                                 *(e.get("git_sha") for e in spec.get("extended", []))] if sha)
    summary = _read_json(directory / "summary.json") or {}
    status = {"finished": "finished", "failed": "failed"}.get(summary.get("status"), "unfinished")
    curve = None
    try:
        text = (directory / "eval.csv").read_text()
        if not text.endswith("\n"):  # a row being written as we read: not a row yet
            text = text[:text.rfind("\n") + 1]
        rows = list(csv.DictReader(text.splitlines()))
        if rows:
            curve = (np.array([int(r["env_step"]) for r in rows]),
                     np.array([float(r["return_mean"]) for r in rows]))
    except (OSError, KeyError, ValueError, TypeError):
        pass
    if status == "finished" and curve is None:
        status = "unfinished"  # a summary without evaluations is not a result
    random_return = summary.get("random_return")
    return RunRecord(directory, config, status, curve, summary.get("error") or "",
                     random_return=None if random_return is None else float(random_return),
                     code=code)


def find_files(root: Path, pattern: str) -> list[Path]:
    """Files under `root` matching `pattern`, sorted. Symlinked folders are followed (a table
    is often gathered from links to runs kept elsewhere), each real folder once."""
    found, seen = [], set()
    for folder, subfolders, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:  # a link cycle, or a second link to the same folder
            subfolders.clear()
            continue
        seen.add(real)
        found += [Path(folder) / f for f in fnmatch.filter(files, pattern)]
    return sorted(found)


def _group(root: Path, path: Path, sweeps: list[Path], config: dict) -> str:
    """The sweep output a run belongs to, relative to root: the deepest folder above it that
    holds a sweep manifest (a sweep's variants, `<out>/<variant>/<env>/...`, stay together),
    else `<out>` of `<out>/<env>/<bags>/<method>/seed<k>`, else (a run directory kept
    elsewhere than rlbr puts it) the folder that holds it."""
    parts = Path(os.path.relpath(path, root)).parts
    above = [s for s in sweeps if parts[:len(s.parts)] == s.parts and len(s.parts) < len(parts)]
    if above:
        return "/".join(max(above, key=lambda s: len(s.parts)).parts)
    layout = parts[-2:] == (config.get("method"), f"seed{config.get('seed')}")
    return "/".join(parts[:-4] if layout else parts[:-1])


def gather(root: Path) -> list[RunRecord]:
    """The runs under `root`, in the order of the sweep manifests, then by path."""
    root = Path(root)
    if not root.is_dir():
        raise RlbrError(f"{root} is not a directory")
    records: dict[Path, RunRecord] = {}
    manifests = find_files(root, "*.sweep.json")
    sweeps = [Path(os.path.relpath(m.parent, root)) for m in manifests]
    sweeps = [Path() if s == Path(".") else s for s in sweeps]
    for manifest in manifests:
        for entry in (_read_json(manifest) or {}).get("runs", []):
            path = manifest.parent / entry["dir"]
            directory = path.resolve()
            spec = _read_json(directory / "spec.json")
            if directory not in records:
                records[directory] = (read_run(directory, spec) if spec
                                      else RunRecord(directory, entry["config"], "missing"))
                records[directory].group = _group(root, path, sweeps,
                                                    records[directory].config)
    for spec_file in find_files(root, "spec.json"):
        directory = spec_file.parent.resolve()
        spec = _read_json(spec_file)
        if directory not in records and spec and "config" in spec:
            records[directory] = read_run(directory, spec)
            records[directory].group = _group(root, spec_file.parent, sweeps,
                                                    spec["config"])
    if not records:
        raise RlbrError(f"no runs under {root}: expected run directories {LAYOUT} "
                        f"(as `rlbr train` or `rlbr sweep` write them), or a sweep manifest")
    found = list(records.values())
    _label(found)
    return found


def _settings(config: dict) -> dict:
    """The run's settings, flattened: fields added to TrainConfig after the run was made count
    as their defaults or as config.saved_fields says (the latter also where the config no
    longer parses); other methods' config sections and HOW_NOT_WHAT are left out."""
    config = saved_fields(config)
    with contextlib.suppress(RlbrError, TypeError):
        config = dataclasses.asdict(from_dict(TrainConfig, config))
    own = {k: v for k, v in config.items() if k not in NOT_SETTINGS
           and (not isinstance(v, dict) or uses_section(config["method"], k))}
    flat, stack = {}, [("", own)]
    while stack:
        prefix, data = stack.pop()
        for key, value in data.items():
            if isinstance(value, dict):
                stack.append((f"{prefix}{key}.", value))
            elif prefix + key not in HOW_NOT_WHAT:
                flat[prefix + key] = json.dumps(value)
    return flat


def _value_words(value: str) -> str:
    try:
        value = json.loads(value)
    except ValueError:
        return value
    if isinstance(value, bool):
        return "on" if value else "off"
    if value is None:
        return "none"
    if isinstance(value, int) and value >= 1000 and value % 1000 == 0:
        return f"{value // 1000}M" if value % 1_000_000 == 0 else f"{value // 1000}k"
    return str(value)


def setting_words(key: str, value: str | None) -> str:
    """A differing setting as a reader says it: "50k steps", "RBT lr 0.001", "SAC gamma 0.9"."""
    if key == "method_settings" and value is not None:  # ["share=0.25"]: "settings share=0.25"
        return f"settings {' '.join(json.loads(value)) or 'none'}"
    value = "unset" if value is None else _value_words(value)
    if key in WORDS:
        return WORDS[key].format(value)
    section, _, field = key.rpartition(".")
    name = f"{section.upper()} {field.replace('_', ' ')}" if section else key.replace("_", " ")
    return f"{name} {value}"


def _label(records: list[RunRecord]) -> None:
    """Each record's column label, from what sets it apart from its method's runs in its group."""
    by_method: dict[tuple[str, str], list[RunRecord]] = {}
    for record in records:
        by_method.setdefault((record.group, record.config["method"]), []).append(record)
    for (_, method), group in by_method.items():
        name = PEER_LABEL if method == PEER else method
        settings = [_settings(r.config) for r in group]
        keys = sorted({k for s in settings for k in s})
        differ = [k for k in keys if len({s.get(k) for s in settings}) > 1]
        for record, s in zip(group, settings):
            varied = ", ".join(setting_words(k, s.get(k)) for k in differ)
            record.label = f"{name}, {varied}" if varied else name
