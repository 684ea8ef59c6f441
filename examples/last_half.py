"""A reward-redistribution method of your own, trained by `rlbr train` (run from this folder):

    rlbr train --method last_half:last-half --bags fixed:20

rlbr imports the module named before ':' (from the current folder or PYTHONPATH), which registers
the method named after it. `last-half` gives each bag's reward R(B) in equal shares to the last
half of the bag's steps and nothing to its first half, so each bag's labels still sum to R(B);
SAC trains on the labels. A method with a learned reward model also overrides `update` (train it,
relabel), `state_dict`/`load_state_dict` (so that checkpoints hold it) and, if it needs one, a
section of its own in the config; see rlbr/methods/base.py, rlbr/methods/rrd.py and
rlbr/methods/onthefly.py.
"""

from rlbr.methods import Method, register
from rlbr.methods.simple import add_rewards


@register
class LastHalf(Method):
    name = "last-half"

    def label(self, buffer, bags, lo, hi):
        """Labels for the bags that just closed: add R(B) / (|B| - |B| // 2) to each of the
        bag's last |B| - |B| // 2 steps (a step in two overlapping bags gets both shares)."""
        steps, bag = buffer.bag_steps(bags.id)  # every step of every bag, and its bag's index
        length = bags.length[bag]
        skipped = length // 2
        later = steps >= bags.start[bag] + skipped
        add_rewards(buffer, steps[later], (bags.reward[bag] / (length - skipped))[later])
