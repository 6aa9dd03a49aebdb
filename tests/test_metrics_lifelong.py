"""Success matrix, eq. (1), eq. (2) and forward transfer, checked against the paper's Table 1."""

from pathlib import Path

import numpy as np
import pytest

from legion.errors import LegionError
from legion.metrics import (
    SuccessMatrix,
    average_success,
    forgetting,
    forward_transfer,
    forward_transfer_printed,
    lifelong_metrics,
    mean_forgetting,
    mean_forward_transfer,
    mean_forward_transfer_printed,
    read_success_matrix,
    success_matrix_from_evaluations,
    task_windows,
    zero_shot_success,
)

DATA = Path(__file__).parent / "data"

# Table 1 of the paper (LEGION, easy-to-hard ordering), typed from the paper.
TASKS = (
    "reach",
    "push",
    "pick-place",
    "door-open",
    "faucet-open",
    "drawer-close",
    "button-press",
    "peg-unplug",
    "window-open",
    "window-close",
)
TABLE1 = np.array(
    [
        [1.00, 1.00, 0.80, 0.80, 0.80, 1.00, 1.00, 1.00, 1.00, 1.00],
        [0.00, 1.00, 1.00, 1.00, 1.00, 1.00, 1.00, 0.80, 0.80, 0.80],
        [0.00, 0.00, 0.80, 1.00, 0.80, 0.80, 1.00, 0.60, 1.00, 0.80],
        [0.00, 0.00, 0.00, 0.40, 0.80, 0.80, 0.60, 0.40, 0.80, 0.60],
        [0.00, 0.00, 0.00, 0.00, 1.00, 1.00, 1.00, 1.00, 1.00, 1.00],
        [0.00, 1.00, 0.80, 0.80, 0.00, 0.60, 0.80, 0.80, 1.00, 1.00],
        [0.00, 0.00, 0.00, 0.00, 0.40, 0.00, 0.80, 0.60, 0.80, 0.60],
        [0.00, 0.00, 0.00, 0.00, 0.00, 0.20, 0.00, 1.00, 0.60, 0.60],
        [0.00, 0.00, 0.40, 0.00, 0.60, 0.00, 0.20, 0.00, 0.80, 1.00],
        [0.00, 0.00, 0.00, 0.00, 0.00, 0.40, 0.00, 0.40, 0.40, 1.00],
    ]
)
NA = np.nan
TABLE1_FORGETTING = [0.00, 0.20, 0.00, -0.20, 0.00, -0.40, 0.20, 0.40, -0.20, NA]
TABLE1_FORWARD_TRANSFER = [NA, 0.00, 0.00, 0.00, 0.00, 0.52, 0.07, 0.03, 0.15, 0.13]
TABLE1_AVERAGE_ROW = [0.10, 0.30, 0.38, 0.40, 0.54, 0.58, 0.64, 0.66, 0.82, 0.84]


@pytest.fixture
def table1() -> SuccessMatrix:
    return SuccessMatrix.from_array(TABLE1, TASKS)


def assert_two_decimals(actual, expected):
    """Equal after rounding to two decimals, NaN where the table prints NA."""
    actual = np.asarray(actual, dtype=float)
    expected = np.asarray(expected, dtype=float)
    assert np.array_equal(np.isnan(actual), np.isnan(expected))
    ok = ~np.isnan(expected)
    np.testing.assert_allclose(np.round(actual[ok], 2), expected[ok], atol=1e-9)


def test_table1_forgetting_column(table1):
    assert_two_decimals(forgetting(table1), TABLE1_FORGETTING)


def test_table1_forward_transfer_column(table1):
    assert_two_decimals(forward_transfer(table1), TABLE1_FORWARD_TRANSFER)


def test_table1_average_row(table1):
    assert_two_decimals(average_success(table1), TABLE1_AVERAGE_ROW)


def test_table1_overall_values(table1):
    assert round(float(mean_forgetting(table1)), 2) + 0.0 == 0.00
    assert round(float(mean_forward_transfer(table1)), 2) == 0.10
    assert round(float(average_success(table1)[-1]), 2) == 0.84


