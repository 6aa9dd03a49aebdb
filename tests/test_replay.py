"""Replay policies: capacities, eviction order, reservoir cap, balanced shares, data ratio,
state round trips and file errors."""

from __future__ import annotations

import json
import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest

from legion.errors import LegionError
from legion.replay import (
    FIFO,
    POLICIES,
    Balanced,
    Batch,
    PerfectMemory,
    ReplayConfig,
    Reservoir,
    balanced_quotas,
    bytes_per_transition,
    capped_quotas,
    load_buffer,
    make_buffer,
    task_cap,
)

OBS = 3


def rows(ids, obs_dim=OBS):
    """Transitions numbered by ``ids``: the number is in reward and every obs entry."""
    ids = np.asarray(ids, dtype=np.float32)
    obs = np.repeat(ids[:, None], obs_dim, axis=1)
    action = np.repeat(ids[:, None], 4, axis=1) / 10
    return obs, action, ids, obs + 0.5, (ids.astype(np.int64) % 7 == 0)


def fill(buffer, ids, task):
    """Add transitions one ``add`` at a time."""
    obs, action, reward, next_obs, terminal = rows(ids, buffer.obs_dim)
    tasks = np.broadcast_to(np.asarray(task), reward.shape)
    for i in range(reward.shape[0]):
        buffer.add(obs[i], action[i], reward[i], next_obs[i], terminal[i], int(tasks[i]))


def fill_batch(buffer, ids, task):
    buffer.add_batch(*rows(ids, buffer.obs_dim), task)


def stored(buffer):
    """``{transition number: task id}`` of everything stored (checks row consistency)."""
    state = buffer.state_dict()["arrays"]
    task = state["task"]
    keep = task >= 0
    reward = state["reward"][keep]
    assert np.array_equal(state["obs"][keep][:, 0], reward)
    assert np.array_equal(state["next_obs"][keep][:, 0], reward + 0.5)
    assert np.array_equal(state["terminal"][keep], reward.astype(np.int64) % 7 == 0)
    return dict(zip(reward.astype(np.int64).tolist(), task[keep].tolist()))


def batches_equal(a: Batch, b: Batch) -> bool:
    return all(
        np.array_equal(getattr(a, f), getattr(b, f))
        for f in ("obs", "action", "reward", "next_obs", "terminal", "task")
    )


def make_all(capacity=200, seed=3, record_every=4):
    return {
        "perfect-memory": make_buffer(
            "perfect-memory", OBS, 10 * capacity, seed=seed, record_every=record_every
        ),
        "fifo": make_buffer("fifo", OBS, capacity, seed=seed, record_every=record_every),
        "fifo-tasks": make_buffer(
            "fifo", OBS, capacity, capacity_tasks=2, seed=seed, record_every=record_every
        ),
        "reservoir": make_buffer("reservoir", OBS, capacity, seed=seed, record_every=record_every),
        "balanced": make_buffer("balanced", OBS, capacity, seed=seed, record_every=record_every),
        "balanced-fifo": make_buffer(
            "balanced", OBS, capacity, storage="fifo", seed=seed, record_every=record_every
        ),
    }


# --------------------------------------------------------------------- perfect memory
def test_perfect_memory_keeps_everything_and_refuses_to_overflow():
    buf = PerfectMemory(OBS, 10)
    fill(buf, range(6), 0)
    fill_batch(buf, range(6, 10), 1)
    assert len(buf) == 10
    assert stored(buf) == {i: 0 if i < 6 else 1 for i in range(10)}
    with pytest.raises(LegionError, match="full"):
        fill(buf, [10], 1)
    with pytest.raises(LegionError, match="full"):
        fill_batch(buf, [10, 11], 1)
    assert len(buf) == 10 and buf.n_added == 10  # failed adds change nothing
    buf.clear()
    assert len(buf) == 0 and buf.n_added == 10
    fill_batch(buf, range(10), 2)
    assert stored(buf) == {i: 2 for i in range(10)}


