"""Replay buffer: bag table, bag-aligned windows, eviction, device mirror, save/restore."""

import json
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlbr.bags import BagCutter, parse_bags
from rlbr.buffer import IMMUTABLE, DeviceMirror, ReplayBuffer
from rlbr.errors import RlbrError

OBS, ACT = 3, 2
SPECS = ["dense", "fixed:4", "range:2-7", "arbitrary:3-8:-2..3", "arbitrary:4-6:-3..-1", "traj"]
COLUMNS = IMMUTABLE + ("reward", "bag_count")


def fill(buf, lengths, spec, seed=0, first_episode=0, settle_last=True):
    """Add episodes as the training loop does: bags as they close, settled as the cutter says.
    Observations encode the absolute index so gathers can be checked."""
    rng = np.random.default_rng(seed)
    spec = parse_bags(spec)
    for k, length in enumerate(lengths):
        episode = first_episode + k
        cutter, start = BagCutter(spec, seed, episode), buf.total
        for t in range(length):
            last = t == length - 1 and (settle_last or k < len(lengths) - 1)
            i = buf.total
            r = float(rng.normal())
            buf.add(np.full(OBS, i, np.float32), np.full(ACT, -i, np.float32),
                    np.full(OBS, i + 0.5, np.float32), r, last and episode % 2 == 0,
                    last and episode % 2 == 1, episode, t)
            for bag in cutter.step(r, last):
                buf.add_bag(start + bag.start, start + bag.end, bag.reward)
            buf.mark_settled(start + cutter.settled)
    return buf


def check_invariants(buf):
    """Every live bag lies in live transitions, in order, and bag_count counts them."""
    table = buf.bags()
    assert len(table.id) == buf.num_bags
    assert np.all(table.start >= buf.oldest) and np.all(table.end < buf.total)
    assert np.all(np.diff(table.start) > 0) and np.all(np.diff(table.end) >= 0)
    assert np.all(buf.episode[buf.rows(table.start)] == buf.episode[buf.rows(table.end)])
    count = np.zeros(buf.total + 1, int)
    np.add.at(count, table.start, 1)
    np.add.at(count, table.end + 1, -1)
    live = np.arange(buf.oldest, buf.total)
    np.testing.assert_array_equal(buf.bag_count[buf.rows(live)], np.cumsum(count)[live])
    assert buf.oldest <= buf.settled <= buf.total


def check_windows(buf, w, length, tiled=False):
    """Each window holds settled live steps of one episode from index[:, 0] on (all it can
    unless tiled), with exactly the bags lying wholly inside as targets."""
    table = buf.bags()
    for b in range(len(w.index)):
        s = w.index[b, 0]
        idx = s + np.arange(length)
        same = buf.episode[buf.rows(np.minimum(idx, buf.total - 1))] == buf.episode[buf.rows(s)]
        real = np.logical_and.accumulate((idx < buf.settled) & same)
        n = w.mask[b].sum() if tiled else real.sum()
        assert 1 <= n <= real.sum()
        np.testing.assert_array_equal(w.mask[b], np.arange(length) < n)
        np.testing.assert_array_equal(w.index[b], s + np.minimum(np.arange(length), n - 1))
        row = buf.rows(w.index[b])
        np.testing.assert_array_equal(w.obs[b, :, 0], w.index[b].astype(np.float32))
        np.testing.assert_array_equal(w.action[b], buf.action[row])
        np.testing.assert_array_equal(w.next_obs[b], buf.next_obs[row])
        np.testing.assert_array_equal(w.terminated[b], buf.terminated[row])
        np.testing.assert_array_equal(w.timestep[b], buf.step[row])
        inside = (table.start >= s) & (table.end < s + n)
        k = inside.sum()
        assert w.bag_mask[b].sum() == k and w.bag_mask[b, :k].all()
        np.testing.assert_array_equal(w.bag_lo[b, :k], table.start[inside] - s)
        np.testing.assert_array_equal(w.bag_hi[b, :k], table.end[inside] - s)
        np.testing.assert_array_equal(w.bag_reward[b, :k], table.reward[inside])
        assert not w.bag_reward[b, k:].any() and not w.bag_lo[b, k:].any()


layouts = st.fixed_dictionaries({
    "lengths": st.lists(st.integers(1, 40), min_size=1, max_size=12),
    "spec": st.sampled_from(SPECS),
    "capacity": st.integers(80, 200),
    "seed": st.integers(0, 2**16),
    "settle_last": st.booleans(),
})


