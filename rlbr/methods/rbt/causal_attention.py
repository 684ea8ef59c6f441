"""Causal attention within segments, computed one chunk of queries and one row at a time.

Dense attention over a row of N tokens writes the (rows, heads, N, N) scores to memory and reads
them back several times in the softmax and its gradient; for the Reward Bag Transformer's
windows of whole 1000-step episodes (N = 2000 tokens, two per step) that is 128M floats a layer
for 16 rows, and on a CPU the memory traffic, not the arithmetic, sets the time. Here the
queries of each row are cut into chunks of `chunk` tokens, and a chunk's scores are computed
only against the keys at or before its last token: causal attention never needs the later ones,
which halves the scores of a long row. Each (chunk, row) is one step of a `lax.map`, so its
scores stay small enough for the cache, and `jax.checkpoint` recomputes them in the backward
pass instead of storing them.

Within a chunk the softmax runs over all of its keys at once, so the result is dense masked
attention's up to float rounding (a masked key's weight is exp(-1e9 - max) = 0 in both).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from rlbr.methods.rbt.block_attention import BIG_NEG


def _rows(query: jax.Array, key: jax.Array, value: jax.Array, allowed: jax.Array) -> jax.Array:
    """Masked softmax attention of one row: (q, H, D), (k, H, D) x2, (q, k) -> (q, H, D)."""
    scores = jnp.einsum("qhd,khd->hqk", query, key)
    weights = jax.nn.softmax(jnp.where(allowed[None], scores, BIG_NEG), axis=-1)
    return jnp.einsum("hqk,khd->qhd", weights, value)


def causal_attention(query: jax.Array, key: jax.Array, value: jax.Array, *, segment: jax.Array,
                     real: jax.Array, chunk: int) -> jax.Array:
    """(R, N, H, D) x3 -> (R, N, H, D): each token attends to the real tokens of its own
    segment at or before it. segment, real: (R, N) each token's segment id and whether it is a
    real step's. A query with no open key (a padded position) gets the mean of the values
    before it; real outputs never depend on it."""
    rows, tokens, heads, dim = query.shape
    query = query / math.sqrt(dim)
    one = jax.checkpoint(_rows)
    position = jnp.arange(tokens)
    outputs = []
    for start in range(0, tokens, chunk):
        end = min(start + chunk, tokens)
        allowed = ((segment[:, start:end, None] == segment[:, None, :end])
                   & real[:, None, :end]
                   & (position[None, :end] <= position[start:end, None])[None])
        outputs.append(jax.lax.map(
            lambda a: one(*a), (query[:, start:end], key[:, :end], value[:, :end], allowed)))
    return jnp.concatenate(outputs, axis=1)
