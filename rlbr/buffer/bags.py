"""Bags as arrays: the rows of a buffer's bag table, and the steps a set of bags covers.

A bag `(start, end, reward)` covers the consecutive absolute steps start..end (inclusive) of one
episode and carries their summed reward; ReplayBuffer.bags returns its live bags as a BagTable.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class BagTable(NamedTuple):
    """Bags of consecutive ids, as arrays: absolute id, first and last step (inclusive), reward."""

    id: np.ndarray
    start: np.ndarray
    end: np.ndarray
    reward: np.ndarray

    @property
    def length(self) -> np.ndarray:
        """|B|, the steps of each bag."""
        return self.end - self.start + 1

    @property
    def rate(self) -> np.ndarray:
        """R(B)/|B|, each bag's reward per step: the uniform share."""
        return self.reward / self.length


def ranges(starts: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ranges [start, start + length) concatenated, and for each element its range."""
    lengths = np.maximum(lengths, 0)
    segment = np.repeat(np.arange(len(lengths)), lengths)
    offsets = np.cumsum(lengths) - lengths
    return starts[segment] + np.arange(len(segment)) - offsets[segment], segment
