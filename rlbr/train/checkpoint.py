"""Atomic, verified checkpoints of a whole training run.

checkpoint/
  buffer/               the replay buffer, saved incrementally (see ReplayBuffer.save)
  state-<gen>.msgpack   agent and method state (parameters, optimiser states, reward model)
  checkpoint.json       counters, RNG states, log sizes, and checksums; written last

`checkpoint.json` is the commit point: it is replaced atomically only after everything it names is
on disk, and the files of the previous generation stay until then, so a crash at any moment leaves
the previous checkpoint whole. Loading verifies every checksum before any of the run is touched.
This module only writes and reads: what a run's state is, the Trainer says (`state_dict`,
`load_state_dict`), with the agent's, the method's and the buffer's own parts.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

from flax import serialization

from rlbr.buffer import ReplayBuffer
from rlbr.errors import RlbrError
from rlbr.fileio import write_atomic
from rlbr.train.rundir import write_json

FORMAT = 1


def exists(run_dir: Path) -> bool:
    return (run_dir / "checkpoint" / "checkpoint.json").exists()


def save(run_dir: Path, state: dict, buffer: ReplayBuffer) -> None:
    """Write a run's checkpoint: `state` as the Trainer's state_dict gives it (its "loop" part,
    plain JSON counters, goes into checkpoint.json; the rest, pytrees and arrays, into the state
    file) and the buffer through its own incremental save."""
    d = Path(run_dir) / "checkpoint"
    d.mkdir(parents=True, exist_ok=True)
    previous = _read_meta(d)["generation"] if exists(run_dir) else 0
    generation = previous + 1
    buffer_save = buffer.save(d / "buffer")
    blob = serialization.msgpack_serialize({k: v for k, v in state.items() if k != "loop"})
    state_file = f"state-{generation}.msgpack"
    write_atomic(d / state_file, blob)
    meta = {"format": FORMAT, "generation": generation, "buffer_save": buffer_save,
            "state_file": state_file, "state_crc32": zlib.crc32(blob), **state["loop"]}
    write_json(d / "checkpoint.json", meta)
    for old in d.glob("state-*.msgpack"):
        if old.name != state_file:
            old.unlink()


def _read_meta(d: Path) -> dict:
    try:
        meta = json.loads((d / "checkpoint.json").read_text())
    except (OSError, ValueError) as e:
        raise RlbrError(f"checkpoint {d} is unreadable ({e}); refusing to resume from it") from None
    if meta.get("format") != FORMAT:
        raise RlbrError(f"checkpoint {d} has format {meta.get('format')!r}, expected {FORMAT}")
    return meta


def load(run_dir: Path, capacity: int | None = None) -> tuple[dict, dict, ReplayBuffer]:
    """The verified checkpoint of a run directory: its metadata (the loop's counters among
    them), state (agent and method state dicts) and replay buffer (grown to `capacity` if that
    is larger, as an extended run's is); for `restore` and for offline use (benchmarks,
    diagnostics)."""
    meta, state = load_state(run_dir)
    buffer = ReplayBuffer.load(Path(run_dir) / "checkpoint" / "buffer", meta["buffer_save"],
                               capacity)
    return meta, state, buffer


def load_state(run_dir: Path) -> tuple[dict, dict]:
    """The verified metadata and state (agent and method state dicts) of a run's checkpoint,
    without its replay buffer: all that acting with the trained policy needs (rlbr.load_run)."""
    d = Path(run_dir) / "checkpoint"
    if not (d / "checkpoint.json").exists():
        raise RlbrError(f"{run_dir} holds no checkpoint")
    meta = _read_meta(d)
    try:
        blob = (d / meta["state_file"]).read_bytes()
    except OSError as e:
        raise RlbrError(f"checkpoint {d} is missing its state file ({e})") from None
    if zlib.crc32(blob) != meta["state_crc32"]:
        raise RlbrError(f"checkpoint {d}: {meta['state_file']} fails its checksum; refusing it")
    return meta, serialization.msgpack_restore(blob)


def restore(run_dir: Path, capacity: int) -> tuple[dict, ReplayBuffer]:
    """The verified checkpoint as (state, buffer): `state` in the form the Trainer's state_dict
    gives, for its load_state_dict."""
    meta, state, buffer = load(run_dir, capacity)
    return {**state, "loop": meta}, buffer
