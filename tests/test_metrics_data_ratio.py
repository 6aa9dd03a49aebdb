"""Each task's share of the training batches (Fig. 4b)."""

import numpy as np
import pytest

from legion.errors import LegionError
from legion.metrics import data_ratio


def perfect_memory_counts(n_tasks: int, records_per_task: int, batch: int) -> np.ndarray:
    """Counts per batch when every stored transition is sampled uniformly (expected values)."""
    rows = []
    for task in range(n_tasks):
        for r in range(1, records_per_task + 1):
            stored = np.zeros(n_tasks)
            stored[:task] = records_per_task
            stored[task] = r
            rows.append(batch * stored / stored.sum())
    return np.array(rows)


def test_shares_sum_to_one_and_follow_the_buffer():
    counts = perfect_memory_counts(n_tasks=10, records_per_task=20, batch=512)
    shares = data_ratio(counts)
    np.testing.assert_allclose(shares.sum(axis=1), 1.0)
    assert np.all((shares >= 0) & (shares <= 1))
    # Like the paper's 'push' curve: half of the batch at the end of its own task,
    # a tenth after ten tasks.
    push = shares[:, 1]
    assert push[2 * 20 - 1] == pytest.approx(0.5)
    assert push[-1] == pytest.approx(0.1)


def test_integer_counts_and_shares_give_the_same_result():
    counts = np.array([[3, 1], [0, 4], [2, 2]])
    np.testing.assert_allclose(data_ratio(counts), [[0.75, 0.25], [0, 1], [0.5, 0.5]])
    np.testing.assert_allclose(data_ratio(counts / 4.0), data_ratio(counts))


def test_smoothing_pools_a_trailing_window_of_steps():
    counts = np.array([[4, 0], [0, 4], [4, 0], [0, 4]], dtype=float)
    steps = np.array([10, 20, 30, 40])
    smoothed = data_ratio(counts, steps, smoothing_steps=15)
    # Window (step - 15, step]: the record itself and the one before.
    np.testing.assert_allclose(smoothed, [[1, 0], [0.5, 0.5], [0.5, 0.5], [0.5, 0.5]])
    np.testing.assert_allclose(data_ratio(counts, steps, smoothing_steps=5), data_ratio(counts))
    wide = data_ratio(counts, steps, smoothing_steps=1000)
    np.testing.assert_allclose(wide[-1], [0.5, 0.5])
    np.testing.assert_allclose(wide.sum(axis=1), 1.0)


def test_bad_input():
    with pytest.raises(LegionError, match="shape"):
        data_ratio(np.ones(3))
    with pytest.raises(LegionError, match="negative count"):
        data_ratio([[1, -1]])
    with pytest.raises(LegionError, match="record 1 has no data"):
        data_ratio([[1, 1], [0, 0]])
    with pytest.raises(LegionError, match="needs the steps"):
        data_ratio([[1, 1]], smoothing_steps=10)
    with pytest.raises(LegionError, match="2 step"):
        data_ratio([[1, 1]], steps=[0, 1])
    with pytest.raises(LegionError, match="strictly increasing"):
        data_ratio([[1, 1], [1, 1]], steps=[5, 5], smoothing_steps=10)
