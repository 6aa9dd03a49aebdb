"""Continual World's performance, forgetting and normalised forward transfer."""

import numpy as np
import pytest

from legion.errors import LegionError
from legion.metrics import (
    cw_forgetting,
    cw_forward_transfer,
    cw_forward_transfer_from_auc,
    cw_performance,
    success_auc,
)

DELTA = 100
N_TASKS = 3
STEPS = np.arange(0, N_TASKS * DELTA + 1, 10, dtype=float)  # 0, 10, ..., 300
REF_STEPS = np.arange(0, DELTA + 1, 10, dtype=float)


def stream_history() -> np.ndarray:
    """Each task ramps 0 -> 1 during its own training, then keeps a task-specific level."""
    steps = STEPS
    success = np.zeros((steps.size, N_TASKS))
    kept = [0.4, 0.9, 1.0]
    for task in range(N_TASKS):
        start, end = task * DELTA, (task + 1) * DELTA
        during = (steps >= start) & (steps <= end)
        success[during, task] = (steps[during] - start) / DELTA
        success[steps > end, task] = kept[task]
    return success


def test_performance_averages_last_window_over_tasks():
    success = stream_history()
    expected = success[-5:].mean()
    assert cw_performance(success) == pytest.approx(expected)
    assert cw_performance(success, window=1) == pytest.approx(np.mean([0.4, 0.9, 1.0]))
    stacked = cw_performance(np.stack([success, np.zeros_like(success)]))
    np.testing.assert_allclose(stacked, [expected, 0.0])


def test_forgetting_with_end_of_window_averaging():
    success = stream_history()
    end_of_own = [0.8, 0.8, 0.8]  # mean of the ramp's last five points 0.6 ... 1.0
    end_of_stream = success[-5:].mean(axis=0)
    expected = np.array(end_of_own) - end_of_stream
    np.testing.assert_allclose(cw_forgetting(STEPS, success, DELTA), expected, atol=1e-12)
    np.testing.assert_allclose(cw_forgetting(STEPS, success, DELTA, window=1), [0.6, 0.1, 0.0])
    assert cw_forgetting(STEPS, success, DELTA)[-1] == pytest.approx(0.0)


def test_auc_methods():
    ramp = REF_STEPS / DELTA
    assert success_auc(REF_STEPS, ramp) == pytest.approx(0.5)
    assert success_auc(REF_STEPS, ramp, method="mean") == pytest.approx(0.5)
    assert success_auc(REF_STEPS[1:], ramp[1:], method="mean") == pytest.approx(0.55)
    with pytest.raises(LegionError, match="method must be"):
        success_auc(REF_STEPS, ramp, method="simpson")


def test_normalised_forward_transfer_formula():
    assert cw_forward_transfer_from_auc(0.75, 0.5) == pytest.approx(0.5)
    assert cw_forward_transfer_from_auc(0.5, 0.5) == pytest.approx(0.0)
    assert cw_forward_transfer_from_auc(1.0, 0.2) == pytest.approx(1.0)
    assert cw_forward_transfer_from_auc(0.0, 0.5) == pytest.approx(-1.0)
    assert np.isnan(cw_forward_transfer_from_auc(1.0, 1.0))


def test_forward_transfer_against_reference_runs():
    success = stream_history()
    # Reference: task 0 learns like the stream, task 1 never learns, task 2 is solved at once.
    reference = np.stack(
        [REF_STEPS / DELTA, np.zeros(REF_STEPS.size), np.full(REF_STEPS.size, 0.5)], axis=1
    )
    ft = cw_forward_transfer(STEPS, success, DELTA, REF_STEPS, reference)
    np.testing.assert_allclose(ft, [0.0, 0.5, 0.0], atol=1e-12)
    # Reference seeds are averaged into one AUC^b.
    ft_seeds = cw_forward_transfer(STEPS, success, DELTA, REF_STEPS, np.stack([reference] * 3))
    np.testing.assert_allclose(ft_seeds, ft)
    # Stream seeds are kept.
    per_seed = cw_forward_transfer(STEPS, np.stack([success, success]), DELTA, REF_STEPS, reference)
    assert per_seed.shape == (2, N_TASKS)


def test_mean_method_matches_continual_world_code():
    rng = np.random.default_rng(3)
    success = rng.uniform(size=(STEPS.size, N_TASKS))
    reference = rng.uniform(size=(REF_STEPS.size, N_TASKS))
    ft = cw_forward_transfer(STEPS, success, DELTA, REF_STEPS, reference, method="mean")
    # Their code: mean of the evaluations logged while task i is the active one.
    steps = STEPS
    for task in range(N_TASKS):
        active = (steps > task * DELTA) & (steps <= (task + 1) * DELTA)
        x = success[active, task].mean()
        y = reference[REF_STEPS > 0, task].mean()
        assert ft[task] == pytest.approx((x - y) / (1 - y))


def test_bounds():
    rng = np.random.default_rng(4)
    success = rng.uniform(size=(50, STEPS.size, N_TASKS))
    reference = rng.uniform(size=(REF_STEPS.size, N_TASKS))
    assert np.all(cw_forward_transfer(STEPS, success, DELTA, REF_STEPS, reference) <= 1)
    forgetting = cw_forgetting(STEPS, success, DELTA)
    assert np.all((forgetting >= -1) & (forgetting <= 1))
    performance = cw_performance(success)
    assert np.all((performance >= 0) & (performance <= 1))


def test_bad_input():
    success = stream_history()
    with pytest.raises(LegionError, match="match the steps"):
        cw_forgetting(STEPS[:-1], success, DELTA)
    with pytest.raises(LegionError, match="outside"):
        cw_performance(success + 0.5)
    with pytest.raises(LegionError, match="task column"):
        cw_forward_transfer(STEPS, success, DELTA, REF_STEPS, np.zeros((REF_STEPS.size, 2)))
    with pytest.raises(LegionError, match="window=20"):
        cw_forgetting(STEPS, success, DELTA, window=20)
