"""RBT: whole-bag loss, inert padding, bidirectional context, learning a known reward, relabelling,
the training schedule, checkpoint round-trips and the three ablations.

Every test uses one tiny model (TINY) and windows of 20 steps, so they share compilations."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from rlbr.bags import BagCutter, parse_bags
from rlbr.buffer import ReplayBuffer
from rlbr.errors import RlbrError
from rlbr.methods import RunFacts, rbt
from rlbr.methods.rbt import RBT, RBTConfig, RBTNoBidir, RBTNone, RBTNoState
from rlbr.methods.rbt import windows as rbt_windows

OBS, ACT, W = 4, 2, 20
TINY = RBTConfig(layers=1, width=32, heads=2, mlp_ratio=2, dropout=0.0, lr=1e-2, warmup_steps=50,
                 batch_size=16, min_window=W, pretrain_steps=200, train_steps=200, train_every=100,
                 refresh_steps=2000, relabel_batch=8)


def true_reward(obs, action):
    """A known step reward, non-linear in the state and depending on the action."""
    return obs[0] - abs(obs[1]) + action[0]


def fill(buf, episodes, length, spec="fixed:5", seed=0):
    """Episodes of i.i.d. states and actions, stored as the training loop stores them (bags as
    they close, settled as the cutter says), so a bag's step rewards are independent."""
    rng = np.random.default_rng(seed)
    spec = parse_bags(spec)
    for k in range(episodes):
        episode = int(buf.episode[(buf.total - 1) % buf.capacity]) + 1 if buf.total else 0
        cutter, start = BagCutter(spec, seed, episode), buf.total
        for t in range(length):
            obs, action = rng.normal(size=OBS), rng.uniform(-1, 1, ACT)
            r, last = float(true_reward(obs, action)), t == length - 1
            buf.add(obs, action, rng.normal(size=OBS), r, False, last, episode, t)
            for bag in cutter.step(r, last):
                buf.add_bag(start + bag.start, start + bag.end, bag.reward)
            buf.mark_settled(start + cutter.settled)
    return buf


def make(cls=RBT, bags="fixed:5", seed=0, config=TINY):
    return cls(config, RunFacts(seed=seed, bags=parse_bags(bags)), OBS, ACT)


@jax.jit
def eval_loss(learner, batch):
    return rbt.loss_fn(learner.params, learner, batch, learner.key, deterministic=True)


def r_hat(learner, w):
    return np.asarray(rbt.predict(learner, rbt.as_batch(w)))


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


# --------------------------------------------------------------------- the loss


def test_bag_sums_match_direct_sums():
    rng = np.random.default_rng(0)
    reward, mask = rng.normal(size=(3, 9)), np.arange(9) < np.array([[9], [6], [2]])
    lo = np.array([[0, 2, 4], [1, 3, 0], [0, 1, 0]])
    hi = np.array([[3, 5, 8], [4, 5, 0], [0, 1, 0]])  # overlapping bags, a one-step bag
    sums = np.asarray(rbt.bag_sums(jnp.asarray(reward), mask, lo, hi))
    direct = [[(reward[b] * mask[b])[lo[b, k]:hi[b, k] + 1].sum() for k in range(3)] for b in range(3)]
    np.testing.assert_allclose(sums, direct, rtol=1e-5, atol=1e-6)


def test_loss_uses_whole_bags_and_never_step_rewards():
    """Overlapping bags and gaps: the loss equals a reference over the bags lying wholly inside
    each window (partial bags at the edges excluded), and rewriting every hidden step reward
    while keeping the bag rewards leaves it unchanged."""
    spec = "arbitrary:3-7:-2..2"
    buf = fill(ReplayBuffer(2000, OBS, ACT), 30, 23, spec)
    learner = make(bags=spec).learner
    w = buf.sample_windows(np.random.default_rng(1), 8, W)
    loss, aux = eval_loss(learner, rbt.as_batch(w))

    table, r = buf.bags(), r_hat(learner, w)
    errors, partial = [], 0
    for b in range(len(w.index)):
        first, n = w.index[b, 0], w.mask[b].sum()
        inside = (table.start >= first) & (table.end < first + n)
        partial += ((table.start < first + n) & (table.end >= first) & ~inside).sum()
        for s, e, reward in zip(table.start[inside], table.end[inside], table.reward[inside]):
            errors.append((r[b, s - first:e - first + 1].sum() - reward) ** 2)
    assert partial > 0, "the windows should cut some bags, or this test proves nothing"
    np.testing.assert_allclose(aux["rbt_bag_loss"], np.mean(errors), rtol=1e-5)

    buf.step_reward[:] = np.random.default_rng(2).normal(size=buf.capacity) * 100
    again = buf.sample_windows(np.random.default_rng(1), 8, W)
    assert eval_loss(learner, rbt.as_batch(again))[0] == loss


