"""Block attention (rlbr.methods.rbt.block_attention): the tiles it lists are exactly those that a
packed row's causal, per-window mask leaves open; attention on them is dense masked attention,
values and gradients; and RBT's gradient step uses it only where it applies and pays, with the
dense step's loss and gradient."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rbt import ACT, OBS, TINY, fill, make

from rlbr.buffer import ReplayBuffer
from rlbr.methods import rbt
from rlbr.methods.rbt.block_attention import balance_rows, block_attention, bucket, tile_pairs
from rlbr.methods.rbt.transformer import RewardBagTransformer


def packed_rows(rows: int, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Segment ids and real-step masks (rows, steps) of windows of 1-30 steps laid end to end,
    each id the window's first position, the rest of a row padding (as pack_windows lays them)."""
    rng = np.random.default_rng(seed)
    segment, mask = np.zeros((rows, steps), np.int32), np.zeros((rows, steps), bool)
    for r in range(rows):
        at = 0
        while (n := int(rng.integers(1, 31))) <= steps - at and rng.random() > 0.05:
            segment[r, at:at + n], mask[r, at:at + n] = at, True
            at += n
    return segment, mask


def dense_mask(segment: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The model's token mask (rows, N, N): causal, own window, real keys."""
    seg, real = np.repeat(segment, 2, 1), np.repeat(mask, 2, 1)
    n = seg.shape[1]
    return np.tril(np.ones((n, n), bool))[None] & (seg[:, :, None] == seg[:, None, :]) \
        & real[:, None, :]


def test_bucket_pads_by_at_most_an_eighth_to_few_sizes():
    sizes = [bucket(n) for n in range(1, 4097)]
    assert all(n <= s <= 1.125 * n for n, s in enumerate(sizes, 1))
    assert sizes == sorted(sizes) and len(set(sizes)) <= 16 + 8 * 9


@pytest.mark.parametrize("tile", [8, 16, 50])
def test_the_listed_tiles_are_exactly_the_open_ones(tile):
    segment, mask = packed_rows(3, 70, seed=tile)
    pairs = tile_pairs(segment, mask, tile)
    open_pairs = pairs[pairs[:, 3] == 1]
    assert len(pairs) == bucket(len(open_pairs)) and (pairs[len(open_pairs):, 3] == 0).all()
    allowed = dense_mask(segment, mask)
    tiles = -(-allowed.shape[1] // tile)
    allowed &= np.repeat(mask, 2, 1)[:, :, None]  # real queries: padded ones are never read
    expected = {(r, i, j) for r in range(3) for i in range(tiles) for j in range(tiles)
                if allowed[r, i * tile:(i + 1) * tile, j * tile:(j + 1) * tile].any()}
    listed = {tuple(p[:3]) for p in open_pairs.tolist()}
    assert listed == expected and len(listed) == len(open_pairs)
    assert len(expected) < 3 * tiles * (tiles + 1) // 2, "short windows leave tiles closed"


@pytest.mark.parametrize("tile", [16, pytest.param(32, marks=pytest.mark.slow)])
def test_block_attention_is_dense_masked_attention(tile):
    """On every real query (padded ones are never read), in value and in gradient; 45 steps give
    90 tokens, not a multiple of either tile."""
    segment, mask = packed_rows(2, 45, seed=1)
    pairs = jnp.asarray(tile_pairs(segment, mask, tile))
    assert_dense_masked_attention(
        lambda q, k, v, **tokens: block_attention(q, k, v, pairs=pairs, tile=tile, **tokens),
        segment, mask)


def assert_dense_masked_attention(attend, segment: np.ndarray, mask: np.ndarray) -> None:
    """attend(q, k, v, segment=, real=) (per token) equals dense masked attention on every real
    query of random q, k, v (2 heads of 8), in value and in the gradient of a random weighting."""
    rng = np.random.default_rng(0)
    shape = (*segment.shape[:1], 2 * segment.shape[1], 2, 8)
    q, k, v = (jnp.asarray(rng.normal(size=shape), jnp.float32) for _ in range(3))
    real = np.repeat(mask, 2, 1)
    given = lambda q, k, v: attend(q, k, v, segment=jnp.repeat(segment, 2, 1), real=real)
    dense = lambda q, k, v: nn.dot_product_attention(
        q, k, v, mask=jnp.asarray(dense_mask(segment, mask))[:, None])
    np.testing.assert_allclose(given(q, k, v)[real], dense(q, k, v)[real], atol=1e-5)
    weights = jnp.asarray(rng.normal(size=q.shape), jnp.float32) * real[:, :, None, None]
    for a, b in zip(jax.grad(lambda *x: (given(*x) * weights).sum(), (0, 1, 2))(q, k, v),
                    jax.grad(lambda *x: (dense(*x) * weights).sum(), (0, 1, 2))(q, k, v),
                    strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_balanced_rows_pair_the_heaviest_with_the_lightest():
    load = np.random.default_rng(0).pareto(1.0, 40)
    order = balance_rows(load, 20)
    assert sorted(order.tolist()) == list(range(40))
    groups = load[order].reshape(20, 2).sum(1)
    ranked = np.sort(load)
    assert np.isclose(groups.max(), (ranked + ranked[::-1]).max())  # heaviest with lightest
    assert groups.max() < load.reshape(20, 2).sum(1).max()


BLOCK = dataclasses.replace(TINY, attention_tile=16, time_embedding=True, min_window=40)


def short_episode_buffer() -> ReplayBuffer:
    """Whole-episode bags of 3-12 steps: packed into rows of 40 steps (80 tokens, 5 tiles of 16),
    a row's open tiles are about its diagonal."""
    buf = fill(ReplayBuffer(2000, OBS, ACT), 0, 1)
    for k, length in enumerate(np.random.default_rng(0).integers(3, 13, 80)):
        fill(buf, 1, int(length), "traj", seed=k)
    return buf


def test_the_gradient_step_with_block_attention_has_the_dense_loss_and_gradient():
    learner = make(bags="traj", config=BLOCK).learner
    windows = short_episode_buffer().pack_windows(np.random.default_rng(3), 4, 40)
    blocked, dense = rbt.as_batch(windows, config=BLOCK), rbt.as_batch(windows)
    assert "pairs" in blocked and "pairs" not in dense
    assert blocked["pairs"][:, 3].sum() < 4 * 25 / 2
    grad = jax.jit(rbt.gradients)
    (g_block, aux_block), (g_dense, aux_dense) = (grad(learner, b, learner.key)
                                                  for b in (blocked, dense))
    for key in ("rbt_loss", "rbt_bag_loss", "rbt_state_loss"):
        np.testing.assert_allclose(aux_block[key], aux_dense[key], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g_block), jax.tree.leaves(g_dense), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_the_steps_of_one_call_share_out_whole_rows_each_with_its_own_tiles():
    """as_batch with (steps, rows): every row once, whole (its bags with it), and each step's
    list is its own rows' tiles, padded to the steps' longest."""
    windows = short_episode_buffer().pack_windows(np.random.default_rng(3), 12, 40)
    batch = rbt.as_batch(windows, (6, 2), BLOCK)
    dealt = batch["segment"].reshape(12, -1)
    assert sorted(map(bytes, dealt)) == sorted(map(bytes, windows.segment))
    for k, field in (("bag_reward", "bag_reward"), ("obs", "obs")):
        flat = batch[k].reshape(12, *batch[k].shape[2:])
        assert {bytes(x) for x in flat} == {bytes(x) for x in getattr(windows, field)}
    for step in range(6):
        own = tile_pairs(batch["segment"][step], batch["mask"][step], BLOCK.attention_tile)
        listed = batch["pairs"][step]
        assert (listed[:len(own)][own[:, 3] == 1] == own[own[:, 3] == 1]).all()
        assert listed[:, 3].sum() == own[:, 3].sum()


def test_fit_trains_on_block_attention_where_it_pays(monkeypatch):
    """Packed short windows: every step of the fit gets a tile list (one per step, one length)."""
    from rlbr.methods.rbt import method as rbt_method

    seen = []
    update = rbt_method.update

    def spy(learner, batches):
        seen.append(batches.get("pairs", np.zeros(0)).shape)
        return update(learner, batches)

    monkeypatch.setattr(rbt_method, "update", spy)
    method = make(bags="traj", config=dataclasses.replace(BLOCK, pack=True, batch_size=4,
                                                          train_steps=5))
    assert np.isfinite(method.fit(short_episode_buffer(), np.random.default_rng(0), 10)["rbt_loss"])
    assert len(seen) == 2 and all(len(s) == 3 and s[0] == 5 and s[2] == 4 for s in seen)


@pytest.mark.parametrize("change", [{"attention_tile": 0}, {"dropout": 0.1},
                                    {"micro_batches": 2}, {"pack": False}])
def test_dense_attention_where_block_attention_does_not_apply_or_pay(change):
    """Tile 0, dropout (block attention has none) or micro-batches: dense. Windows alone of
    whole 40-step bags leave open the causal half of their 5 x 5 tiles (15 of 25), where block
    attention costs about what dense attention does."""
    if "pack" in change:
        windows = fill(ReplayBuffer(2000, OBS, ACT), 40, 40, "fixed:40").sample_windows(
            np.random.default_rng(0), 8, 40)
        assert windows.mask.all()
        assert rbt.with_pairs(rbt.as_batch(windows), BLOCK, force=True)["pairs"][:, 3].sum() == 8 * 15
    else:
        windows = short_episode_buffer().pack_windows(np.random.default_rng(3), 4, 40)
    assert "pairs" not in rbt.as_batch(windows, config=dataclasses.replace(BLOCK, **change))


def test_the_model_refuses_block_attention_while_dropout_trains():
    """Traced only (jax.eval_shape): the refusal comes before any computation."""
    segment, mask = packed_rows(1, 40, seed=0)
    model = RewardBagTransformer(obs_dim=OBS, width=16, heads=2, dropout=0.1, attention_tile=16)
    inputs = (jnp.zeros((1, 40, OBS)), jnp.zeros((1, 40, ACT)), jnp.zeros((1, 40), jnp.int32),
              jnp.asarray(mask), jnp.asarray(segment))
    pairs = jnp.asarray(tile_pairs(segment, mask, 16))
    keys = {"params": jax.random.key(0), "dropout": jax.random.key(1)}
    init = lambda deterministic: jax.eval_shape(lambda: model.init(
        keys, *inputs, pairs=pairs, deterministic=deterministic))
    init(True)  # no dropout to leave out
    with pytest.raises(ValueError, match="dropout"):
        init(False)
