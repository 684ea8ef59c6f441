"""Fitting a redistribution method on logged bags, and the exact-sum projection.

`fit` puts the logged steps and their bags into the project's replay buffer, lets the method
label them as the training loop would (`Method.receive`), and runs the method's own reward-model
training for the given gradient steps (`Method.fit_bags`): the same code a training run uses,
with no agent and no environment. The fitted model predicts r̂ on these or other logged steps.
`from_run` starts instead from the reward model a training run learned online, to apply it to
logged steps as it is or after more fitting on them.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from rlbr.bags import BagReward
from rlbr.buffer import ranges
from rlbr.errors import RlbrError
from rlbr.methods import METHODS, Method, get_method
from rlbr.offline.data import LoggedData


def offline_methods() -> list[str]:
    """Names of the methods rlbr.offline can fit (Method.redistributes)."""
    return [name for name, cls in METHODS.items() if cls.redistributes]


def check_offline(method: str) -> type[Method]:
    """The class of a method rlbr.offline can fit: a registered name, or MODULE:NAME of a method
    of your own (imported first) that sets Method.redistributes."""
    if ":" not in method and method not in METHODS:
        raise RlbrError(f"unknown method {method!r} (choose from {', '.join(offline_methods())} "
                        "or MODULE:NAME)")
    cls = get_method(method)
    if not cls.redistributes:
        raise RlbrError(f"method {method!r} needs an agent or an environment; rlbr.offline fits "
                        f"{', '.join(offline_methods())}, or a method of your own that sets "
                        "Method.redistributes")
    return cls


class Prediction(NamedTuple):
    """r̂ per step, its std per step (None where the method has none), and each bag's aggregate
    of r̂ (Σ_B r̂ under the default --bag-reward sum; in the data's stored bag order:
    LoggedData.in_input_order gives the input order)."""

    reward_hat: np.ndarray
    reward_std: np.ndarray | None
    bag_sum_hat: np.ndarray


def bag_aggregates(values: np.ndarray, data: LoggedData) -> np.ndarray:
    """Each bag's aggregate (data.aggregate, the --bag-reward) of a per-step array: Σ_B under
    the default sum."""
    agg = data.aggregate
    if agg.kind == "sum":
        cumsum = np.concatenate([[0.0], np.cumsum(values, dtype=np.float64)])
        return cumsum[data.bag_end + 1] - cumsum[data.bag_start]
    lengths = data.bag_end - data.bag_start + 1
    steps, bag = ranges(data.bag_start, lengths)
    first = np.cumsum(lengths) - lengths
    picked = np.asarray(values, np.float64)[steps]
    if not agg.linear:
        return (np.maximum if agg.kind == "max" else np.minimum).reduceat(picked, first)
    weighted = np.add.reduceat(agg.weights(0, steps - data.bag_start[bag]) * picked, first)
    return weighted / agg.label_scale(lengths)


def check_exact(aggregate: BagReward) -> None:
    """Refuse the exact projection for a bag reward that is no weighted sum of step rewards."""
    if not aggregate.linear:
        raise RlbrError(f"--exact-sum: bag reward {aggregate.text} is not a weighted sum of step "
                        "rewards (sum, mean, discounted:G), so no projection makes r̂ match it")


def exact_sum(reward_hat: np.ndarray, data: LoggedData) -> np.ndarray:
    """r̂ changed as little as possible (least squares, the minimum-norm correction) so that
    every bag's aggregate of r̂ is its reward: r̂ + Aᵀ(AAᵀ)⁻¹(R − Ar̂), A the bag-by-step
    matrix of the aggregate's weights (0/1 for sums, 1/|B| for means, G^(t−b) for discounted
    sums; max and min are no weighted sums, and are refused). For sums without overlaps this
    shifts each bag's steps by (R(B) − Σ_B r̂)/|B|; with overlaps it is the orthogonal
    projection onto all the bag constraints at once, a step in two bags moving for both; steps
    in no bag keep r̂. AAᵀ is invertible, as no two bags share a start."""
    agg = data.aggregate
    check_exact(agg)
    lengths = data.bag_end - data.bag_start + 1
    cols, rows = ranges(data.bag_start, lengths)
    weights = agg.weights(0, cols - data.bag_start[rows]) / agg.label_scale(lengths)[rows]
    a = scipy.sparse.csr_matrix((weights, (rows, cols)), shape=(len(lengths), data.num_steps))
    residual = data.bag_reward.astype(np.float64) - a @ reward_hat.astype(np.float64)
    multipliers = scipy.sparse.linalg.spsolve((a @ a.T).tocsc(), residual)
    return (reward_hat + a.T @ np.atleast_1d(multipliers)).astype(np.float32)


@dataclasses.dataclass
class Fitted:
    """A method fitted on logged bags: `train` continues the fit, `predict` gives r̂."""

    method: Method
    data: LoggedData
    rng: np.random.Generator
    steps: int = 0
    metrics: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.buffer = self.data.to_buffer()
        self.method.attach(self.buffer)
        self.method.prepare(self.buffer)
        self.method.receive(self.buffer, self.buffer.bags(), 0, self.buffer.settled)

    def train(self, steps: int) -> dict[str, float]:
        """`steps` more gradient steps of the method's reward model; returns its metrics."""
        if steps > 0:
            self.metrics = self.method.fit_bags(self.buffer, self.rng, steps)
            self.steps += steps
        return self.metrics

    def predict(self, data: LoggedData | None = None, exact: bool = False) -> Prediction:
        """r̂ (and its std where the method has one) on `data`'s steps (default: the training
        data); with `exact`, projected so that each bag's r̂ sums to its reward (exact_sum). On
        other data, the bags matter where the method reads them: windows that keep bags whole
        (rbt), the label of a method that learns no r̂ (uniform, ircr)."""
        data = self.data if data is None else data
        buffer = self.buffer if data is self.data else data.to_buffer()
        if buffer is not self.buffer:
            self.method.prepare(buffer)
        n = data.num_steps
        reward = self.method.predict(buffer, 0, n)
        if reward is None:
            if buffer is not self.buffer:
                self.method.label(buffer, buffer.bags(), 0, n)
            reward = buffer.reward[:n].copy()
        reward = np.asarray(reward, np.float32)
        std = self.method.predict_std(buffer, 0, n)
        if exact:
            reward = exact_sum(reward, data)
        return Prediction(reward, None if std is None else np.asarray(std, np.float32),
                          bag_aggregates(reward, data))