def test_length_weighted_loss_is_the_least_squares_weighting():
    """With `length_weighted` each bag's squared error counts (mean length) / |B|: a reference
    computed bag by bag matches, and bags of one length give the unweighted loss."""
    spec = "range:2-9"
    buf = fill(ReplayBuffer(2000, OBS, ACT), 30, 23, spec)
    config = dataclasses.replace(TINY, length_weighted=True)
    weighted, plain = make(bags=spec, config=config).learner, make(bags=spec).learner
    w = buf.sample_windows(np.random.default_rng(1), 8, W)
    r = r_hat(plain, w)
    errors, lengths = [], []
    for b in range(len(w.index)):
        for lo, hi, reward in zip(w.bag_lo[b][w.bag_mask[b]], w.bag_hi[b][w.bag_mask[b]],
                                  w.bag_reward[b][w.bag_mask[b]]):
            errors.append((r[b, lo:hi + 1].sum() - reward) ** 2)
            lengths.append(hi - lo + 1)
    errors, lengths = np.array(errors), np.array(lengths)
    assert len(set(lengths)) > 3, "bags of many lengths, or this test proves little"
    expected = np.mean(errors * lengths.mean() / lengths)
    np.testing.assert_allclose(eval_loss(weighted, rbt.as_batch(w))[1]["rbt_bag_loss"], expected,
                               rtol=1e-5)
    assert not np.isclose(expected, errors.mean(), rtol=1e-2)
    buf = fill(ReplayBuffer(2000, OBS, ACT), 30, 20, "fixed:5")
    w = buf.sample_windows(np.random.default_rng(1), 8, W)
    np.testing.assert_allclose(eval_loss(weighted, rbt.as_batch(w))[0],
                               eval_loss(plain, rbt.as_batch(w))[0], rtol=1e-6)


@pytest.mark.parametrize("cls,length_weighted,step_inputs",
                         [(RBT, False, True), *(pytest.param(*case, marks=pytest.mark.slow) for case
                          in ((RBT, False, False), (RBT, True, False), (RBTNoBidir, False, False),
                              (RBTNoBidir, False, True)))])
