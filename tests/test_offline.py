"""rlbr.offline and `rlbr redistribute`: every offline method fits logged bags from an .npz (cut
or explicit, overlapping bags) and from a local Minari dataset; --exact-sum keeps bag sums;
malformed data is refused with one line before anything is written."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import rlbr.offline as offline
from rlbr.cli import main
from rlbr.errors import RlbrError
from rlbr.methods.rbt import RBTConfig
from rlbr.train.config import TrainConfig

TINY_RBT = {"layers": 1, "width": 16, "heads": 1, "mlp_ratio": 1, "batch_size": 2,
            "min_window": 16, "max_episode_steps": 64, "train_steps": 2, "relabel_batch": 4,
            "readout_steps": None}
TINY_SET = [a for k, v in TINY_RBT.items()
            for a in ("--set", f"rbt.{k}={'null' if v is None else v}")]
CONFIG = TrainConfig(rbt=RBTConfig(**TINY_RBT, pack=None))  # pack: rlbr.offline's default
METHODS = offline.offline_methods()
CORE = ("uniform", "rrd", "rbt", "lrr")
"""The methods that every data source is tried with in the default suite; the others are tried
on cut bags there and on every source under `-m slow` (their fitting code is the same)."""
EVERY_SOURCE = [pytest.param(m, marks=() if m in CORE else pytest.mark.slow) for m in METHODS]
LENGTHS = (30, 45, 25, 40)


def arrays(lengths=LENGTHS, seed=0) -> dict[str, np.ndarray]:
    """A small log: episodes of `lengths` steps, a step reward linear in (s, a, s')."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    actions = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    next_obs = (obs + 0.1 * rng.normal(size=(n, 4))).astype(np.float32)
    terminated, truncated = np.zeros(n, bool), np.zeros(n, bool)
    ends = np.cumsum(lengths) - 1
    terminated[ends[::2]] = True
    truncated[ends[1::2]] = True
    rewards = (next_obs[:, 0] - obs[:, 0] + actions[:, 1]).astype(np.float32)
    return {"obs": obs, "actions": actions, "next_obs": next_obs, "terminated": terminated,
            "truncated": truncated, "rewards": rewards}


def overlapping_bags(lengths=LENGTHS) -> dict[str, np.ndarray]:
    """Explicit bags of 12 steps starting every 8 steps (4 shared with the next), leaving the
    last steps of each episode in no bag, given in shuffled order."""
    starts, ends = [], []
    first = 0
    for n in lengths:
        for s in range(0, n - 12, 8):
            starts.append(first + s)
            ends.append(first + s + 11)
        first += n
    order = np.random.default_rng(1).permutation(len(starts))
    return {"bag_start": np.array(starts)[order], "bag_end": np.array(ends)[order]}


def with_explicit_bags(a: dict) -> dict:
    bags = overlapping_bags()
    cs = np.concatenate([[0.0], np.cumsum(a["rewards"], dtype=np.float64)])
    return {**a, **bags, "bag_reward": cs[bags["bag_end"] + 1] - cs[bags["bag_start"]]}


def redistribute(args, capsys) -> tuple[int, str, str]:
    """`rlbr redistribute ARGS` for 2 gradient steps, the rbt variants made tiny."""
    method = args[args.index("--method") + 1]
    rc = main(["redistribute", *args, "--steps", "2", *(TINY_SET if "rbt" in method else [])])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_bag_sums(out: dict, start, end, reward=None, atol=1e-4):
    cs = np.concatenate([[0.0], np.cumsum(out["reward_hat"], dtype=np.float64)])
    np.testing.assert_allclose(out["bag_sum_hat"], cs[end + 1] - cs[start], atol=atol)
    if reward is not None:
        np.testing.assert_allclose(out["bag_sum_hat"], reward, atol=1e-5)


@pytest.mark.parametrize("method", [pytest.param(m, marks=pytest.mark.slow)
                                    if m in ("rbt-nobidir", "rbt-nostate") else m for m in METHODS])
def test_every_method_on_cut_bags(method, tmp_path, capsys):
    a = arrays()
    np.savez(tmp_path / "log.npz", **a)
    rc, out, _ = redistribute([str(tmp_path / "log.npz"), "--bags", "fixed:10", "--method",
                               method, "--out", str(tmp_path / "out.npz")], capsys)
    assert rc == 0
    assert "Pearson r" in out
    result = dict(np.load(tmp_path / "out.npz"))
    assert result["reward_hat"].shape == (sum(LENGTHS),)
    assert np.isfinite(result["reward_hat"]).all()
    assert len(result["bag_sum_hat"]) == sum(-(-n // 10) for n in LENGTHS)
    assert_bag_sums(result, result["bag_start"], result["bag_end"])


@pytest.mark.parametrize("method", EVERY_SOURCE)
def test_every_method_on_explicit_overlapping_bags(method, tmp_path, capsys):
    a = with_explicit_bags(arrays())
    np.savez(tmp_path / "log.npz", **a)
    rc, _, _ = redistribute([str(tmp_path / "log.npz"), "--method", method, "--out",
                             str(tmp_path / "out.npz"), "--exact-sum"], capsys)
    assert rc == 0
    result = dict(np.load(tmp_path / "out.npz"))
    # bag_sum_hat comes back in the order the bags were given, and --exact-sum makes every
    # overlapping bag's constraint hold
    np.testing.assert_array_equal(result["bag_start"], a["bag_start"])
    assert_bag_sums(result, a["bag_start"], a["bag_end"], a["bag_reward"])


@pytest.fixture
def minari_log(tmp_path, monkeypatch):
    """A local Minari dataset of arrays(), in a temporary MINARI_DATASETS_PATH."""
    import gymnasium as gym
    from minari import create_dataset_from_buffers
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    a = arrays()
    buffers, first = [], 0
    for k, n in enumerate(LENGTHS):
        s = slice(first, first + n)
        observations = np.concatenate([a["obs"][s], a["next_obs"][s][-1:]])
        a["next_obs"][s][:-1] = a["obs"][s][1:]  # consecutive in a Minari episode
        buffers.append(EpisodeBuffer(id=k, observations=observations, actions=a["actions"][s],
                                     rewards=a["rewards"][s].astype(np.float64),
                                     terminations=a["terminated"][s],
                                     truncations=a["truncated"][s], infos={}))
        first += n
    box = lambda d: gym.spaces.Box(-np.inf, np.inf, (d,), np.float32)
    with warnings.catch_warnings():  # minari asks for an env spec and metadata
        warnings.simplefilter("ignore", UserWarning)
        create_dataset_from_buffers("rlbr-test/log-v0", buffers, observation_space=box(4),
                                    action_space=box(2))
    return a


@pytest.mark.parametrize("method", EVERY_SOURCE)
def test_every_method_on_a_local_minari_dataset(method, minari_log, capsys):
    import minari

    rc, out, _ = redistribute(["minari:rlbr-test/log-v0", "--bags", "fixed:10", "--method",
                               method, "--out", "minari:rlbr-test/log-hat-v0", "--exact-sum"],
                              capsys)
    assert rc == 0 and "Pearson r" in out
    data = offline.logged_data(**minari_log, bags="fixed:10")
    written = list(minari.load_dataset("rlbr-test/log-hat-v0").iterate_episodes())
    assert [len(e.rewards) for e in written] == list(LENGTHS)
    np.testing.assert_array_equal(np.concatenate([e.observations[:-1] for e in written]),
                                  data.obs)
    reward_hat = np.concatenate([e.rewards for e in written])
    assert_bag_sums({"reward_hat": reward_hat, "bag_sum_hat": data.bag_reward},
                    data.bag_start, data.bag_end, atol=1e-5)


def test_exact_sum_is_the_least_squares_projection_onto_overlapping_bags():
    a = with_explicit_bags(arrays())
    data = offline.logged_data(**a)
    reward_hat = np.random.default_rng(2).normal(size=data.num_steps).astype(np.float32)
    projected = offline.exact_sum(reward_hat, data)
    matrix = np.zeros((len(data.bag_start), data.num_steps))
    for i, (s, e) in enumerate(zip(data.bag_start, data.bag_end)):
        matrix[i, s:e + 1] = 1
    np.testing.assert_allclose(matrix @ projected, data.bag_reward, atol=1e-5)
    expected = reward_hat + np.linalg.pinv(matrix) @ (data.bag_reward - matrix @ reward_hat)
    np.testing.assert_allclose(projected, expected, atol=1e-5)
    gaps = matrix.sum(0) == 0
    assert gaps.any() and (matrix.sum(0) == 2).any()
    np.testing.assert_array_equal(projected[gaps], reward_hat[gaps])


def test_exact_sum_matches_cut_bags_and_keeps_a_learned_model_otherwise_unchanged():
    data = offline.logged_data(**arrays(), bags="fixed:10")
    model = offline.fit("rrd", data, steps=3, seed=0, config=CONFIG)
    free, exact = model.predict(), model.predict(exact=True)
    assert np.abs(free.bag_sum_hat - data.bag_reward).max() > 1e-2
    np.testing.assert_allclose(exact.bag_sum_hat, data.bag_reward, atol=1e-5)
    # without overlaps each bag is shifted: within a bag r̂'s differences are kept
    bag = slice(data.bag_start[0], data.bag_end[0] + 1)
    np.testing.assert_allclose(np.diff(exact.reward_hat[bag]), np.diff(free.reward_hat[bag]),
                               atol=1e-5)


def test_same_seed_same_fit_and_prediction_on_other_data():
    data = offline.logged_data(**arrays(), bags="fixed:10")
    held_out = offline.logged_data(**arrays(seed=5), bags="fixed:10")
    first = offline.fit("rbt", data, steps=3, seed=1, config=CONFIG)
    second = offline.fit("rbt", data, steps=3, seed=1, config=CONFIG)
    np.testing.assert_array_equal(first.predict(held_out).reward_hat,
                                  second.predict(held_out).reward_hat)
    assert not np.array_equal(first.predict(held_out).reward_hat, first.predict().reward_hat)


def test_rbt_packs_by_itself_when_episodes_are_short_against_the_window():
    """Whole-episode bags of 3-6 steps in 16-step windows are about a quarter real: the default
    packs them into one row a step; fixed:10 bags in 25-45-step episodes do not pay."""
    short = offline.logged_data(**arrays(lengths=(3, 5, 4, 6) * 5), bags="traj")
    model = offline.fit("rbt", short, steps=2, seed=0, config=CONFIG)
    assert model.buffer.window_fill(model.method.window) < 0.5
    assert model.method._pack_rows(model.buffer) == 1
    off = dataclasses.replace(CONFIG, rbt=dataclasses.replace(CONFIG.rbt, pack=False))
    assert offline.fit("rbt", short, steps=0, config=off).method._pack_rows(model.buffer) is None
    long = offline.fit("rbt", offline.logged_data(**arrays(), bags="fixed:10"), steps=0,
                       config=CONFIG)
    assert long.method._pack_rows(long.buffer) is None


def test_packed_tiles_predict_what_windows_alone_predict():
    from rlbr.methods.rbt import tiles

    short = offline.logged_data(**arrays(lengths=(3, 5, 4, 6) * 5), bags="traj")
    model = offline.fit("rbt", short, steps=2, seed=0, config=CONFIG)
    method, buffer = model.method, model.buffer
    packed, alone = (tiles(buffer, 0, short.num_steps, method.window, p)[0] for p in (None, False))
    assert len(packed.index) < len(alone.index)
    by_default = model.predict().reward_hat
    method.rbt = dataclasses.replace(method.rbt, pack=False)
    np.testing.assert_allclose(by_default, model.predict().reward_hat, atol=1e-5)


def malformed(a: dict) -> dict[str, tuple[dict, str]]:
    """Broken variants of the arrays `a`, with the words each error must contain."""
    n = len(a["obs"])
    nan = a["obs"].copy()
    nan[7, 1] = np.nan
    explicit = with_explicit_bags(a)
    drop = lambda *keys: {k: v for k, v in a.items() if k not in keys}
    first_end = LENGTHS[0] - 1
    return {
        "length mismatch": ({**a, "actions": a["actions"][:-1]}, "length mismatch"),
        "bag across an episode end": (
            {**explicit, "bag_start": np.array([first_end - 2]),
             "bag_end": np.array([first_end + 2]), "bag_reward": np.array([1.0])},
            "crosses an episode end"),
        "NaN": ({**a, "obs": nan}, "NaN"),
        "empty": ({k: v[:0] for k, v in a.items()}, "no steps"),
        "no bags": ({**drop("rewards"), "bag_start": np.zeros(0, int),
                     "bag_end": np.zeros(0, int), "bag_reward": np.zeros(0)}, "no bags"),
        "index past the end": ({**explicit, "bag_end": np.full(len(explicit["bag_end"]), n)},
                               "is not a range of step indices"),
        "start after end": ({**explicit, "bag_start": explicit["bag_end"] + 1,
                             "bag_end": explicit["bag_start"]}, "start <= end"),
        "nested bags": ({**drop("rewards"), "bag_start": np.array([0, 2]),
                         "bag_end": np.array([10, 5]), "bag_reward": np.array([1.0, 2.0])},
                        "lies inside"),
        "missing next_obs": (drop("next_obs"), "lacks next_obs"),
        "missing bags and rewards": (drop("rewards"), "needs either rewards"),
        "missing bag_end": ({**drop("rewards"), "bag_start": np.array([0]),
                             "bag_reward": np.array([1.0])}, "missing bag_end"),
    }


@pytest.mark.parametrize("case", list(malformed(arrays())))
def test_malformed_data_is_one_line_and_writes_nothing(case, tmp_path, capsys):
    broken, words = malformed(arrays())[case]
    np.savez(tmp_path / "log.npz", **broken)
    bags = ["--bags", "fixed:10"] if "bag_start" not in broken else []
    out = tmp_path / "out.npz"
    rc, _, err = redistribute([str(tmp_path / "log.npz"), *bags, "--method", "uniform",
                               "--out", str(out)], capsys)
    assert rc == 2
    assert err.startswith("rlbr: error: ") and err.count("\n") == 1 and words in err, err
    assert not out.exists() and list(tmp_path.iterdir()) == [tmp_path / "log.npz"]


def test_refused_methods_and_outputs(tmp_path, capsys, minari_log):
    np.savez(tmp_path / "log.npz", **arrays())
    log = [str(tmp_path / "log.npz"), "--bags", "fixed:10"]
    for args, words in (
            (["--method", "hc", "--out", str(tmp_path / "o.npz")], "needs an agent or an environment"),
            (["--method", "uniform", "--out", str(tmp_path / "o.txt")], "ending in .npz"),
            (["--method", "uniform", "--out", "minari:rlbr-test/log-v0"], "already exists"),
            (["--method", "rrd", "--set", "rbt.lr=1e-3", "--out", str(tmp_path / "o.npz")],
             "--set rbt.lr=1e-3 is a setting of rbt, rbt-nobidir")):
        rc, _, err = redistribute([*log, *args], capsys)
        assert rc == 2 and words in err and err.count("\n") == 1, err
    rc, _, err = redistribute(["minari:rlbr-test/absent-v0", "--bags", "fixed:10", "--method",
                               "uniform", "--out", str(tmp_path / "o.npz")], capsys)
    assert rc == 2 and "no local Minari dataset 'rlbr-test/absent-v0'" in err, err
    assert "download=True" not in err and "rlbr reads local datasets only" in err
    assert not (tmp_path / "o.npz").exists()
    # An existing OUT is kept, unless --overwrite says to replace it.
    (tmp_path / "o.npz").write_bytes(b"an earlier result")
    rc, _, err = redistribute([*log, "--method", "uniform", "--out", str(tmp_path / "o.npz")],
                              capsys)
    assert rc == 2 and "exists; pass --overwrite to replace it" in err and err.count("\n") == 1
    assert (tmp_path / "o.npz").read_bytes() == b"an earlier result"
    rc, _, _ = redistribute([*log, "--method", "uniform", "--out", str(tmp_path / "o.npz"),
                             "--overwrite"], capsys)
    assert rc == 0 and "reward_hat" in np.load(tmp_path / "o.npz")
    with pytest.raises(RlbrError, match="leave out --bags"):
        offline.logged_data(**with_explicit_bags(arrays()), bags="fixed:10")


def test_a_log_that_stops_mid_episode_ends_its_last_episode_there():
    a = arrays()
    a["terminated"][-1] = a["truncated"][-1] = False
    data = offline.logged_data(**a, bags="fixed:10")
    assert [len(e) for e in data.episodes()] == list(LENGTHS)
    assert data.bag_end[-1] == sum(LENGTHS) - 1
    assert (data.episode[data.bag_start] == data.episode[data.bag_end]).all()