def offline_config():
    """The TrainConfig whose method sections rlbr.offline fits with by default: the training
    defaults, except that rbt packs its windows when that pays (RBTConfig.pack = None), as
    logged episodes often are much shorter than the longest bag's window."""
    from rlbr.train.config import TrainConfig  # the edge: a method's sections live there

    config = TrainConfig()
    return dataclasses.replace(config, rbt=dataclasses.replace(config.rbt, pack=None))


def fit(method: str, data: LoggedData, *, steps: int = 1000, seed: int = 0,
        config=None) -> Fitted:
    """Fit the redistribution method named `method` on `data`'s bags for `steps` gradient steps
    (none for methods that learn nothing). `config` is a TrainConfig whose section for the
    method is used (default: `offline_config()`); its `method`, `seed`, `bags` and
    `bag_reward` are set here (`bags` to `traj` when the bags are explicit, so that rbt's window
    grows to the longest bag as with whole-episode bags; `bag_reward` to the data's aggregate,
    which a method that cannot read it refuses)."""
    check_offline(method)
    if steps < 0:
        raise RlbrError(f"steps must be >= 0, got {steps}")
    from rlbr.train.config import build_method
    from rlbr.train.loop import check_bag_reward

    check_bag_reward(data.aggregate.text, method)  # the method must read what the bags report
    config = offline_config() if config is None else config
    config = dataclasses.replace(config, method=method, seed=seed, bags=data.bag_spec or "traj",
                                 bag_reward=data.aggregate.text)
    model = Fitted(build_method(config, data.obs.shape[1], data.actions.shape[1]), data,
                   np.random.default_rng(seed))
    model.train(steps)
    return model


def check_redistributes(method: Method) -> None:
    """Refuse a trained run's method that learns no reward for logged steps."""
    if not method.redistributes:
        raise RlbrError(f"the run's method {method.name} learns no reward for logged steps; "
                        f"rlbr.offline applies {', '.join(offline_methods())}, or a method of "
                        "your own that sets Method.redistributes")


def from_run(run, data: LoggedData, *, steps: int = 0, seed: int = 0) -> Fitted:
    """The reward model of a training run (a run directory, or rlbr.load_run's TrainedRun), as
    its latest checkpoint holds it, set on `data`'s steps and bags; `steps` more gradient steps
    fit it further on them (none by default: r̂ is the run's model's). The run's method must set
    Method.redistributes, and the data must have the run's observation and action sizes. The
    method keeps the run's settings and bag protocol (rbt's windows: as long as the run's
    longest bag, or the longest bag here where that is longer). A TrainedRun's method is the
    one set on these data, not a copy: load the run again to apply it to other data afresh."""
    from rlbr.train.trained import TrainedRun, load_run

    run = run if isinstance(run, TrainedRun) else load_run(run)
    method = run.method
    check_redistributes(method)
    sizes, ours = (data.obs.shape[1], data.actions.shape[1]), (method.obs_dim, method.act_dim)
    if sizes != ours:
        raise RlbrError(f"data: observations and actions of sizes {sizes}, but the run "
                        f"{run.directory} ({run.config.env}) has {ours}")
    if steps < 0:
        raise RlbrError(f"steps must be >= 0, got {steps}")
    if data.aggregate != method.bag_reward:
        raise RlbrError(f"data: its bags report {data.aggregate.text} of their step rewards, "
                        f"the run's bags reported {method.bag_reward.text}; the run's model reads "
                        "bags as it was trained on them (give the data the run's --bag-reward)")
    model = Fitted(method, data, np.random.default_rng(seed))
    model.train(steps)
    return model