def test_least_squares_readout_is_the_bag_loss_minimum_over_the_readout(cls, length_weighted,
                                                                        step_inputs):
    """solve_readout leaves the bag loss, taken over the same bags, with no gradient along r̂'s
    last affine map and lower than before; the rest of the network is untouched, and gradient
    steps then train the rest but not the readout. (A tiny fixed ridge: LayerNorm outputs sum
    to a constant, so without one the normal matrix is singular and float32 r̂ of the huge
    solution missed the minimum.)"""
    spec = "range:2-9"
    buf = fill(ReplayBuffer(2000, OBS, ACT), 30, 23, spec)
    config = dataclasses.replace(TINY, length_weighted=length_weighted, step_inputs=step_inputs,
                                 least_squares_readout=True, readout_ridge=1e-6)
    learner = make(cls, bags=spec, config=config).learner
    windows, _ = buf.tile_windows(buf.oldest, buf.settled, W)
    solved = rbt.solve_readout(learner, windows, batch=8)
    batch = rbt.as_batch(windows)
    bag_loss = lambda params, l: rbt.loss_fn(params, l, batch, l.key, True)[1]["rbt_bag_loss"]
    loss_and_grad = jax.jit(jax.value_and_grad(bag_loss))
    (before, start), (after, end) = (loss_and_grad(l.params, l) for l in (learner, solved))
    assert after < 0.5 * before
    name, column = ("reward_qkv", -1) if cls.bidirectional else ("reward_out", 0)
    grad = end["params"][name]
    scale = float(jnp.abs(start["params"][name]["kernel"][:, column]).max())
    assert float(jnp.abs(grad["kernel"][:, column]).max()) < 1e-3 * scale
    assert abs(float(grad["bias"][column])) < 1e-3 * scale
    skip = step_inputs  # r̂ then has a skip from step t's own inputs, past either head
    if skip:
        assert float(jnp.abs(end["params"]["reward_skip"]["kernel"]).max()) < 1e-3 * scale
    changed = jax.tree.map(lambda a, b: bool(np.any(a != b)), learner.params, solved.params)
    assert sum(jax.tree.leaves(changed)) == 2 + skip  # the readout (kernel, bias, skip) only
    # Gradient steps train everything but the solved readout (with the option on).
    stepped, _ = rbt.update(solved, rbt.as_batch(buf.sample_windows(
        np.random.default_rng(2), 2 * TINY.batch_size, W), (2, TINY.batch_size)))
    layer, before = stepped.params["params"][name], solved.params["params"][name]
    np.testing.assert_array_equal(layer["kernel"][:, column], before["kernel"][:, column])
    np.testing.assert_array_equal(layer["bias"][column], before["bias"][column])
    if skip:
        np.testing.assert_array_equal(stepped.params["params"]["reward_skip"]["kernel"],
                                      solved.params["params"]["reward_skip"]["kernel"])
    assert not np.array_equal(layer["kernel"], before["kernel"]) or not cls.bidirectional
    moved = jax.tree.map(lambda a, b: bool(np.any(a != b)), solved.params, stepped.params)
    assert sum(jax.tree.leaves(moved)) > len(jax.tree.leaves(moved)) // 2


def test_validated_ridge_fits_exact_data_exactly_and_shrinks_noisy_underdetermined_data():
    """ridge_solve with ridge None: on noiseless, well-determined rows it picks the smallest ridge
    and returns the exact solution; on noisy rows barely more than the unknowns it picks a larger
    ridge, whose error on fresh rows is far lower than the tiny ridge's."""
    rng = np.random.default_rng(0)
    p, truth = 40, rng.normal(size=40)
    phi = rng.normal(size=(400, p))
    exact = rbt.ridge_solve(phi, phi @ truth, np.ones(400), None)
    np.testing.assert_allclose(exact, truth, atol=1e-4)
    phi = rng.normal(size=(44, p))
    noisy = phi @ truth + 3.0 * rng.normal(size=44)
    fresh = rng.normal(size=(1000, p))
    error = lambda x: np.mean(np.square(fresh @ (x - truth)))
    validated = error(rbt.ridge_solve(phi, noisy, np.ones(44), None))
    tiny = error(rbt.ridge_solve(phi, noisy, np.ones(44), 1e-6))
    assert validated < 0.5 * tiny, (validated, tiny)


def test_readout_is_solved_again_after_readout_interval_steps_or_readout_growth_new_data():
    """Fits of 10 steps with an interval of 40: the map is solved before step 0 and after step
    40; the fits between leave it as solved (frozen under gradient steps). Then new data: 40
    settled steps (7% of the 600 the last solve took) do not make the next fit (40-50) solve
    again, 80 (13% > readout_growth) make the fit 50-60 solve."""
    buf = fill(ReplayBuffer(2000, OBS, ACT), 30, 20)
    config = dataclasses.replace(TINY, least_squares_readout=True, readout_interval=40,
                                 train_steps=10)
    method, rng = make(config=config), np.random.default_rng(0)
    maps = [np.asarray(method.learner.params["params"]["reward_qkv"]["kernel"][:, -1])]
    for _ in range(4):
        method.fit(buf, rng, 10)
        maps.append(np.asarray(method.learner.params["params"]["reward_qkv"]["kernel"][:, -1]))
    for _ in range(2):  # steps 40-50 and 50-60
        fill(buf, 2, 20, seed=len(maps))
        method.fit(buf, rng, 10)
        maps.append(np.asarray(method.learner.params["params"]["reward_qkv"]["kernel"][:, -1]))
    same = [np.array_equal(a, b) for a, b in zip(maps, maps[1:])]
    assert same == [False, True, True, False, True, False]


