"""Incremental, crash-safe save and verified load of a ReplayBuffer: its on-disk format.

directory/
  block-<block>-<save>.npz  the immutable columns of `block_size` absolute indices
  mutable-<save>.npz        reward and bag_count of the live steps, and the live bag table
  manifest.json             counters, blocks, and every file's size and crc32; written last
  manifest.previous.json    the manifest before it, kept (with its files) until the next save

ReplayBuffer.save and ReplayBuffer.load call `save` and `load`, which read and fill a buffer
through its public interface only (its columns, bag columns, counters, `bags` and
`restore_counters`).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from rlbr.errors import RlbrError
from rlbr.fileio import fsync_dir, write_atomic

IMMUTABLE = ("obs", "next_obs", "action", "step_reward", "terminated", "truncated", "episode",
             "step")
FORMAT, VERSION = "rlbr-replay-buffer", 1
MANIFEST, MANIFEST_PREVIOUS = "manifest.json", "manifest.previous.json"


def save(buffer, directory: str | os.PathLike, block_size: int = 10_000) -> int:
    """Save `buffer` into `directory`, incrementally and crash-safely.

    Immutable columns go in blocks of `block_size` absolute indices; a full block is written
    once and reused by later saves of the same buffer lineage (`uuid`, kept by load), a block
    fully evicted is deleted. The partial last block, the mutable columns (reward, bag_count),
    the bag table and the counters are written whole each save. Every data file name carries
    the save counter, so a save never overwrites a file the current manifest references;
    files are written atomically and the manifest (sizes, crc32s, counters) last, so a crash
    at any point leaves the previous save loadable. The previous manifest and its files are
    kept until the next save (MANIFEST_PREVIOUS), so that a caller whose own commit point
    comes after this save (the run checkpoint) can still load the save it committed to.
    Returns the save counter. One writer per directory.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    previous = _previous_manifest(directory)
    reusable = {}
    if previous and previous["uuid"] == buffer.uuid and previous["block_size"] == block_size:
        reusable = {b[0]: b for b in previous["blocks"] if b[2] == (b[0] + 1) * block_size}
    save = previous["save"] + 1 if previous else 0
    files, blocks = {}, []
    for block in range(buffer.oldest // block_size, -(-buffer.total // block_size)):
        lo = max(block * block_size, buffer.oldest)
        hi = min((block + 1) * block_size, buffer.total)
        old = reusable.get(block)
        if old is not None and old[1] <= lo and _intact(directory, previous["files"], old[3]):
            blocks.append(old)
            files[old[3]] = previous["files"][old[3]]
            continue
        name = f"block-{block:07d}-{save:06d}.npz"
        row = np.arange(lo, hi) % buffer.capacity
        columns = {c: getattr(buffer, c)[row] for c in IMMUTABLE}
        files[name] = _write_npz(directory / name, columns)
        blocks.append([block, lo, hi, name])
    live = np.arange(buffer.oldest, buffer.total) % buffer.capacity
    table = buffer.bags()
    mutable = f"mutable-{save:06d}.npz"
    files[mutable] = _write_npz(directory / mutable, {
        "reward": buffer.reward[live], "bag_count": buffer.bag_count[live],
        "bag_start": table.start, "bag_end": table.end, "bag_reward": table.reward})
    fsync_dir(directory)
    manifest = {
        "format": FORMAT, "version": VERSION, "uuid": buffer.uuid, "save": save,
        "capacity": buffer.capacity, "obs_dim": buffer.obs_dim, "act_dim": buffer.act_dim,
        "bag_capacity": buffer.bag_capacity, "block_size": block_size,
        "total": buffer.total, "oldest": buffer.oldest, "settled": buffer.settled,
        "bags_total": buffer.bags_total, "oldest_bag": buffer.oldest_bag,
        "blocks": blocks, "mutable": mutable, "files": files,
    }
    if previous:  # a copy, not a rename: manifest.json must exist at every moment
        write_atomic(directory / MANIFEST_PREVIOUS, (directory / MANIFEST).read_bytes())
    _write_manifest(directory, manifest)
    keep = set(files) | set(previous["files"] if previous else ())
    for path in directory.iterdir():
        ours = path.suffix == ".tmp" or path.name.startswith(("block-", "mutable-"))
        if ours and path.name not in keep:
            path.unlink()
    return save


def load(cls, directory: str | os.PathLike, save: int | None = None,
         capacity: int | None = None):
    """Restore a buffer of class `cls` (ReplayBuffer) saved by `save`, bit for bit: the latest
    save, or the one numbered `save` (the latest or the one before it), in a buffer of
    `capacity` where that is larger than the saved one (a run extended to more steps). Verifies
    the manifest and every file it lists, and raises RlbrError on anything missing, corrupt or
    inconsistent."""
    directory = Path(directory)
    if save is None:
        m = _previous_manifest(directory, strict=True)
    else:
        found = [_previous_manifest(directory, name=n) for n in (MANIFEST, MANIFEST_PREVIOUS)]
        m = next((f for f in found if f is not None and f["save"] == save), None)
        if m is None:
            raise RlbrError(f"replay buffer in {directory} has no intact save {save}")
    try:
        data = {name: _read_npz(directory, name, entry) for name, entry in m["files"].items()}
        grown = max(m["capacity"], capacity or 0)  # as many bags as steps, if so saved
        bags = grown if m["bag_capacity"] == m["capacity"] else m["bag_capacity"]
        buffer = cls(grown, m["obs_dim"], m["act_dim"], bags)
        total, oldest, settled = m["total"], m["oldest"], m["settled"]
        bags_total, oldest_bag = m["bags_total"], m["oldest_bag"]
        buffer.restore_counters(total, oldest, settled, bags_total, oldest_bag)
        covered = oldest
        for block, lo, hi, name in sorted(m["blocks"]):
            if lo > covered or hi <= covered:
                raise ValueError(f"block {block} covers [{lo}, {hi}), expected {covered} on")
            part = slice(covered - lo, hi - lo)
            row = np.arange(covered, hi) % buffer.capacity
            for column in IMMUTABLE:
                values = data[name][column]
                if values.dtype != getattr(buffer, column).dtype or len(values) != hi - lo:
                    raise ValueError(f"column {column} of {name} has the wrong type or length")
                getattr(buffer, column)[row] = values[part]
            covered = hi
        if covered != total:
            raise ValueError(f"blocks end at {covered}, expected {total}")
        mutable = data[m["mutable"]]
        live = np.arange(oldest, total) % buffer.capacity
        bag_row = np.arange(oldest_bag, bags_total) % buffer.bag_capacity
        for column, index in [("reward", live), ("bag_count", live), ("bag_start", bag_row),
                              ("bag_end", bag_row), ("bag_reward", bag_row)]:
            target = getattr(buffer, column)
            if mutable[column].dtype != target.dtype or len(mutable[column]) != len(index):
                raise ValueError(f"{column} has the wrong type or length")
            target[index] = mutable[column]
        buffer.uuid = str(m["uuid"])
    except RlbrError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise RlbrError(f"replay buffer in {directory} is corrupt: {e!r}") from None
    return buffer


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> dict:
    """Write arrays as an uncompressed .npz atomically; returns the manifest entry."""
    stream = io.BytesIO()
    np.savez(stream, **arrays)
    data = stream.getvalue()
    write_atomic(path, data)
    return {"bytes": len(data), "crc32": zlib.crc32(data)}


def _manifest_crc(manifest: dict) -> int:
    """crc32 of the manifest's canonical JSON without its own crc32 field."""
    body = {k: v for k, v in manifest.items() if k != "crc32"}
    return zlib.crc32(json.dumps(body, sort_keys=True).encode())


def _write_manifest(directory: Path, manifest: dict) -> None:
    manifest = {**manifest, "crc32": _manifest_crc(manifest)}
    write_atomic(directory / MANIFEST, json.dumps(manifest, indent=1).encode())
    fsync_dir(directory)


def _previous_manifest(directory: Path, strict: bool = False, name: str = MANIFEST) -> dict | None:
    """The directory's manifest; None (or RlbrError when strict) if missing or unreadable."""
    try:
        manifest = json.loads((directory / name).read_bytes())
        if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
            raise ValueError(f"not a version-{VERSION} {FORMAT} manifest")
        if manifest.get("crc32") != _manifest_crc(manifest):
            raise ValueError("its crc32 does not match its content")
        return manifest
    except FileNotFoundError:
        if strict:
            raise RlbrError(f"no replay buffer at {directory} ({name} is missing)") from None
    except (ValueError, AttributeError) as e:
        if strict:
            raise RlbrError(f"replay buffer manifest {directory / name} is corrupt: "
                            f"{e}") from None
    return None


def _intact(directory: Path, files: dict, name: str) -> bool:
    """Cheap check that a file the previous manifest lists is still there with its size."""
    try:
        return (directory / name).stat().st_size == files[name]["bytes"]
    except OSError:
        return False


def _read_npz(directory: Path, name: str, entry: dict) -> dict[str, np.ndarray]:
    try:
        data = (directory / name).read_bytes()
    except OSError as e:
        raise RlbrError(f"replay buffer file {directory / name} is missing or unreadable: "
                        f"{e}") from None
    if len(data) != entry["bytes"] or zlib.crc32(data) != entry["crc32"]:
        raise RlbrError(f"replay buffer file {directory / name} does not match the manifest "
                        "(size or crc32): it is corrupt")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return dict(npz)
    except (ValueError, OSError, zipfile.BadZipFile) as e:
        raise RlbrError(f"replay buffer file {directory / name} is unreadable: {e}") from None
