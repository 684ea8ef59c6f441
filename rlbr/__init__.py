"""rlbr: reinforcement learning from bagged rewards, in JAX."""

from rlbr.bags import Bag, BagSpec, cut_episode, parse_bags
from rlbr.errors import RlbrError

__version__ = "0.1.0"
__all__ = ["Bag", "BagSpec", "RlbrError", "cut_episode", "parse_bags", "__version__"]
