"""Learners that train on (redistributed) per-step rewards: SAC, the shared back-end."""

from rlbr.agents.sac import SAC, SACConfig, act, act_deterministic, q_values, update, update_step

__all__ = ["SAC", "SACConfig", "act", "act_deterministic", "q_values", "update", "update_step"]