@settings(max_examples=40, deadline=None)
@given(layout=layouts, extra=st.integers(0, 10))
def test_sample_windows_match_brute_force(layout, extra):
    buf = fill(ReplayBuffer(layout["capacity"], OBS, ACT), layout["lengths"], layout["spec"],
               layout["seed"], settle_last=layout["settle_last"])
    check_invariants(buf)
    table = buf.bags()
    settled_bags = table.end < buf.settled
    if not settled_bags.any():
        with pytest.raises(ValueError, match="no settled bags"):
            buf.sample_windows(np.random.default_rng(0), 8, 10)
        return
    length = int((table.end - table.start + 1)[settled_bags].max()) + extra
    w = buf.sample_windows(np.random.default_rng(layout["seed"]), 16, length)
    assert w.index.shape == (16, length) and w.bag_mask.shape == (16, length)
    # every window starts at a settled live bag and has it as its first target
    assert np.isin(w.index[:, 0], table.start[settled_bags]).all()
    assert w.bag_mask[:, 0].all() and not w.bag_lo[:, 0].any()
    check_windows(buf, w, length)


@settings(max_examples=40, deadline=None)
@given(layout=layouts, length=st.integers(1, 12), cut=st.lists(st.integers(0, 400), min_size=2,
                                                                max_size=2))
def test_tile_windows_cover_each_step_once(layout, length, cut):
    buf = fill(ReplayBuffer(layout["capacity"], OBS, ACT), layout["lengths"], layout["spec"],
               layout["seed"], settle_last=layout["settle_last"])
    full, full_out = buf.tile_windows(0, buf.total, length)
    check_windows(buf, full, length, tiled=True)
    out = full.index[full_out]
    np.testing.assert_array_equal(np.sort(out), np.arange(buf.oldest, buf.settled))
    np.testing.assert_array_equal(full.mask, full_out)
    # windows start at bag boundaries where the bags allow: contiguous bags that fit are never cut
    table = buf.bags()
    settled = table.end < buf.settled
    if parse_bags(layout["spec"]).tiles and (table.end - table.start < length).all():
        window_of = np.full(buf.total, -1)
        window_of[out] = np.repeat(np.arange(len(full.index)), full.mask.sum(1))
        assert (window_of[table.start[settled]] == window_of[table.end[settled]]).all()
    # a sub-range gets the same windows, restricted to those it touches
    lo, hi = sorted(cut)
    part, part_out = buf.tile_windows(lo, hi, length)
    expected = np.arange(max(lo, buf.oldest), min(hi, buf.settled))
    np.testing.assert_array_equal(np.sort(part.index[part_out]), expected)
    same = np.isin(full.index[:, 0], part.index[:, 0])
    np.testing.assert_array_equal(full.index[same], part.index)
    np.testing.assert_array_equal(full.bag_mask[same], part.bag_mask)


def test_tile_windows_split_bags_longer_than_length():
    buf = fill(ReplayBuffer(100, OBS, ACT), [25], "traj")
    w, out = buf.tile_windows(0, 25, 10)
    np.testing.assert_array_equal(w.mask.sum(1), [10, 10, 5])
    assert out.sum() == 25 and not w.bag_mask.any()
    # overlapping bags chained longer than the window: cut at a bag start
    chained = ReplayBuffer(100, OBS, ACT)
    for i in range(20):
        chained.add(np.zeros(OBS), np.zeros(ACT), np.zeros(OBS), 0.0, False, False, 0, i)
    for start, end in [(0, 4), (3, 8), (7, 12), (14, 19)]:
        chained.add_bag(start, end, 1.0)
    chained.mark_settled(20)
    w, _ = chained.tile_windows(0, 20, 10)
    np.testing.assert_array_equal(w.index[:, 0], [0, 7, 14])  # cut at bag start 7, clean at 14
    np.testing.assert_array_equal(w.bag_mask.sum(1), [1, 1, 1])