def test_step_inputs_let_the_reward_read_the_next_state_and_the_terminated_flag():
    """With `step_inputs` r̂ moves with s_{t+1} and the terminated flag; without, with neither."""
    buf = fill(ReplayBuffer(2000, OBS, ACT), 30, 20)
    w = buf.sample_windows(np.random.default_rng(1), 8, W)
    for step_inputs in (False, True):
        learner = make(config=dataclasses.replace(TINY, step_inputs=step_inputs)).learner
        base = r_hat(learner, w)[w.mask]
        for changed in (dataclasses.replace(w, next_obs=w.next_obs + 1.0),
                        dataclasses.replace(w, terminated=~w.terminated)):
            assert np.allclose(r_hat(learner, changed)[w.mask], base) != step_inputs


def test_padding_is_inert():
    """Windows of 13-step episodes in 20-step windows: whatever the padded positions hold, the
    real positions' r̂ and the loss do not change."""
    buf = fill(ReplayBuffer(1000, OBS, ACT), 10, 13)
    w = buf.sample_windows(np.random.default_rng(0), 8, W)
    assert not w.mask.all()
    pad = ~w.mask
    rng = np.random.default_rng(1)
    noisy = dataclasses.replace(
        w, obs=np.where(pad[..., None], rng.normal(size=w.obs.shape) * 50, w.obs).astype(np.float32),
        action=np.where(pad[..., None], 9.0, w.action).astype(np.float32),
        next_obs=np.where(pad[..., None], -7.0, w.next_obs).astype(np.float32),
        timestep=np.where(pad, 999, w.timestep).astype(np.int32))
    for cls in (RBTNoBidir, RBT):  # the loss below is RBT's
        learner = make(cls).learner
        np.testing.assert_allclose(r_hat(learner, noisy)[w.mask], r_hat(learner, w)[w.mask],
                                   rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(eval_loss(learner, rbt.as_batch(noisy))[0],
                               eval_loss(learner, rbt.as_batch(w))[0], rtol=1e-5)


@pytest.mark.parametrize("cls", [RBT, pytest.param(RBTNoBidir, marks=pytest.mark.slow)])
def test_packed_windows_give_each_window_its_own_outputs_and_loss(cls):
    """Whole episodes of 3..12 steps packed into 40-step rows (pack_windows): each window's r̂ is
    the one it gets alone (no attention across windows, causal or bidirectional, with the
    timestep embedding on), and the loss is the mean over all their bags."""
    buf = fill(ReplayBuffer(2000, OBS, ACT), 0, 1)
    for k, length in enumerate(np.random.default_rng(0).integers(3, 13, 80)):
        fill(buf, 1, int(length), "traj", seed=k)
    learner = make(cls, bags="traj", config=dataclasses.replace(TINY, time_embedding=True)).learner
    rows, length = 4, 40
    packed = buf.pack_windows(np.random.default_rng(3), rows, length)
    alone = buf.sample_windows(np.random.default_rng(3), rows * length, length)
    r_packed, r_alone = r_hat(learner, packed), r_hat(learner, alone)
    errors, k = [], 0
    for b in range(rows):
        for offset in np.unique(packed.segment[b][packed.mask[b]]):
            n = alone.mask[k].sum()
            np.testing.assert_allclose(r_packed[b, offset:offset + n], r_alone[k, :n],
                                       rtol=1e-5, atol=1e-6)
            errors.append((r_alone[k, :n].sum() - alone.bag_reward[k, 0]) ** 2)
            k += 1
    assert k > 2 * rows, "short windows should share rows"
    _, aux = eval_loss(learner, rbt.as_batch(packed))
    np.testing.assert_allclose(aux["rbt_bag_loss"], np.mean(errors), rtol=1e-4)
    method = make(cls, bags="traj", config=dataclasses.replace(TINY, pack=True, train_steps=5))
    assert np.isfinite(method.fit(buf, np.random.default_rng(0), 5)["rbt_loss"])


@pytest.mark.parametrize("length_weighted", [pytest.param(False, marks=pytest.mark.slow), True])
def test_micro_batches_add_up_to_the_whole_batch_gradient(length_weighted):
    """Slicing a step's windows into micro-batches (the paper profile on a small host) gives the
    whole batch's loss and gradient, bags and real steps counted over the whole batch; windows
    of 13-step episodes make the slices' counts (and bag lengths: 5, 5, 3) differ."""
    buf = fill(ReplayBuffer(1000, OBS, ACT), 10, 13)
    batch = rbt.as_batch(buf.sample_windows(np.random.default_rng(0), 8, W))
    per_slice = [batch[k].reshape(4, -1).sum(1) for k in ("mask", "bag_mask")]
    assert all(len(set(n)) > 1 for n in per_slice), "slices with equal counts prove less"
    whole, sliced = (make(config=dataclasses.replace(TINY, micro_batches=n,
                                                     length_weighted=length_weighted)).learner
                     for n in (1, 4))
    g_whole, aux_whole = jax.jit(rbt.gradients)(whole, batch, whole.key)
    g_sliced, aux_sliced = jax.jit(rbt.gradients)(sliced, batch, whole.key)
    for k in ("rbt_loss", "rbt_bag_loss", "rbt_state_loss"):
        np.testing.assert_allclose(aux_sliced[k], aux_whole[k], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g_whole), jax.tree.leaves(g_sliced)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)
    noisy = make(config=dataclasses.replace(TINY, dropout=0.1, micro_batches=4)).learner
    assert np.isfinite(jax.jit(rbt.gradients)(noisy, batch, noisy.key)[1]["rbt_loss"])
    with pytest.raises(RlbrError, match="micro_batches"):
        make(config=dataclasses.replace(TINY, micro_batches=3))