def test_table1_multitask_column_average():
    multitask = np.array([1.00, 0.80, 0.80, 1.00, 1.00, 1.00, 1.00, 0.80, 1.00, 1.00])
    assert round(float(average_success(multitask, task_axis=-1)), 2) == 0.94


def test_printed_eq3_does_not_reproduce_table1(table1):
    # The printed eq. (3) averages the diagonal of earlier tasks: far from the table's 0.10.
    printed = forward_transfer_printed(table1)
    assert np.isnan(printed[0])
    np.testing.assert_allclose(printed[1:3], [1.0, 1.0])
    np.testing.assert_allclose(printed[3], (1.0 + 1.0 + 0.8) / 3)
    assert round(float(mean_forward_transfer_printed(table1)), 2) == 0.87
    assert round(float(mean_forward_transfer_printed(table1)), 2) != 0.10


def test_zero_shot_does_not_reproduce_table1(table1):
    zero_shot = zero_shot_success(table1)
    assert np.isnan(zero_shot[0])
    np.testing.assert_allclose(zero_shot[1:], [0, 0, 0, 0, 0, 0, 0, 0, 0.4])
    assert round(float(zero_shot[5]), 2) != 0.52


def test_forgetting_average_is_signed_over_first_n_minus_1(table1):
    per_task = forgetting(table1)
    clipped = np.clip(per_task[:-1], 0, None).mean()
    assert round(float(clipped), 2) == 0.09  # dropping negatives would not give 0.00
    assert abs(float(mean_forgetting(table1))) < 1e-12


def test_forward_transfer_average_over_tasks_2_to_n(table1):
    per_task = forward_transfer(table1)
    over_all = np.nan_to_num(per_task).mean()  # dividing by N instead of N - 1
    assert round(float(over_all), 2) == 0.09
    np.testing.assert_allclose(mean_forward_transfer(table1), np.nanmean(per_task))


def test_shipped_csv_is_table1():
    matrix = read_success_matrix(DATA / "table1_legion.csv")
    assert matrix.tasks == TASKS
    np.testing.assert_array_equal(matrix.values, TABLE1)


def test_lifelong_metrics_summary(table1):
    result = lifelong_metrics(table1)
    assert result.tasks == TASKS
    assert result.final_average_success == pytest.approx(0.84)
    assert result.mean_forward_transfer == pytest.approx(0.8986 / 9, abs=1e-4)
    document = result.to_dict()
    assert document["forgetting"][-1] is None
    assert document["forward_transfer"][0] is None
    assert document["forward_transfer"][5] == pytest.approx(0.52)
    assert document["mean_forgetting"] == 0.0
    assert len(document["success"]) == 10


def test_stack_of_seeds_gives_one_result_per_seed(table1):
    rng = np.random.default_rng(1)
    stack = rng.uniform(size=(4, 10, 10))
    per_seed_forgetting = forgetting(stack)
    assert per_seed_forgetting.shape == (4, 10)
    for seed in range(4):
        np.testing.assert_allclose(per_seed_forgetting[seed], forgetting(stack[seed]))
        np.testing.assert_allclose(forward_transfer(stack)[seed], forward_transfer(stack[seed]))
        np.testing.assert_allclose(mean_forgetting(stack)[seed], mean_forgetting(stack[seed]))
    # Forgetting and forward transfer are linear: the metric of the mean matrix equals the
    # mean of the per-seed metrics, so Table 1's means over seeds can be checked either way.
    np.testing.assert_allclose(
        forward_transfer(stack)[:, 1:].mean(axis=0), forward_transfer(stack.mean(0))[1:]
    )


def test_bounds_on_random_matrices():
    rng = np.random.default_rng(0)
    stack = rng.uniform(size=(200, 6, 6))
    stack[:50] = np.round(stack[:50])  # many 0/1 entries for the extremes
    for per_task, low, high in [
        (forgetting(stack), -1, 1),
        (forward_transfer(stack), 0, 1),
        (forward_transfer_printed(stack), 0, 1),
    ]:
        finite = per_task[~np.isnan(per_task)]
        assert finite.min() >= low and finite.max() <= high
    assert np.all((average_success(stack) >= 0) & (average_success(stack) <= 1))
    assert np.all(np.abs(mean_forgetting(stack)) <= 1)


