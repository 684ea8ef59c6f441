"""A reward-redistribution method of your own, trained by `rlbr train` (run from this folder):

    rlbr train --method last_half:last-half --bags fixed:20
    rlbr train --method last_half:last-half --bags fixed:20 --method-settings share=0.25
    rlbr redistribute LOG.npz --bags fixed:20 --method last_half:last-half --out r.npz \
        --set "method_settings=[share=0.25]"

rlbr imports the module named before ':' (from the current folder or PYTHONPATH), which registers
the method named after it. `last-half` gives each bag's reward R(B) in equal shares to the last
half of the bag's steps (the last `share` of them, half by default) and nothing to the others, so
each bag's labels still sum to R(B); SAC trains on the labels. Its settings are the dataclass
`Settings`, which `--method-settings FIELD=VALUE ...` sets (and a sweep spec's
`method_settings: [FIELD=VALUE, ...]`); spec.json records them with the run. A method with a
learned reward model also overrides `update` (train it, relabel) and `state_dict`/
`load_state_dict` (so that checkpoints hold it); see rlbr/methods/base.py, rlbr/methods/rrd.py
and rlbr/methods/onthefly.py.
"""

import dataclasses

import numpy as np

from rlbr.errors import RlbrError
from rlbr.methods import Method, register
from rlbr.methods.simple import add_rewards


@dataclasses.dataclass(frozen=True)
class LastHalfSettings:
    share: float = 0.5
    """The fraction of a bag's steps, counted back from its last, that get its reward (at least
    one step)."""

    def __post_init__(self):
        if not 0 < self.share <= 1:  # RlbrError: one line and exit code 2, before anything runs
            raise RlbrError(f"share must be in (0, 1], got {self.share}")


@register
class LastHalf(Method):
    name = "last-half"
    Settings = LastHalfSettings
    redistributes = True  # labels from the bags alone: `rlbr redistribute` can fit it on logs

    def label(self, buffer, bags, lo, hi):
        """Labels for the bags that just closed: add R(B) / k to each of the bag's last
        k = max(1, ceil(share x |B|)) steps (a step in two overlapping bags gets both shares)."""
        steps, bag = buffer.bag_steps(bags.id)  # every step of every bag, and its bag's index
        length = bags.length[bag]
        paid = np.maximum(1, np.ceil(self.settings.share * length - 1e-9)).astype(np.int64)
        later = steps >= bags.start[bag] + length - paid
        add_rewards(buffer, steps[later], (bags.reward[bag] / paid)[later])