def test_overlapping_bags_and_gap_steps():
    buf = ReplayBuffer(50, OBS, ACT)
    for t in range(20):
        buf.add(np.full(OBS, t), np.zeros(ACT), np.zeros(OBS), 1.0, t == 19, False, 0, t)
    for start, end, reward in [(0, 4, 5.0), (3, 8, 6.0), (11, 15, 5.0), (16, 19, 4.0)]:
        buf.add_bag(start, end, reward)
    np.testing.assert_array_equal(buf.bag_count[:20],
                                  [1, 1, 1, 2, 2, 1, 1, 1, 1, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1])
    buf.mark_settled(20)
    w, out = buf.tile_windows(0, 20, 20)
    assert w.index.shape[0] == 1 and out.sum() == 20
    np.testing.assert_array_equal(w.bag_lo[0, :4], [0, 3, 11, 16])
    np.testing.assert_array_equal(w.bag_hi[0, :4], [4, 8, 15, 19])
    np.testing.assert_array_equal(w.bag_reward[0, :4], [5, 6, 5, 4])
    # a window from a bag in the overlap region never takes the bag it cuts into
    w = buf.sample_windows(np.random.default_rng(0), 64, 8)
    check_windows(buf, w, 8)
    assert not (w.bag_mask & (w.bag_hi >= w.mask.sum(1, keepdims=True))).any()


def packed_pieces(w):
    """(row, positions) of each window packed in `w`, in placement order."""
    pieces = []
    for b in range(len(w.index)):
        for offset in np.unique(w.segment[b][w.mask[b]]):
            pieces.append((b, np.flatnonzero(w.mask[b] & (w.segment[b] == offset))))
    return pieces


