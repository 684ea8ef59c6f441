"""HC, HC-decomposition (Han et al. 2022; methods.md §7.3): our HC port, Singleton or GRU H.

SAC whose critic is Q = H + C: H the reward of the interval so far (the stretch since the last
bag reward reveal), C SAC's twin critic on the observation with the position in the interval
appended; the actor reads C only. One job per module: agent.py (HCConfig, the H networks and the
pure-JAX agent with its batches and joint step) and method.py (the interval columns beside the
buffer and the HC Method). This package re-exports the names other code uses.
"""

from rlbr.methods.hc.agent import (METRICS, HCAgent, HCConfig, Layout, MaskedGRU, RecurrentH,
                                   SingletonH, history, history_network, interval_error,
                                   next_history, sample_batch, through_slots, update, update_step,
                                   with_position)
from rlbr.methods.hc.method import (HC, IntervalMirror, interval_columns, longest_interval,
                                    next_position)

__all__ = ["HC", "METRICS", "HCAgent", "HCConfig", "IntervalMirror", "Layout", "MaskedGRU",
           "RecurrentH", "SingletonH", "history", "history_network", "interval_columns",
           "interval_error", "longest_interval", "next_history", "next_position", "sample_batch",
           "through_slots", "update", "update_step", "with_position"]
