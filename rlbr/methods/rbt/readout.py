"""RBT's least-squares readout (RBTConfig.least_squares_readout): r̂'s last affine map set to
the exact minimum of the bag loss given the rest of the network.

Σ_B r̂ is linear in that map, so the bag loss is a weighted least squares on each bag's summed
readout inputs (`readout_sums`), solved with a ridge (`ridge_solve`) in float64 on the host.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rlbr.buffer import Windows
from rlbr.methods.rbt.config import RBTConfig
from rlbr.methods.rbt.learner import RBTLearner, forward, learner_bag_sums
from rlbr.methods.rbt.windows import window_chunks
from rlbr.methods.rbt.transformer import with_readout


@jax.jit
def readout_sums(learner: RBTLearner, batch: dict) -> jax.Array:
    """Each candidate bag's Σ_B [x_t, 1] (B, K, F + 1), x_t the readout inputs: Σ_B r̂ is this
    times [w, b]."""
    _, _, x = forward(learner, learner.params, batch, readout_input=True)
    x = jnp.concatenate([x, jnp.ones_like(x[..., :1])], axis=-1)
    return learner_bag_sums(learner, x, batch)


RIDGE_GRID = 10.0 ** np.arange(-6, 2)
"""Relative ridges the readout's least squares chooses from (RBTConfig.readout_ridge = None)."""


def _normal_equations(phi: np.ndarray, target: np.ndarray, weight: np.ndarray):
    weighted = phi * weight[:, None]
    return weighted.T @ phi, weighted.T @ target


def _ridge(gram: np.ndarray, rhs: np.ndarray, ridge: float) -> np.ndarray:
    scale = max(np.trace(gram) / len(gram), 1e-12)
    return np.linalg.solve(gram + ridge * scale * np.eye(len(gram)), rhs)


def ridge_solve(phi: np.ndarray, target: np.ndarray, weight: np.ndarray,
                ridge: float | None) -> np.ndarray:
    """argmin_x Σ_i weight_i (phi_i·x - target_i)² + ridge · (mean diagonal of the normal
    matrix) · |x|²; ridge None: the RIDGE_GRID value with the lowest weighted error on every
    fifth row when solved on the others (the largest when there are too few rows to hold out)."""
    if ridge is None:
        held = np.arange(len(phi)) % 5 == 0
        if held.all() or not held.any():
            ridge = RIDGE_GRID[-1]
        else:
            fit = _normal_equations(phi[~held], target[~held], weight[~held])  # formed once
            errors = [np.sum(weight[held] * np.square(phi[held] @ _ridge(*fit, r) - target[held]))
                      for r in RIDGE_GRID]
            ridge = RIDGE_GRID[int(np.argmin(errors))]
    return _ridge(*_normal_equations(phi, target, weight), ridge)


def solve_readout(learner: RBTLearner, windows: Windows,
                  batch: int = RBTConfig.relabel_batch) -> RBTLearner:
    """The learner with r̂'s last affine map set to the ridge least-squares minimum of its bag
    loss over the target bags of `windows` (RBTConfig.least_squares_readout)."""
    c = learner.config
    phi = np.concatenate([np.asarray(readout_sums(learner, b), np.float64)[:part.stop - part.start]
                          [windows.bag_mask[part]]
                          for part, b in window_chunks(windows, batch, whole=True)])
    target = windows.bag_reward[windows.bag_mask].astype(np.float64)
    length = (windows.bag_hi - windows.bag_lo + 1)[windows.bag_mask]
    weight = 1.0 / length if c.length_weighted else np.ones(len(phi))
    solution = ridge_solve(phi, target, weight, c.readout_ridge)
    params = with_readout(learner.params, learner.model.bidirectional,
                          jnp.asarray(solution[:-1], jnp.float32),
                          jnp.asarray(solution[-1], jnp.float32))
    return learner.replace(params=params)
