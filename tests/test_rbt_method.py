"""The RBT Method in the loop's hands: learning a known reward, whole-bag sums of r̂,
relabelling, the training schedule and refresh, checkpoint round-trips, the ablations and the
window length of each protocol (the model itself: test_rbt.py, whose tiny model these share)."""

import copy
import dataclasses

import jax
import numpy as np
import pytest
from flax import serialization

from rlbr.buffer import ReplayBuffer
from rlbr.errors import RlbrError
from rlbr.methods import rbt
from rlbr.methods.rbt import RBT, RBTConfig, RBTNoBidir, RBTNone, RBTNoState
from rlbr.methods.rbt import windows as rbt_windows

from test_rbt import ACT, OBS, TINY, W, eval_loss, fill, leaves_equal, make, r_hat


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
