"""The Reward Bag Transformer network (methods.md §3.1, with the fixes of §6.7 and §6.8).

Token layout: each step t of a window gives two tokens, s_t then a_t (the paper's order; the
authors' code puts a_t first). Both heads read h_t = [out(s_t); out(a_t)], the two outputs of
step t side by side: out(a_t) has seen s_0..s_t and a_0..a_t, everything r(s_t, a_t) and s_{t+1}
depend on, and out(s_t) carries s_t's own embedding straight to the heads. With out(a_t) alone
(the paper's "x_t aligned with a_t") s_t reaches the heads only through an attention hop that
must be learned first, which slows training (benchmarks/results/rbt-ablations/). In the authors'
layout the state head reads a token that has not seen s_t at all (methods.md §6.7).

The bidirectional layer's output r̂_t = Σ_l α_tl v_l has a flat optimum whenever a window
holds a single bag (the usual case: windows stay inside one episode, and `traj` or `fixed:100`
bags fill them): with uniform attention Σ_B r̂ = Σ_l v_l, so the loss is met while every r̂_t of
the bag equals the window's mean value, and training leaves it slowly. A learned logit on each
step's attention to itself (`self_bias`, ours) starts the layer near r̂_t = v_t and lets training
decide how much context to mix in (measured in benchmarks/results/rbt-ablations/).

Padding is a suffix of every window (rlbr.buffer.Windows), so causal attention alone keeps it
away from real positions; the key mask makes that hold for any mask, and the bidirectional layer
needs it anyway. Real outputs therefore never depend on what the padded positions hold. The
segment mask does the same between windows packed into one row: the model has no positional
input but the timestep, so a window's outputs are the same packed or alone. Given the list of
open tiles (`pairs`), the GPT blocks compute only those (rlbr.methods.rbt.block_attention): a row
of many short windows then costs about what its windows cost alone, not its full length squared.
Without it, long rows (whole 1000-step episodes) take chunked causal attention
(rlbr.methods.rbt.causal_attention), which skips the keys after each chunk of queries and keeps each
chunk's scores small enough for the cache.
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from rlbr.methods.rbt.block_attention import BIG_NEG, block_attention
from rlbr.methods.rbt.causal_attention import causal_attention


class Block(nn.Module):
    """Pre-LN GPT block: x += Drop(Attn(LN(x))); x += Drop(MLP(LN(x)))."""

    width: int
    heads: int
    mlp_ratio: int
    dropout: float

    @nn.compact
    def __call__(self, x, mask, deterministic: bool, attend=None):
        """`attend`: an attention function in place of dense masked attention (then `mask`
        is None), see RewardBagTransformer's `pairs`."""
        attn = nn.MultiHeadDotProductAttention(
            num_heads=self.heads, dropout_rate=self.dropout, deterministic=deterministic,
            attention_fn=attend or nn.dot_product_attention)
        x = x + nn.Dropout(self.dropout, deterministic=deterministic)(attn(nn.LayerNorm()(x), mask=mask))
        y = nn.Dense(self.mlp_ratio * self.width)(nn.LayerNorm()(x))
        y = nn.Dense(self.width)(nn.relu(y))
        return x + nn.Dropout(self.dropout, deterministic=deterministic)(y)


