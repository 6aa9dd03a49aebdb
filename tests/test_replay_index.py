"""The task index behind every replay policy, checked against a brute-force model."""

from __future__ import annotations

import numpy as np
import pytest

from legion.replay.index import TaskIndex


def check(index: TaskIndex, model: dict[int, int]) -> None:
    """``model`` maps each filled slot to its block; the index must agree exactly."""
    assert index.total == len(model)
    assert sum(index.count) == index.total
    pos = 0
    for rank, (start, count) in enumerate(zip(index.start, index.count)):
        assert start == pos, f"block {rank} starts at {start}, expected {pos}"
        slots = index.order[start : start + count]
        assert sorted(slots.tolist()) == sorted(s for s, r in model.items() if r == rank)
        assert np.array_equal(index.where[slots], np.arange(start, start + count))
        pos += count


def test_single_updates_match_brute_force():
    rng = np.random.default_rng(0)
    capacity, n_blocks = 60, 5
    index = TaskIndex(capacity)
    for r in range(n_blocks):
        index.add_block(r)
    model: dict[int, int] = {}
    for _ in range(3000):
        slot = int(rng.integers(capacity))
        rank = int(rng.integers(n_blocks))
        if slot not in model:
            index.insert(slot, rank)
            model[slot] = rank
        elif rng.random() < 0.3:
            index.remove(slot, model.pop(slot))
        else:
            index.move(slot, model[slot], rank)
            model[slot] = rank
        check(index, model)


def test_bulk_updates_match_brute_force():
    rng = np.random.default_rng(1)
    capacity, n_blocks = 200, 4
    index = TaskIndex(capacity)
    for r in range(n_blocks):
        index.add_block(r)
    model: dict[int, int] = {}
    for _ in range(300):
        op = rng.integers(3)
        free = np.setdiff1d(np.arange(capacity), list(model))
        if op == 0 and free.size:
            slots = rng.choice(
                free, size=int(rng.integers(1, min(40, free.size) + 1)), replace=False
            )
            rank = int(rng.integers(n_blocks))
            index.insert_many(slots, rank)
            model.update({int(s): rank for s in slots})
        elif op == 1:
            rank = int(rng.integers(n_blocks))
            removed = index.remove_block(rank)
            assert sorted(removed.tolist()) == sorted(s for s, r in model.items() if r == rank)
            model = {s: r for s, r in model.items() if r != rank}
        else:
            slots = np.asarray(sorted(model), dtype=np.int64)
            ranks = np.asarray([model[s] for s in slots.tolist()], dtype=np.int64)
            index.rebuild(slots, ranks)
        check(index, model)


def test_new_block_between_existing_blocks():
    index = TaskIndex(10)
    index.add_block(0)
    index.add_block(1)
    index.insert(3, 0)
    index.insert(4, 1)
    index.add_block(1)  # a new task id between the two
    index.insert(7, 1)
    check(index, {3: 0, 7: 1, 4: 2})


@pytest.mark.parametrize("n", [0, 1, 5])
def test_positions_stay_inside_requested_blocks(n):
    rng = np.random.default_rng(2)
    index = TaskIndex(30)
    for r in range(3):
        index.add_block(r)
    index.insert_many(np.arange(0, 10), 0)
    index.insert_many(np.arange(10, 12), 1)
    index.insert_many(np.arange(12, 30), 2)
    pos = index.positions_of(np.array([0, 2]), np.array([n, 7]), rng)
    assert np.all(np.isin(index.order[pos[:n]], np.arange(0, 10)))
    assert np.all(np.isin(index.order[pos[n:]], np.arange(12, 30)))
    pos = index.positions_uniform(np.array([1, 2]), 500, rng)
    assert np.all(np.isin(index.order[pos], np.arange(10, 30)))
    assert np.array_equal(np.unique(index.order[pos]), np.arange(10, 30))
    assert np.array_equal(
        index.ranks_of_positions(np.array([0, 9, 10, 11, 12, 29])), [0, 0, 1, 1, 2, 2]
    )
