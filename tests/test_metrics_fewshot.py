"""Eq. (4), the few-shot improvement between loops, on curves with known integrals."""

import numpy as np
import pytest

from legion.errors import LegionError
from legion.metrics import fewshot_improvement, fewshot_improvement_matrix, success_integral

T = 1_000_000
STEPS = np.linspace(0, T, 11)


def ramp(until: float) -> np.ndarray:
    """Success rising linearly from 0 to 1 at step ``until``, then 1 (knots on STEPS)."""
    return np.minimum(STEPS / until, 1.0)


def test_integrals_of_piecewise_linear_curves_are_exact():
    assert success_integral(STEPS, np.full(STEPS.size, 0.3)) == pytest.approx(0.3 * T)
    assert success_integral(STEPS, ramp(T)) == pytest.approx(0.5 * T)
    # Ramp to 1 over the first half: triangle T/4, then the rectangle T/2.
    assert success_integral(STEPS, ramp(T / 2)) == pytest.approx(0.75 * T)


def test_integral_of_a_smooth_curve_converges():
    steps = np.linspace(0, T, 2001)
    curve = np.sin(np.pi * steps / (2 * T))  # exact integral 2T/pi
    assert success_integral(steps, curve) == pytest.approx(2 * T / np.pi, rel=1e-6)


def test_improvement_is_difference_of_areas_over_t_times_pmax():
    f = fewshot_improvement(STEPS, ramp(T), ramp(T / 2), task_steps=T)
    assert f == pytest.approx(0.25)
    # The normaliser is the task's budget T x P_max, not the curves' span.
    short = STEPS[STEPS <= T / 2]
    f_short = fewshot_improvement(short, np.zeros(short.size), np.ones(short.size), T)
    assert f_short == pytest.approx(0.5)
    # P_max scales the normaliser.
    doubled = fewshot_improvement(STEPS, ramp(T), 2 * ramp(T / 2), task_steps=T, p_max=2.0)
    assert doubled == pytest.approx((1.5 - 0.5) / 2)


def test_later_minus_earlier():
    slow, fast = ramp(T), ramp(T / 5)
    assert fewshot_improvement(STEPS, slow, fast, T) > 0
    assert fewshot_improvement(STEPS, fast, slow, T) == pytest.approx(
        -fewshot_improvement(STEPS, slow, fast, T)
    )


def test_improvements_add_up_over_loops():
    # With a loop-independent normaliser, f(1->3) = f(1->2) + f(2->3), as Extended Data
    # Table 2 of the paper shows within rounding (reach: 19.63 + 3.08 = 22.71).
    loops = np.stack([ramp(T), ramp(T / 2), ramp(T / 5)])
    f = fewshot_improvement_matrix(STEPS, loops, task_steps=T)
    assert f.shape == (3, 3)
    np.testing.assert_allclose(np.diag(f), 0)
    np.testing.assert_allclose(f, -f.T)
    assert f[0, 1] == pytest.approx(0.25)
    assert f[1, 2] == pytest.approx(0.9 - 0.75)
    assert f[0, 2] == pytest.approx(f[0, 1] + f[1, 2])


def test_leading_axes_for_tasks_and_seeds():
    rng = np.random.default_rng(0)
    earlier = rng.uniform(size=(5, 3, STEPS.size))
    later = rng.uniform(size=(5, 3, STEPS.size))
    f = fewshot_improvement(STEPS, earlier, later, T)
    assert f.shape == (5, 3)
    assert f[2, 1] == pytest.approx(fewshot_improvement(STEPS, earlier[2, 1], later[2, 1], T))
    matrix = fewshot_improvement_matrix(STEPS, np.stack([earlier, later]), T)
    assert matrix.shape == (2, 2, 5, 3)
    np.testing.assert_allclose(matrix[0, 1], f)


def test_bounds():
    rng = np.random.default_rng(1)
    steps = np.sort(rng.choice(np.arange(T + 1), size=30, replace=False)).astype(float)
    f = fewshot_improvement(steps, rng.uniform(size=(500, 30)), rng.uniform(size=(500, 30)), T)
    assert np.all((f >= -1) & (f <= 1))
    assert fewshot_improvement(STEPS, np.zeros(11), np.ones(11), T) == pytest.approx(1.0)
    assert fewshot_improvement(STEPS, np.ones(11), np.zeros(11), T) == pytest.approx(-1.0)


def test_bad_input():
    with pytest.raises(LegionError, match="steps within one task"):
        fewshot_improvement(STEPS + T, ramp(T), ramp(T), T)
    with pytest.raises(LegionError, match=r"later: value 1.05 at index \(7,\) is outside \[0, 1\]"):
        fewshot_improvement(STEPS, ramp(T), 1.5 * ramp(T), T)
    with pytest.raises(LegionError, match="strictly increasing"):
        fewshot_improvement(STEPS[::-1], ramp(T), ramp(T), T)
    with pytest.raises(LegionError, match="to match the steps"):
        fewshot_improvement(STEPS, ramp(T)[:-1], ramp(T)[:-1], T)
    with pytest.raises(LegionError, match="task_steps must be a positive"):
        fewshot_improvement(STEPS, ramp(T), ramp(T), 0)
    with pytest.raises(LegionError, match="two points"):
        success_integral([0.0], [1.0])


def test_visit_curves_cut_each_visit_out_of_the_evaluations():
    from legion.metrics import loop_improvements, visit_curves

    # stream a, b looped twice, 10 steps per task, evaluations every 5 steps
    trained = ["a", "a", "b", "b", "a", "a", "b", "b"]
    loop_of = [0, 0, 0, 0, 1, 1, 1, 1]
    steps = [5, 10, 15, 20, 25, 30, 35, 40]
    into = [5, 10, 5, 10, 5, 10, 5, 10]
    success_a = [0.2, 0.6, 0.5, 0.4, 0.8, 1.0, 1.0, 1.0]
    curves = visit_curves(steps, into, loop_of, trained, success_a, "a", 2)
    np.testing.assert_array_equal(curves[0][0], [0, 5, 10])
    np.testing.assert_array_equal(curves[0][1], [0.0, 0.2, 0.6])  # nothing before: 0.0
    np.testing.assert_array_equal(curves[1][1], [0.4, 0.8, 1.0])  # step 20 opens loop 2
    f = loop_improvements(curves, task_steps=10)
    # trapezoids: loop 1 (0.1 + 0.4) * 5 = 2.5, loop 2 (0.6 + 0.9) * 5 = 7.5 -> 5 / 10
    assert f == {(0, 1): pytest.approx(0.5)}
    assert visit_curves(steps, into, loop_of, trained, success_a, "c", 2)[1][0].size == 0


def test_loop_improvements_leave_out_loops_evaluated_at_different_steps():
    from legion.metrics import loop_improvements

    curves = [([0, 5, 10], [0, 0.5, 1]), ([0, 4, 10], [0, 1, 1]), ([0, 5, 10], [1, 1, 1])]
    assert set(loop_improvements(curves, task_steps=10)) == {(0, 2)}


def test_visit_curves_reject_evaluations_of_different_lengths():
    from legion.metrics import visit_curves

    with pytest.raises(LegionError, match="one entry per evaluation"):
        visit_curves([5, 10], [5], [0, 0], ["a", "a"], [0.1, 0.2], "a", 1)