def test_bidirectional_layer_sees_the_future():
    """Perturb the last real step: with the bidirectional layer every earlier r̂ moves; with the
    MLP head (rbt-nobidir) only causal context exists, so earlier r̂ stay exactly the same.
    (No self-bias: at its default the future's weight starts near e^-10, too small to see.)"""
    buf = fill(ReplayBuffer(1000, OBS, ACT), 4, 40)
    w = buf.sample_windows(np.random.default_rng(0), 8, W)
    assert w.mask.all()
    moved = dataclasses.replace(w, obs=w.obs.copy())
    moved.obs[:, -1] += 3.0
    for cls, sees_future in ((RBT, True), (RBTNoBidir, False)):
        learner = make(cls, config=dataclasses.replace(TINY, self_bias=0.0)).learner
        before, after = r_hat(learner, w), r_hat(learner, moved)
        assert (np.abs(after[:, :-1] - before[:, :-1]).min() > 1e-6) == sees_future
        assert (np.abs(after[:, :-1] - before[:, :-1]).max() == 0) != sees_future
        assert np.abs(after[:, -1] - before[:, -1]).min() > 1e-6


def test_without_the_time_embedding_r_hat_ignores_the_timesteps():
    """Shifting every timestep of a window moves r̂ with the embedding and leaves it exactly the
    same without it (so a bag's place in the episode cannot steer its split)."""
    buf = fill(ReplayBuffer(1000, OBS, ACT), 4, 40)
    w = buf.sample_windows(np.random.default_rng(0), 8, W)
    shifted = dataclasses.replace(w, timestep=w.timestep + 7)
    for cls in (RBT, RBTNoBidir):
        for timed in (True, False):
            learner = make(cls, config=dataclasses.replace(TINY, time_embedding=timed)).learner
            moved = np.abs(r_hat(learner, shifted) - r_hat(learner, w))
            assert (moved.min() > 1e-6) if timed else (moved.max() == 0)


# --------------------------------------------------------------------- learning


def train_three_rounds(config: RBTConfig = TINY):
    """RBT after three rounds (600 gradient steps) on 400 episodes of 20 steps with bags of 5."""
    buf = fill(ReplayBuffer(10_000, OBS, ACT), 400, 20)
    method = make(config=config)
    for k in range(3):
        metrics = method.update(buf, jax.random.PRNGKey(k), 1000 + k * TINY.train_every)
    return method, buf, metrics


@pytest.fixture(scope="module")
def trained():
    return train_three_rounds()


@pytest.fixture(scope="module")
def trained_by_gradient():
    """As `trained` with r̂'s readout trained by gradient steps, as in the paper profile."""
    return train_three_rounds(dataclasses.replace(TINY, least_squares_readout=False))


@pytest.fixture(scope="module")
def trained_without_step_inputs():
    """As `trained` with the reward head reading the transformer's outputs only, as in the paper
    profile."""
    return train_three_rounds(dataclasses.replace(TINY, step_inputs=False))


