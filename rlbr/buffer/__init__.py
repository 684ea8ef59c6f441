"""Replay buffer with a bag table, built for learning from bagged rewards; one module per job:

  storage.py  ReplayBuffer: the ring of transitions, the ring table of bags over them, counters
  bags.py     BagTable (bags as arrays) and ranges (the steps of a set of bags)
  windows.py  reward models' training windows: sampled, packed next-fit, tiled for relabelling
  persist.py  the incremental, crash-safe save and the verified load: the on-disk format
  mirror.py   DeviceMirror (JAX copies of what SAC samples) and device_scatter

The public names of all of them are importable from rlbr.buffer.
"""

from rlbr.buffer.bags import BagTable, ranges
from rlbr.buffer.mirror import DeviceMirror, device_scatter
from rlbr.buffer.persist import FORMAT, IMMUTABLE, MANIFEST, MANIFEST_PREVIOUS, VERSION
from rlbr.buffer.storage import ReplayBuffer
from rlbr.buffer.windows import Windows, lay_windows, next_fit

__all__ = ["FORMAT", "IMMUTABLE", "MANIFEST", "MANIFEST_PREVIOUS", "VERSION", "BagTable",
           "DeviceMirror", "ReplayBuffer", "Windows", "device_scatter", "lay_windows", "next_fit",
           "ranges"]