# ------------------------------------------------------------------------------ FIFO
def test_fifo_by_transitions_keeps_the_newest():
    buf = FIFO(OBS, capacity_transitions=10)
    fill(buf, range(25), [i // 10 for i in range(25)])
    assert stored(buf) == {i: i // 10 for i in range(15, 25)}
    # Ring order: transition i sits in slot i mod 10.
    assert buf.state_dict()["arrays"]["reward"].tolist() == [20, 21, 22, 23, 24, 15, 16, 17, 18, 19]


def test_fifo_batch_equals_sequential_adds():
    seq, bat = FIFO(OBS, 10, capacity_tasks=2), FIFO(OBS, 10, capacity_tasks=2)
    ids = np.arange(37)
    tasks = np.array([0] * 6 + [1] * 9 + [0] * 4 + [2] * 15 + [1] * 3)
    fill(seq, ids, tasks)
    for chunk in np.array_split(np.arange(37), 5):
        fill_batch(bat, ids[chunk], tasks[chunk])
    assert stored(seq) == stored(bat)
    fill_batch(bat, np.arange(100, 125), 5)  # one batch longer than the ring
    assert stored(bat) == {i: 5 for i in range(115, 125)}


def test_fifo_by_tasks_drops_a_task_whole_at_the_next_task():
    buf = FIFO(OBS, capacity_tasks=2, steps_per_task=5)
    assert buf.capacity == 10
    fill(buf, range(0, 5), 0)
    fill(buf, range(5, 10), 1)
    assert buf.task_counts() == {0: 5, 1: 5}
    fill(buf, [10], 2)  # first transition of a third task: task 0 goes at once
    assert stored(buf) == {5: 1, 6: 1, 7: 1, 8: 1, 9: 1, 10: 2}
    fill(buf, range(11, 15), 2)
    assert stored(buf) == {i: (1 if i < 10 else 2) for i in range(5, 15)}


def test_fifo_by_tasks_and_transitions_intersect():
    # Tasks of 7 steps in a ring of 10: both limits apply.
    buf = FIFO(OBS, capacity_transitions=10, capacity_tasks=2)
    tasks = [0] * 7 + [1] * 7 + [2] * 7
    fill(buf, range(21), tasks)
    assert stored(buf) == {i: tasks[i] for i in range(11, 21)}
    # A revisited task that is still among the recent ones keeps its older data.
    buf = FIFO(OBS, capacity_transitions=100, capacity_tasks=2)
    fill(buf, range(0, 3), 7)
    fill(buf, range(3, 6), 8)
    fill(buf, range(6, 9), 7)
    assert stored(buf) == {0: 7, 1: 7, 2: 7, 3: 8, 4: 8, 5: 8, 6: 7, 7: 7, 8: 7}
    fill(buf, [9], 9)  # 8 is now the least recently added task
    assert sorted(stored(buf)) == [0, 1, 2, 6, 7, 8, 9]


def test_fifo_few_shot_stream_keeps_the_last_three_tasks():
    """The few-shot recall set-up: five tasks, three loops, room for three tasks."""
    steps = 20
    buf = FIFO(OBS, capacity_tasks=3, steps_per_task=steps)
    order = [10, 11, 12, 13, 14]
    history = []
    n = 0
    for loop in range(3):
        for task in order:
            fill_batch(buf, range(n, n + steps), task)
            n += steps
            history.append(task)
            expected = {}
            for k, t in enumerate(history):
                if t in history[-3:] and k >= len(history) - 3:
                    expected.update({i: t for i in range(k * steps, (k + 1) * steps)})
            assert stored(buf) == expected, (loop, task)
    assert len(buf) == 3 * steps


def test_fifo_needs_a_capacity():
    with pytest.raises(LegionError, match="capacity"):
        FIFO(OBS, capacity_tasks=3)
    with pytest.raises(LegionError, match="capacity_tasks"):
        FIFO(OBS, 10, capacity_tasks=0)


# ------------------------------------------------------------------------- reservoir
def reference_reservoir(capacity, n, seed):
    """Algorithm R written out: which transition number ends up in each slot."""
    rng = np.random.default_rng(seed)
    slots = []
    for t in range(n):
        if t < capacity:
            slots.append(t)
        else:
            j = int(rng.integers(0, t + 1))
            if j < capacity:
                slots[j] = t
    return slots


def test_reservoir_is_algorithm_r_exactly():
    capacity, n = 50, 700
    expected = reference_reservoir(capacity, n, seed=11)
    seq = Reservoir(OBS, capacity, seed=11)
    fill(seq, range(n), [i // 100 for i in range(n)])
    bat = Reservoir(OBS, capacity, seed=11)
    for chunk in np.array_split(np.arange(n), 7):
        fill_batch(bat, chunk, chunk // 100)
    for buf in (seq, bat):
        assert buf.state_dict()["arrays"]["reward"].astype(int).tolist() == expected
        assert stored(buf) == {t: t // 100 for t in expected}
        assert buf.n_added == n and len(buf) == capacity


CHI2_19_DOF_P001 = 43.82  # chi-square critical value, 19 degrees of freedom, p = 0.001


def test_reservoir_keeps_a_uniform_sample_of_the_stream():
    capacity, n, runs, bins = 40, 1000, 300, 20
    hist = np.zeros(bins)
    for seed in range(runs):
        buf = Reservoir(OBS, capacity, seed=seed)
        fill_batch(buf, np.arange(n), 0)
        kept = buf.state_dict()["arrays"]["reward"].astype(int)
        hist += np.bincount(kept * bins // n, minlength=bins)
    expected = capacity * runs / bins
    chi2 = float(((hist - expected) ** 2 / expected).sum())
    assert chi2 < CHI2_19_DOF_P001, hist
    # The same statistic rejects a buffer biased toward early or late items.
    first_items = np.zeros(bins)
    first_items[0] = capacity * runs
    assert float(((first_items - expected) ** 2 / expected).sum()) > 100 * CHI2_19_DOF_P001
    tilted = hist * np.linspace(0.85, 1.15, bins)
    tilted *= hist.sum() / tilted.sum()
    assert float(((tilted - expected) ** 2 / expected).sum()) > CHI2_19_DOF_P001


def exact_capped_shares(counts, batch, fraction):
    """Water-filling in exact fractions, written independently of the library."""
    cap = max(int(Fraction(fraction).limit_denominator(10**6) * batch), -(-batch // len(counts)))
    shares = [None] * len(counts)
    while True:
        free = [i for i in range(len(counts)) if shares[i] is None]
        left = batch - sum(s for s in shares if s is not None)
        pool = sum(counts[i] for i in free)
        over = [i for i in free if Fraction(left * counts[i], pool) >= cap]
        if not over:
            for i in free:
                shares[i] = Fraction(left * counts[i], pool)
            return shares, cap
        for i in over:
            shares[i] = Fraction(cap)


@pytest.mark.parametrize(
    ("counts", "batch", "fraction", "expected"),
    [
        ([1000], 512, 0.5, [512]),  # one task takes the whole batch
        ([999, 1], 512, 0.5, [256, 256]),  # two tasks under a 0.5 cap: half each
        ([1, 999], 511, 0.5, None),  # odd batch: 256 and 255
        ([900, 50, 50], 100, 0.5, [50, 25, 25]),
        ([10, 10, 30, 150], 100, 0.5, [10, 10, 30, 50]),
        ([10, 10, 10, 70], 100, 0.5, None),  # 50 for the big task, 50/3 for the others
        ([30, 30, 40], 10, 0.5, None),  # cap does not bind
        ([5, 1, 1, 1], 8, 0.25, [2, 2, 2, 2]),
        ([100, 1], 64, 1.0, None),
    ],
)
def test_capped_quotas_exact(counts, batch, fraction, expected):
    rng = np.random.default_rng(0)
    shares, cap = exact_capped_shares(counts, batch, fraction)
    assert cap == task_cap(batch, len(counts), fraction)
    for _ in range(200):
        q = capped_quotas(np.array(counts), batch, fraction, rng)
        assert q.sum() == batch
        assert q.max() <= cap
        for qi, si in zip(q, shares):
            assert qi in (int(np.floor(si)), int(np.ceil(si)))
        if expected is not None:
            assert q.tolist() == expected
    if [int(s) for s in shares] != shares:
        # Unbiased rounding: mean quota equals the exact share.
        mean = np.mean(
            [capped_quotas(np.array(counts), batch, fraction, rng) for _ in range(4000)], 0
        )
        assert np.allclose(mean, [float(s) for s in shares], atol=0.05)


def test_capped_quotas_random_cases():
    rng = np.random.default_rng(5)
    for _ in range(500):
        k = int(rng.integers(1, 8))
        counts = rng.integers(1, 10_000, size=k) ** rng.integers(1, 3)
        batch = int(rng.integers(1, 600))
        fraction = float(rng.choice([0.1, 0.25, 0.3, 0.5, 0.75, 0.9]))
        shares, cap = exact_capped_shares(counts.tolist(), batch, fraction)
        q = capped_quotas(counts, batch, fraction, rng)
        assert q.sum() == batch and q.max() <= cap
        assert all(qi in (int(np.floor(s)), int(np.ceil(s))) for qi, s in zip(q, shares))


def test_reservoir_batches_respect_the_cap():
    buf = Reservoir(OBS, 10_000, max_task_fraction=0.5, seed=1)
    fill_batch(buf, range(5000), 0)
    assert np.all(buf.sample(512).task == 0)  # alone: the whole batch
    fill_batch(buf, [5000], 1)  # one transition of a second task
    for _ in range(20):
        assert np.bincount(buf.sample(512).task).tolist() == [256, 256]
    fill_batch(buf, range(5001, 5101), 2)
    for _ in range(20):
        counts = np.bincount(buf.sample(512).task, minlength=3)
        assert counts[0] == 256 and counts.sum() == 512
        assert counts[1] <= 256 and counts[2] <= 256
    batch = buf.sample(300, tasks=[1, 2])
    assert np.bincount(batch.task, minlength=3).tolist() == [0, 150, 150]
    uniform = Reservoir(OBS, 10_000, max_task_fraction=None, seed=1)
    fill_batch(uniform, range(5000), 0)
    fill_batch(uniform, [5000], 1)
    assert np.bincount(uniform.sample(512).task, minlength=2)[1] < 10


# -------------------------------------------------------------------------- balanced
def test_balanced_quotas_rotate_the_remainder():
    assert balanced_quotas(3, 512, 0).tolist() == [171, 171, 170]
    assert balanced_quotas(3, 512, 1).tolist() == [170, 171, 171]
    assert balanced_quotas(3, 512, 2).tolist() == [171, 170, 171]
    assert balanced_quotas(4, 2, 3).tolist() == [1, 0, 0, 1]
    assert balanced_quotas(5, 500, 4).tolist() == [100] * 5


@pytest.mark.parametrize("storage", ["reservoir", "fifo"])
def test_balanced_batches_are_exactly_equal(storage):
    buf = Balanced(OBS, 5000, storage=storage, seed=2)
    fill_batch(buf, range(3000), 4)
    fill_batch(buf, range(3000, 3100), 9)
    fill_batch(buf, range(3100, 3103), 6)
    totals = np.zeros(3, int)
    for k in range(6):
        counts = np.unique(buf.sample(512).task, return_counts=True)[1]
        assert counts.tolist() == balanced_quotas(3, 512, k % 3).tolist()
        totals += counts
    assert totals.tolist() == [1024, 1024, 1024]
    batch = buf.sample(101, tasks=[4, 6, 123])
    assert np.unique(batch.task, return_counts=True)[1].tolist() in ([51, 50], [50, 51])


# -------------------------------------------------------------- sampling in general
@pytest.mark.parametrize("name", list(make_all()))
def test_sample_with_tasks_draws_only_those_tasks(name):
    buf = make_all(capacity=400)[name]
    fill_batch(buf, range(100), 0)
    fill_batch(buf, range(100, 150), 1)
    fill_batch(buf, range(150, 200), 2)
    batch = buf.sample(256, tasks=[2, 0])
    assert set(batch.task.tolist()) <= {0, 2}
    assert batch.obs.shape == (256, OBS) and batch.obs.dtype == np.float32
    assert batch.action.shape == (256, 4) and batch.terminal.dtype == np.bool_
    # Rows stay together.
    assert np.array_equal(batch.obs[:, 0], batch.reward)
    assert np.array_equal(batch.next_obs[:, 0], batch.reward + 0.5)
    assert set(buf.sample(64, tasks=[1]).task.tolist()) == {1}
    assert set(buf.sample(64, tasks=[1, 77]).task.tolist()) == {1}  # 77: no data, skipped
    with pytest.raises(LegionError, match="no stored transitions"):
        buf.sample(8, tasks=[77])


def test_sample_uniform_ignores_the_batch_policy():
    buf = Balanced(OBS, 20_000, seed=4)
    fill_batch(buf, range(9000), 0)
    fill_batch(buf, range(9000, 10_000), 1)
    shares = np.bincount(buf.sample(4000).task) / 4000
    assert shares.tolist() == [0.5, 0.5]
    uniform = np.bincount(buf.sample_uniform(20_000).task) / 20_000
    assert abs(uniform[1] - 0.1) < 0.01
    distinct = buf.sample_uniform(3000, replace=False)
    assert np.unique(distinct.reward).size == 3000
    only = buf.sample_uniform(500, tasks=[1], replace=False)
    assert set(only.task.tolist()) == {1} and np.unique(only.reward).size == 500
    with pytest.raises(LegionError, match="distinct"):
        buf.sample_uniform(1001, tasks=[1], replace=False)
    before = buf.data_ratio_table().counts.sum()
    buf.sample_uniform(100)
    assert buf.data_ratio_table().counts.sum() == before  # never recorded


def test_sample_into_preallocated_batch_and_to_torch():
    import torch

    a, b = Reservoir(OBS, 100, seed=9), Reservoir(OBS, 100, seed=9)
    for buf in (a, b):
        fill_batch(buf, range(60), 0)
        fill_batch(buf, range(60, 100), 1)
    out = Batch.allocate(32, OBS)
    result = a.sample(32, out=out)
    assert result is out
    assert batches_equal(out, b.sample(32))
    t = out.to_torch()
    assert t.obs.dtype == torch.float32 and t.terminal.dtype == torch.bool
    out.obs[0, 0] = 123.0
    assert t.obs[0, 0].item() == 123.0  # shares memory on the CPU
    with pytest.raises(LegionError, match="rows"):
        a.sample(16, out=out)


def test_empty_buffer_and_bad_input():
    buf = FIFO(OBS, 10)
    with pytest.raises(LegionError, match="empty"):
        buf.sample(4)
    with pytest.raises(LegionError, match="empty"):
        Reservoir(OBS, 10).sample(4)
    with pytest.raises(LegionError, match="obs"):
        buf.add(np.zeros(4), np.zeros(4), 0.0, np.zeros(OBS), False, 0)
    with pytest.raises(LegionError, match="action"):
        buf.add(np.zeros(OBS), np.zeros(2), 0.0, np.zeros(OBS), False, 0)
    with pytest.raises(LegionError, match="task_id"):
        buf.add(np.zeros(OBS), np.zeros(4), 0.0, np.zeros(OBS), False, -1)
    with pytest.raises(LegionError, match="task_id"):
        buf.add(np.zeros(OBS), np.zeros(4), 0.0, np.zeros(OBS), False, True)
    with pytest.raises(LegionError, match="reward"):
        buf.add_batch(
            np.zeros((2, OBS)), np.zeros((2, 4)), np.zeros(3), np.zeros((2, OBS)), [0, 0], 0
        )
    with pytest.raises(LegionError, match="batch_size"):
        fill(buf, [1], 0)
        buf.sample(0)
    assert len(buf) == 1 and buf.n_added == 1


# ------------------------------------------------------------------------ data ratio
@pytest.mark.parametrize("name", list(make_all()))
def test_data_ratio_rows_sum_to_one_and_count_every_batch(name):
    buf = make_all(capacity=300, record_every=4)[name]
    drawn = np.zeros(3, int)
    for task in range(3):
        fill_batch(buf, range(task * 100, task * 100 + 100), task)
        for _ in range(5):
            drawn += np.bincount(buf.sample(64, record=True).task, minlength=3)
        buf.sample(64, record=False)
    table = buf.data_ratio_table()
    assert table.task_ids.tolist() == [0, 1, 2]
    assert table.counts.shape == (4, 3)  # 15 samples: three full windows of 4, one partial
    assert np.allclose(table.shares.sum(axis=1), 1.0)
    assert table.counts.sum(axis=0).tolist() == drawn.tolist()
    assert table.counts.sum(axis=1).tolist() == [4 * 64, 4 * 64, 4 * 64, 3 * 64]
    assert table.updates.tolist() == [4, 8, 12, 15]
    assert table.steps.tolist() == [100, 200, 300, 300]
    steps, shares = buf.data_ratio(include_partial=False)
    assert steps.tolist() == [100, 200, 300] and shares.shape == (3, 3)
    assert np.array_equal(table.shares[0], [1.0, 0.0, 0.0])  # only task 0 existed
    assert table.header() == ["step", "update", "task_0", "task_1", "task_2"]
    assert len(table.rows()) == 4 and abs(sum(table.rows()[1][2:]) - 1) < 1e-12


def test_data_ratio_reproduces_the_falling_share_of_fig_4b():
    """Perfect memory with equal tasks: task 0's share after k tasks is 1/k."""
    buf = PerfectMemory(OBS, 10 * 500, record_every=50, seed=0)
    for task in range(10):
        fill_batch(buf, range(task * 500, task * 500 + 500), task)
        for _ in range(50):
            buf.sample(512)
    steps, shares = buf.data_ratio()
    assert steps.tolist() == [500 * (k + 1) for k in range(10)]
    assert np.allclose(shares[:, 0], 1 / np.arange(1, 11), atol=0.01)
    assert np.allclose(shares.sum(axis=1), 1.0)


def test_new_task_with_a_smaller_id_inserts_a_ratio_column():
    buf = FIFO(OBS, 100, record_every=1)
    fill_batch(buf, range(10), 5)
    buf.sample(10)
    fill_batch(buf, range(10, 20), 2)
    buf.sample(10, tasks=[2])
    table = buf.data_ratio_table()
    assert table.task_ids.tolist() == [2, 5]
    assert table.counts.tolist() == [[0, 10], [10, 0]]


# ------------------------------------------------------------------ state and files
def exercise(buf, start=0):
    fill(buf, range(start, start + 30), 1)
    fill_batch(buf, range(start + 30, start + 90), 3)
    fill_batch(buf, range(start + 90, start + 130), np.arange(40) % 2)
    for _ in range(7):
        buf.sample(32)


@pytest.mark.parametrize("name", list(make_all()))
def test_save_load_round_trip_is_exact(name, tmp_path):
    buf = make_all(capacity=100)[name]
    exercise(buf)
    state = buf.state_dict()
    json.dumps(state["meta"])  # JSON-safe
    assert all(isinstance(v, np.ndarray) for v in state["arrays"].values())
    path = buf.save(tmp_path / "replay.npz")
    with np.load(path, allow_pickle=False) as npz:
        assert npz["obs"].shape[0] <= buf.capacity
    twin = load_buffer(path)
    assert type(twin) is type(buf) and twin.config() == buf.config()
    again = make_all(capacity=100, seed=99)[name]
    again.load(path)
    other = make_all(capacity=100)[name]
    other.load_state_dict(buf.state_dict())
    for copy in (twin, again, other):
        assert stored(copy) == stored(buf)
    for step in range(3):
        exercise(buf, 1000 * (step + 1))
        for copy in (twin, again, other):
            exercise(copy, 1000 * (step + 1))
        reference = buf.sample(64, tasks=[1, 3])
        for copy in (twin, again, other):
            assert batches_equal(copy.sample(64, tasks=[1, 3]), reference)
            assert stored(copy) == stored(buf)
    ref_table = buf.data_ratio_table()
    for copy in (twin, again, other):
        table = copy.data_ratio_table()
        assert np.array_equal(table.counts, ref_table.counts)
        assert np.array_equal(table.steps, ref_table.steps)
        assert np.array_equal(table.updates, ref_table.updates)


def test_saved_file_holds_only_the_written_part(tmp_path):
    buf = PerfectMemory(OBS, 1_000_000)
    fill_batch(buf, range(100), 0)
    path = buf.save(tmp_path / "small.npz")
    assert path.stat().st_size < 50_000
    assert load_buffer(path).capacity == 1_000_000


def test_bad_files_raise_legion_errors(tmp_path):
    buf = Reservoir(OBS, 50, seed=1)
    exercise(buf)
    good = buf.save(tmp_path / "good.npz")

    with pytest.raises(LegionError, match="not found"):
        load_buffer(tmp_path / "missing.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    with pytest.raises(LegionError, match="garbage.npz"):
        load_buffer(garbage)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(LegionError, match="truncated.npz"):
        load_buffer(truncated)
    flipped = bytearray(good.read_bytes())
    flipped[300:340] = bytes(40)  # inside the first stored array
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(bytes(flipped))
    with pytest.raises(LegionError, match="corrupt.npz"):
        load_buffer(corrupt)
    plain = tmp_path / "plain.npz"
    np.savez(plain, obs=np.zeros(3))
    with pytest.raises(LegionError, match="no metadata"):
        load_buffer(plain)

    with pytest.raises(LegionError, match="'reservoir' buffer, this one is 'fifo'"):
        FIFO(OBS, 50).load(good)
    with pytest.raises(LegionError, match="obs_dim: file 3, buffer 4"):
        Reservoir(4, 50).load(good)
    with pytest.raises(LegionError, match="capacity"):
        Reservoir(OBS, 51).load(good)

    def tampered(name, change):
        state = buf.state_dict()
        arrays = {k: v.copy() for k, v in state["arrays"].items()}
        meta = json.loads(json.dumps(state["meta"]))
        change(meta, arrays)
        path = tmp_path / name
        np.savez(path, **arrays, __meta__=np.array(json.dumps(meta)))
        return path

    cases = {
        "short_obs.npz": (lambda m, a: a.update(obs=a["obs"][:-1]), "obs"),
        "bad_order.npz": (lambda m, a: a["order"].__setitem__(0, a["order"][1]), "permutation"),
        "bad_task.npz": (lambda m, a: a["task"].__setitem__(0, 99), "task"),
        "bad_version.npz": (lambda m, a: m.update(version=99), "version"),
        "bad_rng.npz": (lambda m, a: m.update(rng={"bit_generator": "nope"}), "random"),
        "no_ratio.npz": (lambda m, a: a.pop("ratio_counts"), "ratio_counts"),
        "bad_meta.npz": (lambda m, a: m.pop("policy_state"), "invalid"),
        "bad_count.npz": (lambda m, a: m.update(n_added="many"), "n_added"),
        "bad_samples.npz": (lambda m, a: m["ratio"].update(n_samples=-1), "n_samples"),
        "bad_seen.npz": (lambda m, a: m["policy_state"]["placement"].update(seen=3), "seen"),
    }
    for name, (change, problem) in cases.items():
        path = tampered(name, change)
        with pytest.raises(LegionError, match=problem) as info:
            Reservoir(OBS, 50).load(path)
        assert name in str(info.value)
    meta_broken = tmp_path / "meta_broken.npz"
    np.savez(meta_broken, __meta__=np.array("{not json"))
    with pytest.raises(LegionError, match="meta_broken.npz"):
        load_buffer(meta_broken)
    # A failed load leaves the buffer as it was.
    target = Reservoir(OBS, 50, seed=1)
    exercise(target)
    before = stored(target)
    for name, change in {
        "late_order.npz": lambda m, a: a["order"].__setitem__(0, a["order"][1]),
        "late_count.npz": lambda m, a: m.update(n_added=None),
        "late_state.npz": lambda m, a: m["policy_state"]["placement"].update(seen="x"),
    }.items():
        with pytest.raises(LegionError, match=name):
            target.load(tampered(name, change))
        assert stored(target) == before and target.n_added == 130
    fifo = FIFO(OBS, 50, capacity_tasks=2)
    exercise(fifo)
    path = fifo.save(tmp_path / "fifo.npz")
    state = np.load(path)
    meta = json.loads(str(state["__meta__"]))
    meta["policy_state"]["recent"] = [0, 1, 3]
    arrays = {k: state[k] for k in state.files if k != "__meta__"}
    np.savez(tmp_path / "fifo_bad.npz", **arrays, __meta__=np.array(json.dumps(meta)))
    with pytest.raises(LegionError, match="recent"):
        fifo.load(tmp_path / "fifo_bad.npz")


# ------------------------------------------------------------------ factory, config
def test_factory_names_and_errors():
    assert list(POLICIES) == ["perfect-memory", "fifo", "reservoir", "balanced"]
    for name, cls in POLICIES.items():
        buf = make_buffer(name, 12, 100, seed=1)
        assert type(buf) is cls and buf.policy == name and buf.capacity == 100
    assert make_buffer("reservoir", 12, 100).max_task_fraction == 0.5
    assert make_buffer("fifo", 12, 100, capacity_tasks=3).capacity_tasks == 3
    with pytest.raises(LegionError, match="perfect-memory, fifo, reservoir, balanced") as info:
        make_buffer("resevoir", 12, 100)
    assert "did you mean 'reservoir'" in str(info.value)
    with pytest.raises(LegionError, match="fifo"):
        make_buffer("reservoir", 12, 100, capacity_tasks=3)
    with pytest.raises(LegionError, match="reservoir"):
        make_buffer("balanced", 12, 100, max_task_fraction=0.3)
    with pytest.raises(LegionError, match="max_task_fraction"):
        make_buffer("reservoir", 12, 100, max_task_fraction=1.5)
    with pytest.raises(LegionError, match="capacity"):
        make_buffer("fifo", 12, 0)


def test_replay_config_builds_buffers():
    config = ReplayConfig(policy="fifo", capacity=3000, capacity_tasks=3, record_every=10)
    buf = config.build(obs_dim=12, seed=4)
    assert isinstance(buf, FIFO) and buf.capacity_tasks == 3 and buf.record_every == 10
    assert json.loads(json.dumps(config.to_dict()))["capacity_tasks"] == 3
    assert isinstance(ReplayConfig().build(12), PerfectMemory)
    assert ReplayConfig().capacity == 10_000_000


def test_memory_per_transition_and_lazy_allocation():
    assert bytes_per_transition(12, 4) == 129
    buf = PerfectMemory(12, 10_000_000)  # np.empty: untouched pages cost nothing
    assert buf.nbytes == 1_290_000_000 < 24 * 2**30 / 10


def test_import_pulls_in_neither_torch_nor_other_subpackages():
    code = (
        "import sys, legion.replay\n"
        "assert 'torch' not in sys.modules\n"
        "extra = sorted(m for m in sys.modules if m.startswith('legion.')"
        " and not m.startswith('legion.replay') and m not in ('legion.errors', 'legion.atomic'))\n"
        "assert not extra, extra\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("name", ["fifo", "reservoir", "balanced-fifo"])
def test_large_overwrites_rebuild_a_consistent_index(name):
    """Batches that move thousands of slots between tasks take the bulk-rebuild path."""
    buf = make_all(capacity=3000)[name]
    fill_batch(buf, range(3000), 0)
    fill_batch(buf, range(3000, 6000), np.repeat([1, 2], 1500))
    fill_batch(buf, range(6000, 6003), [0, 2, 1])  # small interleaved batch: single moves
    counts = buf.task_counts()
    assert sum(counts.values()) == len(buf) == 3000
    make_all(capacity=3000)[name].load_state_dict(buf.state_dict())  # validates the index
    for task, n in counts.items():
        batch = buf.sample_uniform(n, tasks=[task], replace=False)
        assert set(batch.task.tolist()) == {task}
        assert {int(r) for r in batch.reward} == {r for r, t in stored(buf).items() if t == task}


# --------------------------------------------------------------------- device mirror


@pytest.mark.parametrize("name", list(make_all()))
def test_batches_gathered_on_the_device_are_the_host_paths_through_eviction_and_reload(
    name, tmp_path
):
    """DeviceReplay (here on the CPU "device") draws through the buffer's own random stream
    and gathers from its mirror: the same batches as ``sample``, while transitions are added
    one by one and in batches, old ones evicted, and after the buffer is reloaded."""
    import torch

    from legion.replay.device import DeviceReplay

    host, mirrored = make_all()[name], make_all()[name]
    device = DeviceReplay(mirrored, 16, "cpu")
    n = 0
    for task, (one, many) in enumerate([(30, 120), (50, 0), (0, 400), (40, 80)]):
        for add in (fill, fill_batch):
            count = one if add is fill else many
            if count:
                for b in (host, mirrored):
                    add(b, np.arange(n, n + count), task)
                n += count
            for _ in range(3):
                want = host.sample(16)
                got = device.sample()
                for f in ("obs", "action", "reward", "next_obs", "terminal", "task"):
                    assert np.array_equal(getattr(got, f).numpy(), getattr(want, f)), f
    assert device.rows <= max(mirrored.high_water, 1024)
    # rows written and not yet copied, then cleared (as a method that empties the buffer at
    # a task switch does), then refilled
    for b in (host, mirrored):
        fill_batch(b, np.arange(n, n + 400), 4)
        b.clear()
        fill(b, np.arange(n + 400, n + 420), 5)
    for _ in range(3):
        want, got = host.sample(16), device.sample()
        assert np.array_equal(got.reward.numpy(), want.reward)
    assert np.array_equal(host.data_ratio()[1], mirrored.data_ratio()[1])
    # a reloaded buffer is copied again as a whole
    mirrored.save(tmp_path / "buf")
    again = make_all()[name]
    device = DeviceReplay(again, 16, "cpu")
    with pytest.raises(LegionError, match="empty replay buffer"):
        device.sample()
    again.load(tmp_path / "buf")
    host.load(tmp_path / "buf")
    for _ in range(3):
        want, got = host.sample(16), device.sample()
        assert torch.equal(got.obs, torch.from_numpy(want.obs))
    assert device.sync() == 0  # nothing written since the last batch