@pytest.mark.parametrize("spec", ["traj", "fixed:4", "arbitrary:3-8:-2..3"])
def test_packed_windows_are_sampled_windows_laid_end_to_end(spec):
    """Each segment of a packed row is the window sample_windows draws next (same draws, same
    order), with its own bags as targets at shifted positions; rows fill next-fit, so the window
    after each row's last one did not fit."""
    buf = fill(ReplayBuffer(3000, OBS, ACT), np.random.default_rng(0).integers(3, 30, 60), spec)
    length, rows = 64, 6
    w = buf.pack_windows(np.random.default_rng(5), rows, length)
    rng = np.random.default_rng(5)
    alone = [buf.sample_windows(rng, rows, length) for _ in range(20)]
    index = np.concatenate([a.index for a in alone])
    mask, bag_mask = (np.concatenate([getattr(a, f) for a in alone]) for f in ("mask", "bag_mask"))
    fields = ("obs", "action", "next_obs", "terminated", "timestep")
    pieces = packed_pieces(w)
    assert len(pieces) > 2 * rows, "short windows should share rows"
    rows_bags = np.zeros(rows, int)
    for k, (b, pos) in enumerate(pieces):
        n = mask[k].sum()
        np.testing.assert_array_equal(pos, pos[0] + np.arange(n))  # contiguous, whole window
        np.testing.assert_array_equal(w.index[b, pos], index[k, :n])
        a, j = alone[k // rows], k % rows
        for f in fields:
            np.testing.assert_array_equal(getattr(w, f)[b, pos], getattr(a, f)[j, :n])
        real = w.bag_mask[b] & (w.bag_lo[b] >= pos[0]) & (w.bag_hi[b] <= pos[-1])
        np.testing.assert_array_equal(w.bag_lo[b, real] - pos[0], a.bag_lo[j, a.bag_mask[j]])
        np.testing.assert_array_equal(w.bag_hi[b, real] - pos[0], a.bag_hi[j, a.bag_mask[j]])
        np.testing.assert_array_equal(w.bag_reward[b, real], a.bag_reward[j, a.bag_mask[j]])
        rows_bags[b] += bag_mask[k].sum()
    np.testing.assert_array_equal(w.bag_mask.sum(1), rows_bags)  # no other targets
    fills = np.array([max(pos[-1] + 1 for b2, pos in pieces if b2 == b) for b in range(rows)])
    np.testing.assert_array_equal(w.mask, np.arange(length) < fills[:, None])  # a prefix
    firsts = [k for k in range(1, len(pieces)) if pieces[k][0] != pieces[k - 1][0]]
    for k in firsts + [len(pieces)]:  # the window after a row's last one did not fit it
        assert fills[pieces[k - 1][0]] + mask[k].sum() > length


def test_add_bag_refuses_bad_bags():
    buf = fill(ReplayBuffer(100, OBS, ACT), [5, 5], "traj")
    with pytest.raises(ValueError, match="crosses"):
        buf.add_bag(3, 6, 1.0)
    with pytest.raises(ValueError, match="not within live"):
        buf.add_bag(8, 10, 1.0)
    with pytest.raises(ValueError, match="out of order"):
        buf.add_bag(2, 4, 1.0)
    buf = fill(ReplayBuffer(100, OBS, ACT), [30], "traj")
    with pytest.raises(ValueError, match="longest bag"):
        buf.sample_windows(np.random.default_rng(0), 4, 20)


def test_eviction_keeps_bag_table_consistent():
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(97, OBS, ACT)
    seen = {}  # every bag id ever observed -> its start
    for k in range(40):  # ~14 wraps of the ring
        fill(buf, [int(rng.integers(5, 60))], "arbitrary:3-9:-2..3", seed=k, first_episode=k)
        check_invariants(buf)
        assert buf.size == min(buf.total, 97) and buf.oldest == buf.total - buf.size
        table = buf.bags()
        seen.update(zip(table.id.tolist(), table.start.tolist()))
        assert table.id[0] == buf.oldest_bag
        # a bag is live exactly while its first step is
        assert all((i >= buf.oldest_bag) == (start >= buf.oldest) for i, start in seen.items())
    with pytest.raises(ValueError):
        buf.bags(buf.oldest_bag - 1)
    # a bag table smaller than needed drops its oldest bags, uncounting their steps
    small = fill(ReplayBuffer(97, OBS, ACT, bag_capacity=5), [40, 30], "fixed:3")
    check_invariants(small)
    assert small.num_bags == 5 and small.bags_total == 24


def test_sample_transitions_only_from_settled():
    buf = fill(ReplayBuffer(60, OBS, ACT), [30, 30, 25], "fixed:10", settle_last=False)
    assert buf.oldest == 25 and buf.settled == 80
    batch = buf.sample_transitions(np.random.default_rng(0), 5000)
    assert batch["index"].min() == buf.oldest and batch["index"].max() == buf.settled - 1
    np.testing.assert_array_equal(batch["obs"][:, 0], batch["index"])
    np.testing.assert_array_equal(batch["discount"], 1.0 - batch["terminated"])


def test_write_rewards_and_bag_steps():
    buf = fill(ReplayBuffer(64, OBS, ACT), [30, 30, 30], "range:2-9")
    ids = buf.bags().id
    steps, segment = buf.bag_steps(ids)
    table = buf.bags()
    expected = np.concatenate([np.arange(s, e + 1) for s, e in zip(table.start, table.end)])
    np.testing.assert_array_equal(steps, expected)
    length = table.end - table.start + 1
    np.testing.assert_array_equal(segment, np.repeat(np.arange(len(ids)), length))
    buf.write_rewards(steps, (table.reward / length)[segment])  # the uniform redistribution
    sums = np.bincount(segment, weights=buf.reward[buf.rows(steps)])
    np.testing.assert_allclose(sums, table.reward, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError):
        buf.write_rewards(np.array([buf.oldest - 1]), np.zeros(1))


def test_device_mirror_follows_buffer():
    buf = ReplayBuffer(64, OBS, ACT)
    fill(buf, [20], "fixed:5")
    mirror = DeviceMirror(buf)
    rng = np.random.default_rng(0)
    for k in range(1, 8):  # wraps the ring several times
        fill(buf, [int(rng.integers(5, 40))], "fixed:5", seed=k, first_episode=k)
        lo = int(rng.integers(buf.oldest, buf.total))
        buf.write_rewards(np.arange(lo, buf.total), rng.normal(size=buf.total - lo))
        mirror.sync(buf)
        for name in ("obs", "action", "next_obs", "reward"):
            np.testing.assert_array_equal(np.asarray(getattr(mirror, name)), getattr(buf, name))
        np.testing.assert_array_equal(np.asarray(mirror.discount), 1.0 - buf.terminated)
        assert (mirror.oldest, mirror.settled, mirror.capacity) == (buf.oldest, buf.settled, 64)
    buf.write_rewards(np.array([buf.oldest]), np.array([7.0]))  # a rewrite without new rows
    mirror.sync(buf)
    np.testing.assert_array_equal(np.asarray(mirror.reward), buf.reward)


def assert_same(a, b):
    for name in COLUMNS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(a, name).dtype == getattr(b, name).dtype
    for x, y in zip(a.bags(), b.bags()):
        np.testing.assert_array_equal(x, y)
    counters = ("total", "oldest", "settled", "bags_total", "oldest_bag", "uuid")
    assert [getattr(a, c) for c in counters] == [getattr(b, c) for c in counters]


def block_files(directory):
    return {p.name: (p.stat().st_mtime_ns, p.stat().st_ino) for p in directory.glob("block-*")}


def test_save_load_round_trip_and_incremental(tmp_path):
    spec = "arbitrary:3-9:-2..3"
    buf = fill(ReplayBuffer(100, OBS, ACT), [30, 40, 50], spec, settle_last=False)
    buf.write_rewards(np.arange(buf.oldest, buf.total), np.random.default_rng(0).normal(size=100))
    buf.save(tmp_path, block_size=16)  # total 120, oldest 20: blocks 1..7, block 7 partial
    assert_same(buf, ReplayBuffer.load(tmp_path))
    first = block_files(tmp_path)
    assert sorted(first) == [f"block-{b:07d}-000000.npz" for b in range(1, 8)]
    fill(buf, [25], spec, first_episode=3)  # total 145, oldest 45: block 1 evicted
    buf.save(tmp_path, block_size=16)
    loaded = ReplayBuffer.load(tmp_path)
    assert_same(buf, loaded)
    second = block_files(tmp_path)
    kept = [f"block-{b:07d}-000000.npz" for b in range(2, 7)]
    assert {name: second[name] for name in kept} == {name: first[name] for name in kept}
    # the previous save's files stay (loadable by number) until the next save
    assert sorted(set(second) - set(kept)) == [
        "block-0000001-000000.npz", "block-0000007-000000.npz",
        *[f"block-{b:07d}-000001.npz" for b in (7, 8, 9)]]
    assert sorted(p.name for p in tmp_path.glob("mutable-*")) == ["mutable-000000.npz",
                                                                   "mutable-000001.npz"]
    previous = ReplayBuffer.load(tmp_path, save=0)
    assert (previous.total, previous.oldest) == (120, 20)
    # the loaded buffer continues the lineage: its saves stay incremental
    fill(loaded, [10], "fixed:3", first_episode=4)  # total 155, oldest 55: block 2 evicted
    loaded.save(tmp_path, block_size=16)
    assert_same(loaded, ReplayBuffer.load(tmp_path))
    third = block_files(tmp_path)
    assert all(third[name] == second[name] for name in set(third) & set(second))
    assert set(second) - set(third) == {"block-0000001-000000.npz", "block-0000007-000000.npz"}
    assert set(third) - set(second) == {"block-0000009-000002.npz"}
    with pytest.raises(RlbrError, match="no intact save 0"):
        ReplayBuffer.load(tmp_path, save=0)


def test_crash_before_manifest_leaves_previous_save(tmp_path, monkeypatch):
    from rlbr.buffer import persist

    buf = fill(ReplayBuffer(100, OBS, ACT), [30, 30], "fixed:7")
    buf.save(tmp_path, block_size=8)
    saved = ReplayBuffer.load(tmp_path)
    fill(buf, [30, 30], "fixed:7", first_episode=2)

    def crash(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(persist, "_write_manifest", crash)
    with pytest.raises(KeyboardInterrupt):
        buf.save(tmp_path, block_size=8)
    assert_same(saved, ReplayBuffer.load(tmp_path))
    monkeypatch.undo()
    buf.save(tmp_path, block_size=8)  # the next save replaces the crashed one's files
    assert_same(buf, ReplayBuffer.load(tmp_path))
    listed = {*json.loads((tmp_path / "manifest.json").read_text())["files"],
              *json.loads((tmp_path / "manifest.previous.json").read_text())["files"]}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [*listed, "manifest.json", "manifest.previous.json"])


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete", "manifest", "manifest-edit",
                                    "nothing"])
def test_load_refuses_damaged_saves(tmp_path, damage):
    buf = fill(ReplayBuffer(100, OBS, ACT), [30, 30], "fixed:7")
    if damage != "nothing":
        buf.save(tmp_path, block_size=8)
    block = sorted(tmp_path.glob("block-*"))[0] if damage != "nothing" else None
    if damage == "flip":
        data = bytearray(block.read_bytes())
        data[len(data) // 2] ^= 1
        block.write_bytes(bytes(data))
    elif damage == "truncate":
        block.write_bytes(block.read_bytes()[:-10])
    elif damage == "delete":
        os.remove(tmp_path / "mutable-000000.npz")
    elif damage == "manifest":
        (tmp_path / "manifest.json").write_text("{not json")
    elif damage == "manifest-edit":
        text = (tmp_path / "manifest.json").read_text().replace('"settled": 60', '"settled": 59')
        (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(RlbrError):
        ReplayBuffer.load(tmp_path)