def test_extremes_reach_the_bounds():
    n = 4
    learned_then_lost = np.eye(n)  # each task solved right after training, lost at the end
    assert mean_forgetting(learned_then_lost) == pytest.approx(1.0)
    improved_later = np.zeros((n, n))
    improved_later[:, -1] = 1.0
    assert mean_forgetting(improved_later) == pytest.approx(-1.0)
    solved_from_start = np.ones((n, n))
    assert mean_forward_transfer(solved_from_start) == pytest.approx(1.0)
    assert mean_forward_transfer(np.eye(n)) == pytest.approx(0.0)


def test_one_task_stream_has_na_overall_values():
    one = SuccessMatrix.from_array([[0.5]], ["reach"])
    assert np.isnan(mean_forgetting(one))
    assert np.isnan(mean_forward_transfer(one))
    assert average_success(one)[0] == 0.5


def test_success_matrix_validation():
    with pytest.raises(LegionError, match="square"):
        SuccessMatrix.from_array(np.zeros((3, 2)))
    with pytest.raises(LegionError, match=r"outside \[0, 1\]"):
        SuccessMatrix.from_array([[0.5, 1.2], [0.0, 1.0]])
    with pytest.raises(LegionError, match="non-finite"):
        SuccessMatrix.from_array([[0.5, np.nan], [0.0, 1.0]])
    with pytest.raises(LegionError, match="twice"):
        SuccessMatrix.from_array(np.zeros((2, 2)), ["reach", "reach"])
    with pytest.raises(LegionError, match="3 task names"):
        SuccessMatrix.from_array(np.zeros((2, 2)), ["a", "b", "c"])
    with pytest.raises(LegionError, match="square"):
        forgetting(np.zeros((2, 3)))
    with pytest.raises(LegionError, match="outside"):
        forward_transfer(-np.ones((2, 2)))


def test_success_matrix_is_read_only(table1):
    with pytest.raises(ValueError):
        table1.values[0, 0] = 0.5


def test_task_windows_are_left_open_right_closed_intervals():
    steps = np.array([0, 50, 100, 101, 200, 250, 400])
    windows = task_windows(steps, 100, 4)
    # (0, 100], (100, 200], (200, 300], (300, 400]: step 0 is in none, step 100 in the first.
    assert [w.tolist() for w in windows] == [[1, 2], [3, 4], [5], [6]]
    assert task_windows(steps, 100, 0) == []
    with pytest.raises(LegionError, match="task_steps"):
        task_windows(steps, 0, 2)


def test_success_matrix_from_evaluations():
    task_steps = 100
    steps = np.arange(0, 301, 25)  # 0, 25, ..., 300: three tasks, four evaluations each
    n_tasks = 3
    success = np.zeros((steps.size, n_tasks))
    for task in range(n_tasks):
        success[:, task] = np.clip((steps - task * task_steps) / task_steps, 0, 1)
    matrix = success_matrix_from_evaluations(steps, success, task_steps)
    # Column j is the evaluation at the end of task j (steps 100, 200, 300).
    np.testing.assert_allclose(matrix, success[[4, 8, 12]].T)
    windowed = success_matrix_from_evaluations(steps, success, task_steps, window=2)
    np.testing.assert_allclose(windowed[:, 0], success[[3, 4]].mean(axis=0))
    # The evaluation at step 0 precedes any training: it belongs to no task's window.
    stacked = success_matrix_from_evaluations(steps, np.stack([success, success]), task_steps)
    assert stacked.shape == (2, 3, 3)
    with pytest.raises(LegionError, match="need at least window=5"):
        success_matrix_from_evaluations(steps, success, task_steps, window=5)
    with pytest.raises(LegionError, match="strictly increasing"):
        success_matrix_from_evaluations(steps[::-1], success, task_steps)
