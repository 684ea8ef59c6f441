"""RBT, the Reward Bag Transformer (methods.md §3), and its three ablations.

A transformer reads a bag-aligned window of (s_t, a_t) pairs and gives every step a reward r̂_t;
it is trained so that the r̂ of each whole bag in the window sum to the bag's reward (plus a
next-state loss), and SAC trains on r̂. Departures from the authors' code, all from §6:

- targets are whole bags only (the buffer's bag-aligned windows), never partial bags and never
  step rewards; overlapping bags each give their own term, gap steps get no target;
- the same windows (bag-aligned, within one episode, episode timesteps, padded and masked) serve
  training and relabelling, and relabelling uses every output of one forward pass per window;
- tokens are s_t then a_t, and both heads read the two outputs of step t, which have seen
  s_0..s_t and a_0..a_t (see rlbr.methods.rbt.transformer);
- the bidirectional layer scales q·k by 1/sqrt(d), as the paper writes;
- weight decay skips biases and LayerNorm scales;
- ours, not in §6: no timestep embedding by default (`time_embedding`; the paper profile has
  it), as with fixed bags the timestep tells a step's place in its bag;
- ours, speed only: short windows may be packed several to a row (`pack`), and a gradient step
  on such rows computes attention on the open tiles of the mask only (`attention_tile`,
  rlbr.methods.rbt.block_attention); both leave every window's outputs as they are alone. Long
  rows otherwise take chunked causal attention (`attention_chunk`,
  rlbr.methods.rbt.causal_attention), the dense outputs up to rounding.

Modules, one job each: config.py (RBTConfig, PAPER), learner.py (the pure-JAX learner: state,
losses, update, forward pass), readout.py (the least-squares readout solve), windows.py
(windows in, r̂ out: tiling, chunked prediction, relabelling) and method.py (the Method classes,
with the window length and the training schedule). The network is rlbr.methods.rbt.transformer.
This package re-exports the names other code uses.
"""

from rlbr.methods.rbt.config import BLOCK_BELOW, PACK_BELOW, PAPER, RBTConfig
from rlbr.methods.rbt.learner import (BATCH_FIELDS, TRAIN_METRICS, RBTLearner, as_batch, bag_sums,
                                      discounted_bag_sums, forward, gradients, learner_bag_sums,
                                      loss_fn, predict, real_counts, update, update_step,
                                      with_pairs)
from rlbr.methods.rbt.method import (INIT_STREAM, RBT, RECOVERY_METRICS, RBTNoBidir, RBTNone,
                                     RBTNoState, uniform_share)
from rlbr.methods.rbt.readout import RIDGE_GRID, readout_sums, ridge_solve, solve_readout
from rlbr.methods.rbt.windows import predict_windows, relabel, tiles, window_chunks

__all__ = ["BATCH_FIELDS", "BLOCK_BELOW", "INIT_STREAM", "PACK_BELOW", "PAPER", "RBT", "RECOVERY_METRICS",
           "RIDGE_GRID", "TRAIN_METRICS", "RBTConfig", "RBTLearner", "RBTNoBidir", "RBTNoState",
           "RBTNone", "as_batch", "bag_sums", "discounted_bag_sums", "forward", "gradients",
           "learner_bag_sums", "loss_fn", "predict", "predict_windows", "readout_sums",
           "real_counts", "relabel", "ridge_solve", "solve_readout", "tiles", "uniform_share",
           "update", "update_step", "window_chunks", "with_pairs"]