class RewardBagTransformer(nn.Module):
    """Per-step rewards r̂ (B, W) and next-state predictions ŝ (B, W, obs_dim) (None without the
    state head) for windows of obs (B, W, obs_dim), action (B, W, act_dim), episode timestep
    (B, W), real-step mask (B, W) and optional segment ids (B, W): steps attend only to real
    steps of their own segment (several windows packed in one row, rlbr.buffer.windows.pack_windows).

    bidirectional: r̂_t = Σ_l softmax_l(q_t·k_l / sqrt(d)) v_l over the real steps of the window
    (the paper's layer and scale); otherwise r̂_t = MLP(h_t) (the "w/o bidirectional" ablation).
    With `step_inputs` either head gains the same linear skip from step t's own inputs, so that
    the ablation takes away the attention alone.
    """

    obs_dim: int
    width: int = 64
    layers: int = 2
    heads: int = 2
    mlp_ratio: int = 4
    dropout: float = 0.1
    max_timestep: int = 1000
    bidirectional: bool = True
    state_head: bool = True
    reward_temperature: float | None = None
    """Divisor of q·k in the bidirectional layer; None: sqrt(width)."""
    self_bias: float = 0.0
    """Initial value of a learned logit added to q_t·k_t (each step's attention to itself)."""
    time_embedding: bool = True
    """Add the episode-timestep embedding to every token; without it every step reads row 0."""
    step_inputs: bool = False
    """The reward head also reads step t's own inputs s_t, a_t, s_{t+1} (`next_obs`), an MLP
    embedding of s_{t+1} and the terminated flag, beside h_t; r̂_t then adds a linear skip
    from step t's own [h_t, inputs], which the bidirectional layer would mix with other steps'
    and the ablation's MLP would bend (Hopper's reward is linear in them)."""

    attention_tile: int = 128
    """Tokens per tile of block attention (rlbr.methods.rbt.block_attention), used when a call
    passes `pairs` built for this tile."""
    attention_chunk: int = 512
    """Without `pairs`, rows longer than this many tokens take chunked causal attention
    (rlbr.methods.rbt.causal_attention), queries in chunks of this size, except while dropout
    trains (it has no attention dropout); their bidirectional layer runs one row at a time, so
    that its scores stay in the cache too. 0: always dense."""

    @nn.compact
    def __call__(self, obs, action, timestep, mask, segment=None, deterministic: bool = True,
                 readout_input: bool = False, next_obs=None, terminated=None, pairs=None):
        """(r̂, ŝ), or (r̂, ŝ, x) with `readout_input`: x (B, W, F) are the inputs of the
        reward's last affine map, r̂_t = x_t·w + b (see `readout`). With `pairs`
        (block_attention.tile_pairs of segment and mask) the GPT blocks compute attention on
        the listed tiles only; the outputs are the same up to rounding. It leaves out
        attention dropout, so it is refused while dropout trains."""
        batch, length = mask.shape
        if segment is None:
            segment = jnp.zeros(mask.shape, jnp.int32)
        same = (segment[:, :, None] == segment[:, None, :]) & mask[:, None, :]  # (B, query, key)
        d = self.width
        time = nn.Embed(self.max_timestep + 1, d, name="timestep_embed")(
            jnp.clip(timestep, 0, self.max_timestep) * self.time_embedding)
        s = nn.Dense(d, name="obs_embed")(obs) + time
        a = nn.Dense(d, name="action_embed")(action) + time
        x = jnp.stack([s, a], axis=2).reshape(batch, 2 * length, d)  # s_0, a_0, s_1, a_1, ...
        x = nn.Dropout(self.dropout, deterministic=deterministic)(nn.LayerNorm()(x))
        tokens = dict(segment=jnp.repeat(segment, 2, axis=1), real=jnp.repeat(mask, 2, axis=1))
        long_rows = bool(self.attention_chunk) and 2 * length > self.attention_chunk
        dropping = self.dropout > 0 and not deterministic
        attn_mask = None
        if pairs is not None:
            if dropping:
                raise ValueError("block attention has no attention dropout: train with dropout 0")
            attend = functools.partial(block_attention, pairs=pairs, tile=self.attention_tile,
                                       **tokens)
        elif long_rows and not dropping:
            attend = functools.partial(causal_attention, chunk=self.attention_chunk, **tokens)
        else:
            causal = jnp.tril(jnp.ones((2 * length, 2 * length), bool))
            token_same = jnp.repeat(jnp.repeat(same, 2, axis=1), 2, axis=2)
            attn_mask, attend = (causal[None] & token_same)[:, None], None
        for _ in range(self.layers):
            x = Block(d, self.heads, self.mlp_ratio, self.dropout)(x, attn_mask, deterministic,
                                                                   attend)
        h = nn.LayerNorm()(x).reshape(batch, length, 2 * d)  # [out(s_t); out(a_t)]
        g = h
        if self.step_inputs:
            e = nn.relu(nn.Dense(d, name="next_obs_embed")(next_obs))
            e = nn.LayerNorm()(nn.Dense(d, name="next_obs_hidden")(e))
            flag = terminated[..., None].astype(obs.dtype)
            g = jnp.concatenate([h, e, obs, action, next_obs, flag], -1)

        if self.bidirectional:
            q, k, v = jnp.split(nn.Dense(2 * d + 1, name="reward_qkv")(g), [d, 2 * d], axis=-1)
            temperature = math.sqrt(d) if self.reward_temperature is None else self.reward_temperature
            bias = self.param("self_bias", nn.initializers.constant(self.self_bias), ())
            mix = functools.partial(_mix, bias=bias, temperature=temperature)
            inputs = (q, k, v[..., 0], same, g if readout_input else None)
            if long_rows:  # one row at a time, each row's scores recomputed for the gradient
                reward, features = jax.lax.map(lambda x: jax.checkpoint(mix)(*x), inputs)
            else:
                reward, features = mix(*inputs)
        else:
            features = nn.relu(nn.Dense(max(d // 2, 1), name="reward_hidden")(g))
            reward = nn.Dense(1, name="reward_out")(features)[..., 0]
        if self.step_inputs:  # step t's own inputs also reach r̂_t linearly, past either head
            reward = reward + nn.Dense(1, use_bias=False, name="reward_skip")(g)[..., 0]
            features = jnp.concatenate([features, g], -1) if readout_input else None
        next_obs = nn.Dense(self.obs_dim, name="state_head")(h) if self.state_head else None
        return (reward, next_obs, features) if readout_input else (reward, next_obs)


def _mix(q, k, v, same, g, *, bias, temperature):
    """The bidirectional layer on (..., W, ·) inputs: (r̂, the readout features or None).
    r̂_t = Σ_l softmax_l(q_t·k_l / temperature + bias [l = t]) v_l over the steps `same` allows."""
    logits = jnp.einsum("...qd,...kd->...qk", q, k) / temperature
    logits = jnp.where(same, logits + bias * jnp.eye(q.shape[-2]), BIG_NEG)
    attention = jax.nn.softmax(logits, axis=-1)
    reward = jnp.einsum("...qk,...k->...q", attention, v)
    # Σ_l α_tl (h_l·w + b) = (Σ_l α_tl h_l)·w + b, as the attention weights sum to 1.
    features = None if g is None else jnp.einsum("...qk,...kf->...qf", attention, g)
    return reward, features


def with_readout(params: dict, bidirectional: bool, weight: jax.Array, bias: jax.Array) -> dict:
    """`params` with r̂'s last affine map set to x·weight + bias (weight a vector over x, or one
    value for all of it): the value column of the bidirectional layer's q/k/v projection and,
    with step inputs, the skip from them; or the MLP head's output layer."""
    name, column = ("reward_qkv", -1) if bidirectional else ("reward_out", 0)
    layers = dict(params["params"])
    value = layers[name]["kernel"]
    skip = layers["reward_skip"]["kernel"].shape[0] if "reward_skip" in layers else 0
    weight = jnp.broadcast_to(weight, (value.shape[0] + skip,))
    layers[name] = {"kernel": value.at[:, column].set(weight[:value.shape[0]]),
                    "bias": layers[name]["bias"].at[column].set(bias)}
    if skip:
        layers["reward_skip"] = {"kernel": weight[value.shape[0]:, None]}
    return {**params, "params": layers}
