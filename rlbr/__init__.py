"""rlbr: reinforcement learning from bagged rewards, in JAX."""

from rlbr.bags import Bag, BagSpec, cut_episode, parse_bags
from rlbr.envs import make_env
from rlbr.errors import RlbrError

__version__ = "0.1.0"
__all__ = ["Bag", "BagSpec", "RlbrError", "cut_episode", "load_run", "make_env", "parse_bags",
           "__version__"]


def __getattr__(name: str):
    # load_run brings in JAX and the training code; `import rlbr` alone stays light.
    if name == "load_run":
        from rlbr.train.trained import load_run

        return load_run
    raise AttributeError(f"module 'rlbr' has no attribute {name!r}")
