"""Chunked causal attention (rlbr.methods.rbt.causal_attention) is dense masked attention, in value
and gradient, on windows alone and on packed rows; RBT's model uses it on rows longer than one
tile, with the dense model's outputs."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_block_attention import assert_dense_masked_attention, packed_rows
from test_rbt import ACT, OBS, TINY

from rlbr.methods.rbt.causal_attention import causal_attention
from rlbr.methods.rbt import RBTLearner
from rlbr.methods.rbt.transformer import RewardBagTransformer


@pytest.mark.parametrize("layout", ["alone", "packed"])
def test_chunked_causal_attention_is_dense_masked_attention(layout):
    """45 steps give 90 tokens, not a multiple of the chunk of 16."""
    if layout == "packed":
        segment, mask = packed_rows(2, 45, seed=1)
    else:  # one window a row, padded at its end
        segment, mask = np.zeros((2, 45), np.int32), np.arange(45)[None] < np.array([[45], [30]])
    assert_dense_masked_attention(functools.partial(causal_attention, chunk=16), segment, mask)


def test_the_model_on_long_windows_gives_the_dense_outputs(monkeypatch):
    """Windows of 40 steps (80 tokens) with chunks of 16 take the chunked path (and the
    bidirectional layer row by row); chunk 0 is dense. Outputs and the gradient of a loss on
    the real steps."""
    from rlbr.methods.rbt import transformer

    calls = []
    monkeypatch.setattr(transformer, "causal_attention",
                        lambda *a, **k: calls.append(k["chunk"]) or causal_attention(*a, **k))
    rng = np.random.default_rng(0)
    inputs = dict(obs=jnp.asarray(rng.normal(size=(3, 40, OBS)), jnp.float32),
                  action=jnp.asarray(rng.normal(size=(3, 40, ACT)), jnp.float32),
                  timestep=jnp.tile(jnp.arange(40), (3, 1)),
                  mask=jnp.arange(40)[None] < jnp.array([[40], [25], [40]]))
    model = RewardBagTransformer(obs_dim=OBS, width=16, layers=1, heads=2, dropout=0.0,
                                 attention_chunk=16)
    params = model.init(jax.random.key(0), **inputs)
    calls.clear()
    chunked = model.apply(params, **inputs, readout_input=True)
    assert calls == [16]  # one layer
    dense_model = model.clone(attention_chunk=0)
    dense = dense_model.apply(params, **inputs, readout_input=True)
    assert calls == [16]
    real = np.asarray(inputs["mask"])
    for a, b in zip(chunked, dense, strict=True):  # r̂, ŝ and the readout features
        np.testing.assert_allclose(np.asarray(a)[real], np.asarray(b)[real], rtol=1e-4, atol=1e-5)

    def loss(m):
        def on_real_steps(p):
            reward, next_obs = m.apply(p, **inputs)
            return (reward * real).sum() + (next_obs * real[..., None]).sum()
        return on_real_steps

    for a, b in zip(jax.tree.leaves(jax.grad(loss(model))(params)),
                    jax.tree.leaves(jax.grad(loss(dense_model))(params)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_rbt_chunks_attention_on_a_cpu_only(monkeypatch):
    """Rows one at a time pay on a CPU's cache; on an accelerator the model stays dense."""
    make = lambda: RBTLearner.create(jax.random.key(0), OBS, ACT, TINY).model.attention_chunk
    assert make() == TINY.attention_chunk > 0
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert make() == 0
