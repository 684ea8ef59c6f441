"""The RBT model: whole-bag loss, the least-squares readout, inert padding, packed windows,
micro-batches and bidirectional context (the Method in the loop's hands: test_rbt_method.py).

Every test, here and there, uses one tiny model (TINY) and windows of 20 steps, so they share
compilations."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlbr.bags import BagCutter, parse_bags
from rlbr.buffer import ReplayBuffer
from rlbr.errors import RlbrError
from rlbr.methods import RunFacts, rbt
from rlbr.methods.rbt import RBT, RBTConfig, RBTNoBidir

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
