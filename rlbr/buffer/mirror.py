"""JAX copies of what SAC samples from a ReplayBuffer, kept in step with it at O(changed rows).

The buffer itself is numpy only; JAX is imported on first use, so that the buffer, its windows
and its save and load work without it.
"""

from __future__ import annotations

import functools

import numpy as np

from rlbr.buffer.storage import ReplayBuffer


@functools.cache
def device_scatter():
    """A jitted `columns[i][rows] = values[i]` on device arrays, donating the old columns: how
    the mirror, and methods keeping their own device columns (hc, shaping), write changed rows."""
    import jax

    @functools.partial(jax.jit, donate_argnums=0)
    def scatter(columns, rows, values):
        return tuple(c.at[rows].set(v) for c, v in zip(columns, values))

    return scatter


class DeviceMirror:
    """Full-capacity JAX copies of what SAC samples: obs, action, next_obs, reward and discount
    (1 - terminated; truncation keeps 1 and bootstraps). `sync` uploads only the rows added since
    the last sync and the rewards rewritten since (buffer.take_dirty), with a jitted scatter into
    donated arrays, so it costs O(changed rows), not O(capacity). Row counts are padded to powers
    of two to bound recompiles. SAC samples inside jit with
    rows = (oldest + randint(0, settled - oldest)) % capacity.
    """

    def __init__(self, buffer: ReplayBuffer):
        import jax.numpy as jnp

        n = buffer.capacity
        self.capacity = n
        self.obs = jnp.zeros((n, buffer.obs_dim), jnp.float32)
        self.action = jnp.zeros((n, buffer.act_dim), jnp.float32)
        self.next_obs = jnp.zeros((n, buffer.obs_dim), jnp.float32)
        self.reward = jnp.zeros(n, jnp.float32)
        self.discount = jnp.ones(n, jnp.float32)
        self.oldest = self.settled = 0
        self._synced = 0  # absolute index up to which rows are uploaded
        buffer.take_dirty()  # the first sync uploads every live reward anyway
        self.sync(buffer)

    def _rows(self, lo: int, hi: int) -> np.ndarray:
        """Rows of absolute [lo, hi), padded with the last one to a power of two (>= 256)."""
        size = max(256, 1 << (hi - lo - 1).bit_length())
        return (np.minimum(np.arange(lo, lo + size), hi - 1) % self.capacity).astype(np.int32)

    def sync(self, buffer: ReplayBuffer) -> None:
        lo, hi = max(self._synced, buffer.oldest), buffer.total
        if hi > lo:
            row = self._rows(lo, hi)
            columns = (self.obs, self.action, self.next_obs, self.reward, self.discount)
            values = (buffer.obs[row], buffer.action[row], buffer.next_obs[row], buffer.reward[row],
                      1.0 - buffer.terminated[row].astype(np.float32))
            (self.obs, self.action, self.next_obs, self.reward,
             self.discount) = device_scatter()(columns, row, values)
        dirty_lo, dirty_hi = buffer.take_dirty()
        if dirty_hi > dirty_lo:
            row = self._rows(dirty_lo, dirty_hi)
            (self.reward,) = device_scatter()((self.reward,), row, (buffer.reward[row],))
        self._synced = hi
        self.oldest, self.settled = buffer.oldest, buffer.settled

    @property
    def arrays(self) -> dict:
        """The columns by name, as SAC's update takes them."""
        return {"obs": self.obs, "action": self.action, "next_obs": self.next_obs,
                "reward": self.reward, "discount": self.discount}
