"""Offline redistribution: fit a method on logged steps with bag rewards, without an
environment (`rlbr redistribute`; design.md, "Offline redistribution").

    data = rlbr.offline.load("log.npz", bags="fixed:100")   # or logged_data(arrays...)
    model = rlbr.offline.fit("rbt", data, steps=1000, seed=0)
    reward_hat, reward_std, bag_sum_hat = model.predict(exact=True)
    model = rlbr.offline.from_run("runs/Hopper-v5/fixed_100/rbt/seed0", data)   # learned online
"""

from rlbr.offline.data import LoggedData, load, logged_data
from rlbr.offline.fit import (Fitted, Prediction, exact_sum, fit, from_run, offline_config,
                             offline_methods)

__all__ = ["Fitted", "LoggedData", "Prediction", "exact_sum", "fit", "from_run", "load",
           "logged_data", "offline_config", "offline_methods"]
