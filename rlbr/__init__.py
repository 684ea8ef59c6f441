"""rlbr: reinforcement learning from bagged rewards, in JAX."""

from rlbr.bags import Bag, BagSpec, cut_episode, parse_bags
from rlbr.envs import make_env
from rlbr.errors import RlbrError

__version__ = "0.1.0"
__all__ = ["Bag", "BagSpec", "RlbrError", "cut_episode", "make_env", "parse_bags", "__version__"]
