"""Saving and restoring pytrees (agents, reward models, optimiser states) with their structure
checked: what checkpoints and every learned method use."""

from __future__ import annotations

import numpy as np
from flax import serialization, traverse_util


def restore_pytree(template, state: dict):
    """`template` with the values of its saved `state`, or ValueError when the saved keys or array
    shapes are not the template's: flax's from_state_dict takes extra keys and other shapes
    silently, and a model saved by another architecture would then fail far from the load."""
    want = traverse_util.flatten_dict(serialization.to_state_dict(template), sep="/")
    got = traverse_util.flatten_dict(state, sep="/")
    if want.keys() != got.keys():
        missing, extra = sorted(want.keys() - got.keys()), sorted(got.keys() - want.keys())
        raise ValueError(f"saved keys differ (missing {missing[:3]}, extra {extra[:3]})")
    for key, value in want.items():
        if np.shape(value) != np.shape(got[key]):
            raise ValueError(f"{key} was saved with shape {np.shape(got[key])}, "
                             f"expected {np.shape(value)}")
    return serialization.from_state_dict(template, state)