@pytest.mark.parametrize("model", ["trained", *(pytest.param(m, marks=pytest.mark.slow) for m
                                   in ("trained_by_gradient", "trained_without_step_inputs"))])
def test_redistributed_rewards_sum_to_bags_and_recover_the_step_reward(model, request):
    """On the training bags, per-bag sums of r̂ match the bag rewards; on held-out episodes,
    r̂ correlates with the hidden step reward far better than the uniform share does (measured:
    r 0.999, 0.995 and 0.999 against 0.449 for the default, the readout trained by gradient and
    no step inputs; held-out bag-sum error 0.094, 0.385 and 0.11 against a mean |R(B)| of 4.1;
    without step inputs, by gradient, 0.999 and 0.10, and with the timestep embedding on too,
    0.996 and 0.32)."""
    method, buf, metrics = request.getfixturevalue(model)
    assert method.learner.step == 600
    train = method.recovery(buf, buf.oldest, buf.settled)
    mean_bag = np.abs(buf.bags().reward).mean()
    assert train["recovery_bag_error"] < 0.2 * mean_bag, (train, mean_bag)

    held_out = fill(ReplayBuffer(1000, OBS, ACT), 40, 20, seed=1)
    test = method.recovery(held_out, 0, held_out.settled)
    print(f"held-out Pearson r: rbt {test['recovery_pearson']:.3f}, "
          f"uniform {test['recovery_pearson_uniform']:.3f}; bag-sum error "
          f"{test['recovery_bag_error']:.3f} vs mean |R(B)| {mean_bag:.3f}")
    assert test["recovery_pearson"] > 0.8
    assert test["recovery_pearson"] > test["recovery_pearson_uniform"] + 0.3
    assert 0.3 < test["recovery_pearson_uniform"] < 0.6  # about 1/sqrt(5): i.i.d. steps


