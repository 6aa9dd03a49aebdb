"""Each task's share of the training batches (Fig. 4b)."""

import numpy as np
import pytest

from legion.errors import LegionError
from legion.metrics import data_ratio, share_while_trained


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


def test_the_task_in_training_gets_its_closed_form_share_of_a_uniform_replay():
    """Uniform replay of every stored transition: task k (1-based) holds r of (k - 1) R + r
    stored transitions at its r-th record, so its mean share over its own window tends to
    1 - (k - 1) ln(k / (k - 1)): 1, 0.307, 0.189, 0.137 for the first four tasks."""
    n_tasks, per_task = 4, 2000
    counts = perfect_memory_counts(n_tasks=n_tasks, records_per_task=per_task, batch=128)
    steps = np.arange(1, n_tasks * per_task + 1) * 10.0
    windows = [(k * per_task * 10.0, (k + 1) * per_task * 10.0) for k in range(n_tasks)]
    got = share_while_trained(steps, counts, windows)
    want = [1.0] + [1 - (k - 1) * np.log(k / (k - 1)) for k in range(2, n_tasks + 1)]
    np.testing.assert_allclose(got, want, atol=1e-3)
    np.testing.assert_allclose(got[1:], [0.307, 0.189, 0.137], atol=2e-3)


def test_a_buffer_emptied_per_task_trains_on_the_current_task_only():
    counts = np.repeat(np.eye(3), 5, axis=0) * 128  # five records per task, each all its own
    steps = np.arange(1, 16) * 100.0
    windows = [(0.0, 500.0), (500.0, 1000.0), (1000.0, 1500.0)]
    np.testing.assert_allclose(share_while_trained(steps, counts, windows), [1.0, 1.0, 1.0])


def test_a_window_without_records_is_nan_and_too_many_windows_raise():
    counts = np.array([[1.0, 0.0], [1.0, 1.0]])
    got = share_while_trained([10.0, 20.0], counts, [(0.0, 20.0), (20.0, 30.0)])
    assert got[0] == pytest.approx(0.75) and np.isnan(got[1])
    with pytest.raises(LegionError, match="columns: 2 is not one of the 2 task column"):
        share_while_trained([10.0, 20.0], counts, [(0, 1), (1, 2), (2, 3)])
    with pytest.raises(LegionError, match="must not decrease"):
        share_while_trained([20.0, 10.0], counts, [(0, 30)])
    with pytest.raises(LegionError, match="steps: 1 step"):
        share_while_trained([10.0], counts, [(0, 1)])


def test_the_function_data_ratio_is_not_shadowed_by_its_module():
    """``legion.metrics`` loads its names lazily; loading one name of the ``data_ratio``
    module first must still leave ``legion.metrics.data_ratio`` the function."""
    import subprocess
    import sys

    code = (
        "from legion.metrics import share_while_trained\n"
        "from legion.metrics import data_ratio\n"
        "assert callable(data_ratio), data_ratio\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_record_holding_samples_of_two_tasks_counts_for_neither():
    """Records close every 1,000 samples, not at task switches: the record that closes just
    after a switch also holds the previous task's samples and is left out, so a buffer
    emptied per task gives exactly 1; steps may repeat (two updates per env step)."""
    steps = np.array([600.0, 1100.0, 1600.0, 2100.0, 2100.0])  # the switch is at step 1000
    counts = np.array([[10, 0], [6, 4], [0, 10], [0, 10], [0, 3]], dtype=float)
    got = share_while_trained(steps, counts, [(0, 1000), (1000, 2100)])
    np.testing.assert_allclose(got, [1.0, 1.0])  # the [6, 4] record is in neither window


def test_windows_name_their_task_columns_for_a_stream_that_comes_back():
    """Two loops of two tasks: columns are the distinct tasks, windows every visit."""
    steps = np.arange(1, 9) * 100.0
    counts = np.array([[1, 0], [1, 0], [1, 1], [1, 1], [3, 1], [3, 1], [1, 3], [1, 3]], float)
    windows = [(0, 200), (200, 400), (400, 600), (600, 800)]
    got = share_while_trained(steps, counts, windows, columns=[0, 1, 0, 1])
    np.testing.assert_allclose(got, [1.0, 0.5, 0.75, 0.75])
