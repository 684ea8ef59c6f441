"""Atomic, verified checkpoints of a whole training run.

checkpoint/
  buffer/               the replay buffer, saved incrementally (see ReplayBuffer.save)
  state-<gen>.msgpack   agent and method state (parameters, optimiser states, reward model)
  checkpoint.json       counters, RNG states, log sizes, and checksums; written last

`checkpoint.json` is the commit point: it is replaced atomically only after everything it names is
on disk, and the files of the previous generation stay until then, so a crash at any moment leaves
the previous checkpoint whole. Loading verifies every checksum before any of the run is touched.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from rlbr.buffer import DeviceMirror, ReplayBuffer
from rlbr.errors import RlbrError
from rlbr.fileio import write_atomic
from rlbr.pytrees import restore_pytree
from rlbr.train.rundir import write_json

FORMAT = 1


def _dir(trainer) -> Path:
    return trainer.dir / "checkpoint"


def exists(run_dir: Path) -> bool:
    return (run_dir / "checkpoint" / "checkpoint.json").exists()


def save(trainer) -> None:
    d = _dir(trainer)
    d.mkdir(parents=True, exist_ok=True)
    previous = _read_meta(d)["generation"] if exists(trainer.dir) else 0
    generation = previous + 1
    buffer_save = trainer.buffer.save(d / "buffer")
    state = {"agent": serialization.to_state_dict(jax.device_get(trainer.agent)),
             "method": jax.device_get(trainer.method.state_dict()),
             "bag_rates": trainer.method.bag_rates.state_dict()}
    blob = serialization.msgpack_serialize(state)
    state_file = f"state-{generation}.msgpack"
    write_atomic(d / state_file, blob)
    meta = {
        "format": FORMAT,
        "generation": generation,
        "buffer_save": buffer_save,
        "state_file": state_file,
        "state_crc32": zlib.crc32(blob),
        "step": trainer.step,
        "episode": trainer.episode,
        "episode_start": trainer.episode_start,
        "label_cursor": trainer.label_cursor,
        "bag_cursor": trainer.bag_cursor,
        "key": np.asarray(trainer.key).tolist(),
        "explore_rng": trainer.explore_rng.bit_generator.state,
        "wall_s": trainer.wall_s(),
        "last_eval": trainer.last_eval,
        "metrics": trainer.metrics,
        "eval_csv_size": trainer.eval_log.size(),
        "train_csv_size": trainer.train_log.size(),
    }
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
    """The verified checkpoint of a run directory: its metadata, state (agent and method state
    dicts) and replay buffer (grown to `capacity` if that is larger, as an extended run's is);
    for `restore` and for offline use (benchmarks, diagnostics)."""
    d = Path(run_dir) / "checkpoint"
    meta = _read_meta(d)
    try:
        blob = (d / meta["state_file"]).read_bytes()
    except OSError as e:
        raise RlbrError(f"checkpoint {d} is missing its state file ({e})") from None
    if zlib.crc32(blob) != meta["state_crc32"]:
        raise RlbrError(f"checkpoint {d}: {meta['state_file']} fails its checksum; refusing it")
    buffer = ReplayBuffer.load(d / "buffer", meta["buffer_save"], capacity)
    return meta, serialization.msgpack_restore(blob), buffer


def restore(trainer) -> None:
    """Load a verified checkpoint into `trainer`; on any fault nothing of the trainer changes."""
    d = _dir(trainer)
    meta, state, buffer = load(trainer.dir, trainer.buffer.capacity)
    try:
        agent = restore_pytree(trainer.agent, state["agent"])
    except (KeyError, ValueError, TypeError) as e:
        raise RlbrError(f"checkpoint {d}: agent state does not match this run's agent ({e})") from None
    if (buffer.obs_dim, buffer.act_dim) != (trainer.buffer.obs_dim, trainer.buffer.act_dim):
        raise RlbrError(f"checkpoint {d}: buffer shapes do not match this run's environment")

    try:
        trainer.method.load_state_dict(state["method"])
    except (KeyError, ValueError, TypeError) as e:
        raise RlbrError(f"checkpoint {d}: reward model state does not match this run's "
                        f"{trainer.method.name} ({e})") from None
    if "bag_rates" in state:  # absent from checkpoints written before --reward-norm existed
        trainer.method.bag_rates.load_state_dict(state["bag_rates"])
    trainer.agent = agent
    trainer.buffer, trainer.mirror = buffer, DeviceMirror(buffer)
    for name in ("step", "episode", "episode_start", "label_cursor", "bag_cursor", "last_eval"):
        setattr(trainer, name, meta[name])
    trainer.metrics = dict(meta["metrics"])
    trainer.wall_before = meta["wall_s"]
    trainer.key = jax.numpy.asarray(np.asarray(meta["key"], dtype=np.uint32))
    trainer.explore_rng.bit_generator.state = meta["explore_rng"]
    # The logs' rows after the checkpoint are written again by the resumed run (and TensorBoard's
    # events are rebuilt from these files when the session starts).
    trainer.eval_log.truncate(meta["eval_csv_size"])
    trainer.train_log.truncate(meta["train_csv_size"])