def test_relabel_writes_every_step_once_with_one_pass_per_window(trained, monkeypatch):
    method, buf, _ = trained
    buf = copy.deepcopy(buf)
    fill(buf, 200, 20, seed=3)  # wraps the ring: oldest > 0
    assert buf.oldest > 0
    written, calls = [], []  # calls: the mask of each predict call
    write, predict = buf.write_rewards, rbt.predict
    monkeypatch.setattr(buf, "write_rewards", lambda idx, v: (written.append(idx), write(idx, v)))
    # patched where relabel's predict_windows looks it up
    monkeypatch.setattr(rbt_windows, "predict",
                        lambda *a: (calls.append(a[1]["mask"]), predict(*a))[1])
    n = rbt.relabel(method.learner, buf, buf.oldest, buf.settled, W, batch=8)
    windows, _ = buf.tile_windows(buf.oldest, buf.settled, W)
    idx = np.concatenate(written)
    assert n == len(idx) == buf.settled - buf.oldest
    np.testing.assert_array_equal(np.sort(idx), np.arange(buf.oldest, buf.settled))
    real = [int(m.any(axis=1).sum()) for m in calls]
    assert sum(real) == len(windows.index) and len(calls) == -(-len(windows.index) // 8)
    # full chunks of 8; the last padded only to the next power of two (bounded compilations)
    assert [m.shape for m in calls] == [(8, W)] * (len(calls) - 1) + [
        (1 << (real[-1] - 1).bit_length(), W)]


@pytest.mark.slow
def test_windows_per_pass_change_no_label_and_no_readout(trained):
    """relabel_batch sets only how many windows go through the model at once: the labels it
    writes and the readout it solves are the same at 1, 8 and 64 (the report merges runs that
    differ only in it)."""
    method, buf, _ = trained
    windows, _ = buf.tile_windows(buf.oldest, buf.settled, W)
    assert len(windows.index) > 64  # several full passes at 8, a part-empty one at 64
    labels, readouts = [], []
    for batch in (1, 8, 64):
        copied = copy.deepcopy(buf)
        rbt.relabel(method.learner, copied, copied.oldest, copied.settled, W, batch=batch)
        labels.append(copied.reward[copied.rows(np.arange(copied.oldest, copied.settled))])
        solved = rbt.solve_readout(method.learner, windows, batch)
        readouts.append(rbt.predict_windows(solved, windows, batch))
    for other in (1, 2):
        np.testing.assert_allclose(labels[other], labels[0], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(readouts[other], readouts[0], rtol=1e-4, atol=1e-4)


def test_label_is_uniform_until_trained_then_the_model():
    buf = fill(ReplayBuffer(1000, OBS, ACT), 8, 20)
    method = make()
    method.label(buf, buf.bags(), 0, buf.settled)
    table = buf.bags()
    idx, seg = buf.bag_steps(table.id)
    np.testing.assert_allclose(buf.reward[buf.rows(idx)],
                               (table.reward / (table.end - table.start + 1))[seg], rtol=1e-6)
    method.trained = True
    lo, first_bag = buf.settled, buf.bags_total
    fill(buf, 2, 20, seed=5)
    before = buf.reward.copy()
    method.label(buf, buf.bags(first_bag), lo, buf.settled)
    windows, output = buf.tile_windows(lo, buf.settled, method.window)
    np.testing.assert_allclose(buf.reward[buf.rows(windows.index[output])],
                               r_hat(method.learner, windows)[output], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(buf.reward[:lo], before[:lo])


def test_a_method_restored_before_its_first_fit_solves_its_readout_and_trains():
    """A run stopped (SIGTERM) before rbt's first fit resumes from a checkpoint whose learner
    never trained; its first fit solves the readout into the restored parameters."""
    blob = serialization.msgpack_serialize(jax.device_get(make().state_dict()))
    restored = make()
    restored.load_state_dict(serialization.msgpack_restore(blob))
    before = restored.learner.params
    restored.fit(fill(ReplayBuffer(1000, OBS, ACT), 40, 20), np.random.default_rng(0), 1)
    assert restored.learner.step == 1 and not leaves_equal(restored.learner.params, before)


def test_schedule_and_state_dict_round_trip(trained):
    """Rounds come every train_every env steps with train_steps gradient steps, and relabel the
    new steps plus a refresh slice; a restored method predicts and updates identically."""
    method, buf, _ = trained
    method, buf = copy.deepcopy(method), copy.deepcopy(buf)
    assert method.update(buf, jax.random.PRNGKey(1), 1250) is method.metrics  # too soon
    assert method.learner.step == 600
    lo, first_bag = buf.settled, buf.bags_total
    fill(buf, 5, 20, seed=7)
    method.label(buf, buf.bags(first_bag), lo, buf.settled)
    before, start = buf.reward.copy(), method.refresh_cursor
    metrics = method.update(buf, jax.random.PRNGKey(2), 1300)
    assert method.learner.step == 600 + TINY.train_steps
    assert np.isfinite(metrics["recovery_pearson"])  # held out: the 100 new steps
    changed = np.flatnonzero(buf.reward != before)
    n = TINY.refresh_steps
    assert start == 2 * n  # the slices of rounds 2, 3
    assert method.refresh_cursor == start + n
    new = set(range(lo, buf.settled))
    assert new <= set(changed) <= set(range(start, start + n)) | new

    blob = serialization.msgpack_serialize(jax.device_get(method.state_dict()))
    restored = make(seed=1)
    restored.load_state_dict(serialization.msgpack_restore(blob))
    assert leaves_equal(restored.learner, method.learner)
    w = buf.sample_windows(np.random.default_rng(0), 8, W)
    np.testing.assert_array_equal(r_hat(restored.learner, w), r_hat(method.learner, w))
    fill(buf, 5, 20, seed=8)
    twin = copy.deepcopy(buf)
    a = method.update(buf, jax.random.PRNGKey(3), 1400)
    b = restored.update(twin, jax.random.PRNGKey(3), 1400)
    assert a == b and leaves_equal(restored.learner, method.learner)
    np.testing.assert_array_equal(buf.reward, twin.reward)
    assert restored.refresh_cursor == method.refresh_cursor


def test_the_refresh_sweeps_the_whole_buffer_while_new_steps_settle(trained, monkeypatch):
    """With 100 new steps settling every round, the rolling refresh (2000 steps a round, from
    step 4000 of 8000) reaches the newest step and starts again at the oldest: within five
    rounds every step that was live at the start is relabelled by the refresh."""
    method, buf, _ = trained
    method, buf = copy.deepcopy(method), copy.deepcopy(buf)
    assert (method.refresh_cursor, buf.oldest, buf.settled) == (4000, 0, 8000)
    relabelled, relabel = [], method._relabel  # a round: label, the new steps again, refresh
    monkeypatch.setattr(method, "_relabel",
                        lambda buffer, lo, hi: (relabelled.append((lo, hi)), relabel(buffer, lo, hi)))
    for k in range(5):
        lo, first_bag = buf.settled, buf.bags_total
        fill(buf, 5, 20, seed=20 + k)
        method.label(buf, buf.bags(first_bag), lo, buf.settled)
        method.update(buf, jax.random.PRNGKey(k), 1300 + k * TINY.train_every)
    assert relabelled[2::3] == [(4000, 6000), (6000, 8000), (8000, 8300), (0, 2000), (2000, 4000)]
    assert method.refresh_cursor == 4000


@pytest.mark.slow  # tests/test_train.py trains every method end to end in the default suite
@pytest.mark.parametrize("cls", [RBTNone, RBTNoBidir, RBTNoState], ids=lambda c: c.name)
def test_ablations_train_end_to_end(cls):
    """Each ablation pre-trains (200 steps) and writes its r̂ on every settled step; rbt-none
    holds both switches, the other two cost a compilation each and are marked slow."""
    buf = fill(ReplayBuffer(4000, OBS, ACT), 100, 20)
    method = make(cls)
    metrics = method.update(buf, jax.random.PRNGKey(0), 1000)
    assert method.learner.step == TINY.pretrain_steps
    assert metrics["rbt_bag_loss"] < np.square(buf.bags().reward).mean()
    assert (metrics["rbt_state_loss"] == 0) == (not cls.state_head)
    params = method.learner.params["params"]
    assert ("state_head" in params) == cls.state_head
    assert ("reward_qkv" in params) == cls.bidirectional != ("reward_out" in params)
    windows, output = buf.tile_windows(buf.oldest, buf.settled, method.window)
    assert output.sum() == buf.settled - buf.oldest
    np.testing.assert_allclose(buf.reward[buf.rows(windows.index[output])],
                               r_hat(method.learner, windows)[output], rtol=1e-5, atol=1e-6)


def test_no_state_head_means_no_state_loss():
    """Without the state head the loss is the bag loss alone; with it, moving next_obs moves the
    state loss. With step inputs next_obs also reaches r̂, so only without them does the whole
    loss of rbt-nostate ignore next_obs."""
    buf = fill(ReplayBuffer(1000, OBS, ACT), 10, 20)
    w = buf.sample_windows(np.random.default_rng(0), 8, W)
    shifted = dataclasses.replace(w, next_obs=w.next_obs + 5)
    for step_inputs in (False, True):
        for cls in (RBTNoState, RBT):
            learner = make(cls, config=dataclasses.replace(TINY, step_inputs=step_inputs)).learner
            (loss, m), (moved_loss, moved) = (eval_loss(learner, rbt.as_batch(x))
                                              for x in (w, shifted))
            assert (m["rbt_state_loss"] != moved["rbt_state_loss"]) == cls.state_head
            if not cls.state_head:
                assert loss == m["rbt_bag_loss"] and moved_loss == moved["rbt_bag_loss"]
                assert (loss == moved_loss) == (not step_inputs)


# --------------------------------------------------------------------- windows


def test_window_length_follows_the_protocol():
    assert make(bags="fixed:5").window == W
    assert make(bags="fixed:100").window == 100
    assert make(bags="range:10-70").window == 70
    assert make(bags="arbitrary:5-30:-3..3").window == 30
    method, buf = make(bags="traj"), ReplayBuffer(3000, OBS, ACT)
    assert method.window == W
    with pytest.raises(RlbrError, match="no settled bag"):
        method.fit(buf, np.random.default_rng(0), 1)
    method.fit(fill(buf, 1, 45, "traj"), np.random.default_rng(0), 1)
    assert method.window == 60  # grown in multiples of min_window to the longest settled bag
    method.fit(fill(buf, 1, 30, "traj"), np.random.default_rng(0), 1)
    assert method.window == 60  # never shrinks
    with pytest.raises(RlbrError, match="max_episode_steps"):
        method.fit(fill(buf, 1, TINY.max_episode_steps + 1, "traj"), np.random.default_rng(0), 1)
