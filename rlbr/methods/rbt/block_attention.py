"""Attention computed only on the tiles of the score matrix that a mask can leave open.

A packed row (rlbr.buffer.windows.pack_windows) holds several windows end to end, and the
Reward Bag Transformer lets a token see only earlier tokens of its own window. Dense attention
over the row still computes every (query, key) pair and masks most of them away: for a row of
1000 steps of short windows, nearly all of its 2000 x 2000 token pairs. Here the tokens of each
row are cut into tiles of `tile` tokens, the host lists the (row, query tile, key tile) triples
in which some pair is open (`tile_pairs`: the key tile is not after the query tile, and both hold
real tokens of one window), and the scores are computed on those tiles only (`block_attention`).

Each listed tile gives its partial softmax (its row maxima, sums of exponentials and weighted
values); the partials of one query tile are merged exactly, as flash attention merges them, so
the result is dense masked attention's up to float rounding. Both maxima are stop-gradient: they
only keep the exponentials in range and the result does not depend on them.

The list is built on the host, from the segment ids the packing wrote, so its length changes with
the batch; it is padded to one of a few sizes (`bucket`) with closed triples, so that a run
compiles the update a few times, not once per batch. The gradient steps of one jitted call share
one padded length, that of their heaviest step, so their rows are first dealt out to balance
the steps (`balance_rows`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

BIG_NEG = -1e9
"""Finite logit for closed pairs, shared by every attention of the Reward Bag Transformer
(dense, block, chunked): a row with no open key (an all-padding window) stays finite."""


def bucket(n: int) -> int:
    """The padded length of a list of n tiles: n rounded up to a multiple of an eighth of the
    power of two below it (at most 1/8 more; eight compilations per doubling at most, and one
    where every batch lists the same tiles, as windows of whole episodes of one length do)."""
    step = 1 << max(n.bit_length() - 4, 0)
    return max(-(-n // step) * step, 1)


def open_tiles(segment: np.ndarray, mask: np.ndarray, tile: int,
               tokens_per_step: int = 2) -> np.ndarray:
    """(P, 3) int64 rows (row, query tile, key tile) for windows of `segment` ids and the
    real-step `mask` (R, W), each step giving `tokens_per_step` consecutive tokens: every triple
    in which a real query token may see a real key token of its own segment at or before it,
    by row."""
    seg = np.repeat(segment, tokens_per_step, axis=1)
    real = np.repeat(mask, tokens_per_step, axis=1)
    rows, tokens = seg.shape
    tiles = -(-tokens // tile)
    pad = tiles * tile - tokens
    seg = np.pad(seg, ((0, 0), (0, pad)))
    real = np.pad(real, ((0, 0), (0, pad)))
    ids = np.unique(seg[real]) if real.any() else np.zeros(0, seg.dtype)
    # holds[r, t, s]: tile t of row r has a real token of segment ids[s]
    holds = np.zeros((rows, tiles, len(ids)), np.int32)
    r, t = np.nonzero(real)
    holds[r, t // tile, np.searchsorted(ids, seg[r, t])] = 1
    meet = np.einsum("rqs,rks->rqk", holds, holds) > 0
    meet &= np.tril(np.ones((tiles, tiles), bool))
    return np.stack(np.nonzero(meet), 1)


def padded(found: np.ndarray, size: int | None = None) -> np.ndarray:
    """open_tiles' triples with open = 1, then closed triples (open = 0) up to `size` (by
    default bucket(P)): (size, 4) int32."""
    size = bucket(len(found)) if size is None else size
    rows = np.concatenate([found, np.ones((len(found), 1), found.dtype)], 1)
    return np.concatenate([rows, np.zeros((size - len(found), 4), found.dtype)]).astype(np.int32)


def tile_pairs(segment: np.ndarray, mask: np.ndarray, tile: int) -> np.ndarray:
    """The (P, 4) list block_attention reads for one forward pass over these rows: open_tiles
    padded to bucket(P)."""
    return padded(open_tiles(segment, mask, tile))


def balance_rows(load: np.ndarray, groups: int) -> np.ndarray:
    """A permutation of rows that deals them into `groups` groups of equal size, each next row
    (heaviest `load` first) to the lightest group with room, so that the heaviest group, whose
    tile count every group's padded list takes, stays near the mean."""
    size = len(load) // groups
    total, count = np.zeros(groups), np.zeros(groups, int)
    slots = [[] for _ in range(groups)]
    for row in np.argsort(-load, kind="stable"):
        room = np.flatnonzero(count < size)
        g = room[np.argmin(total[room])]
        slots[g].append(row)
        total[g] += load[row]
        count[g] += 1
    return np.concatenate([np.sort(s) for s in slots])


def block_attention(query: jax.Array, key: jax.Array, value: jax.Array, *, pairs: jax.Array,
                    segment: jax.Array, real: jax.Array, tile: int) -> jax.Array:
    """Causal attention within segments, (R, N, H, D) x3 -> (R, N, H, D), on the listed tiles.

    pairs: tile_pairs' (P, 4); segment, real: (R, N) each token's segment id and whether it is
    a real step's. A query with no open key (a padded position) gets the mean of the values of
    its listed tiles, or zero; real outputs never depend on it."""
    rows, tokens, heads, dim = query.shape
    tiles = -(-tokens // tile)
    pad = tiles * tile - tokens

    def tiled(x):
        x = jnp.pad(x, ((0, 0), (0, pad)) + ((0, 0),) * (x.ndim - 2))
        return x.reshape(rows, tiles, tile, *x.shape[2:])

    q, k, v = tiled(query / math.sqrt(dim)), tiled(key), tiled(value)
    seg, ok = tiled(segment), tiled(real)
    row, qi, ki, open_ = pairs[:, 0], pairs[:, 1], pairs[:, 2], pairs[:, 3] > 0
    scores = jnp.einsum("pqhd,pkhd->phqk", q[row, qi], k[row, ki])
    position = jnp.arange(tile)
    allowed = ((seg[row, qi][:, :, None] == seg[row, ki][:, None, :])
               & ok[row, ki][:, None, :] & open_[:, None, None]
               & ((ki[:, None, None] * tile + position[None, None, :])
                  <= (qi[:, None, None] * tile + position[None, :, None])))
    scores = jnp.where(allowed[:, None], scores, BIG_NEG)
    peak = jax.lax.stop_gradient(scores.max(-1))  # (P, H, q)
    weights = jnp.exp(scores - peak[..., None])
    total = weights.sum(-1)
    out = jnp.einsum("phqk,pkhd->pqhd", weights, v[row, ki])
    # merge the tiles of each query tile: rescale each to the largest peak among them
    group = row * tiles + qi
    top = jax.lax.stop_gradient(jax.ops.segment_max(peak, group, rows * tiles))
    scale = jnp.exp(peak - top[group])  # (P, H, q)
    numer = jax.ops.segment_sum(out * jnp.swapaxes(scale, 1, 2)[..., None], group, rows * tiles)
    denom = jax.ops.segment_sum(total * scale, group, rows * tiles)
    result = numer / jnp.maximum(jnp.swapaxes(denom, 1, 2)[..., None], 1e-30)
    return result.reshape(rows, tiles * tile, heads, dim)[:, :tokens]
