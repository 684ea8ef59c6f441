"""RBT on the numpy side: windows of a buffer in, r̂ out.

`tiles` lays the windows that cover a range of steps (packed when that pays), `predict_windows`
runs the model over any number of them in fixed-size chunks (`window_chunks`), and `relabel`
writes the result into the buffer's reward column.
"""

from __future__ import annotations

import numpy as np

from rlbr.buffer import ReplayBuffer, Windows, lay_windows, next_fit
from rlbr.methods.rbt.config import PACK_BELOW, RBTConfig
from rlbr.methods.rbt.learner import BATCH_FIELDS, RBTLearner, predict


def window_chunks(windows: Windows, batch: int, whole: bool = False):
    """(slice, padded fields) for `batch` windows at a time; the last chunk is padded with empty
    windows to a power of two to bound compilations (a new bag is labelled with one window), or
    with `whole` to `batch` (one compilation, for passes over many windows, where a part-empty
    chunk costs little)."""
    n = len(windows.index)
    for start in range(0, n, batch):
        m = min(batch, n - start)
        size = batch if whole else min(batch, 1 << (m - 1).bit_length())
        part = slice(start, start + m)
        pad = lambda x: np.concatenate([x, np.zeros((size - m, *x.shape[1:]), x.dtype)])
        yield part, {f: pad(getattr(windows, f)[part]) for f in BATCH_FIELDS}


def predict_windows(learner: RBTLearner, windows: Windows,
                    batch: int = RBTConfig.relabel_batch) -> np.ndarray:
    """r̂ (B, W) of any number of windows, one forward pass per window, `batch` windows per
    call."""
    out = np.zeros(windows.mask.shape, np.float32)
    for part, b in window_chunks(windows, batch):
        out[part] = np.asarray(predict(learner, b))[:part.stop - part.start]
    return out


def tiles(buffer: ReplayBuffer, lo: int, hi: int, length: int,
          pack: bool | None = None) -> tuple[Windows, np.ndarray]:
    """buffer.tile_windows(lo, hi, length): the windows and the mask of their positions in
    [lo, hi); with `pack`, laid end to end into as few rows as hold them (next_fit), so that one
    forward pass gives each window the outputs it has alone on fewer padded steps. None packs
    when the windows alone are less than PACK_BELOW real (short episodes against W)."""
    windows, output = buffer.tile_windows(lo, hi, length)
    if pack is None:
        pack = len(windows.index) > 1 and windows.mask.mean() < PACK_BELOW
    if not pack or len(windows.index) == 0:
        return windows, output
    row, offset = next_fit(windows.mask.sum(1), length)
    packed = lay_windows(windows, row, offset, int(row[-1]) + 1)
    packed_output = np.zeros(packed.mask.shape, bool)
    window, position = np.nonzero(output)
    packed_output[row[window], offset[window] + position] = True
    return packed, packed_output


def relabel(learner: RBTLearner, buffer: ReplayBuffer, lo: int, hi: int, length: int,
            batch: int = RBTConfig.relabel_batch, pack: bool | None = False) -> int:
    """Write r̂ on every live settled step in absolute [lo, hi), each once, from one forward
    pass per tiled window (`pack`: see `tiles`); returns the number of steps written."""
    windows, output = tiles(buffer, lo, hi, length, pack)
    reward = predict_windows(learner, windows, batch)
    buffer.write_rewards(windows.index[output], reward[output])
    return int(output.sum())

