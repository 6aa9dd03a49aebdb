"""Statistics across seeds: rliable's aggregates and the paired bootstrap."""

import numpy as np
import pytest
from scipy import stats

from legion.errors import LegionError
from legion.metrics import (
    improvement_probability,
    interquartile_mean,
    interval_estimates,
    paired_difference,
    probability_of_improvement,
)

SCORES = np.array(
    [
        [1.0, 0.9, 0.2, 0.0],
        [0.8, 1.0, 0.4, 0.1],
        [0.6, 0.7, 0.3, 0.0],
        [1.0, 0.95, 0.5, 0.2],
        [0.9, 0.85, 0.1, 0.05],
    ]
)


def test_interval_estimates_are_rliables_on_a_fixed_input():
    from rliable import library, metrics

    est = interval_estimates({"a": SCORES}, reps=500, seed=3)["a"]
    # point estimates by hand: the mean of everything, the 25 %-trimmed mean of everything
    assert est["mean"].value == pytest.approx(SCORES.mean())
    assert est["iqm"].value == pytest.approx(stats.trim_mean(SCORES.reshape(-1), 0.25))
    # intervals: rliable's own call, its (global) generator seeded the same way
    np.random.seed(3)  # noqa: NPY002
    _, ci = library.get_interval_estimates(
        {"a": SCORES},
        lambda x: np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)]),
        reps=500,
        random_state=np.random.RandomState(3),
    )
    assert (est["mean"].ci_low, est["mean"].ci_high) == pytest.approx(tuple(ci["a"][:, 0]))
    assert (est["iqm"].ci_low, est["iqm"].ci_high) == pytest.approx(tuple(ci["a"][:, 1]))
    assert est["mean"].ci_low < est["mean"].value < est["mean"].ci_high
    # seeded: the same call gives the same interval
    state = np.random.get_state()  # noqa: NPY002
    again = interval_estimates({"a": SCORES}, reps=500, seed=3)["a"]
    assert again["mean"] == est["mean"]
    # and the caller's global generator is left as it was
    np.testing.assert_array_equal(np.random.get_state()[1], state[1])  # noqa: NPY002


def test_probability_of_improvement_of_a_dominating_method_is_one():
    better = SCORES + 2.0
    est = probability_of_improvement(better, SCORES, reps=200)
    assert est.value == pytest.approx(1.0)
    same = probability_of_improvement(SCORES, SCORES, reps=200)
    assert same.value == pytest.approx(0.5)


def test_the_interquartile_mean_is_rliables_value():
    from rliable import metrics

    rng = np.random.default_rng(1)
    for shape in ((5, 4), (3, 1), (1, 1), (7, 3)):
        x = rng.integers(0, 11, shape) / 10
        assert interquartile_mean(x) == metrics.aggregate_iqm(x)
    # by hand: of 8 scores the two lowest and two highest are cut
    assert interquartile_mean(np.array([[0.0, 9.0], [1.0, 8.0], [2.0, 3.0], [4.0, 5.0]])) == 3.5


def test_the_probability_of_improvement_is_rliables_value_with_ties_and_unequal_runs():
    from rliable import library, metrics

    rng = np.random.default_rng(0)
    for runs_x, runs_y, tasks in ((5, 5, 4), (3, 7, 1), (1, 2, 6)):
        # success rates in tenths: ties between runs and between methods are common
        x = rng.integers(0, 11, (runs_x, tasks)) / 10
        y = rng.integers(0, 11, (runs_y, tasks)) / 10
        assert improvement_probability(x, y) == metrics.probability_of_improvement(x, y)
    # by hand: task 0 wins 2 of 4 pairs and ties 1, task 1 ties 2 and wins 1
    x, y = np.array([[1.0, 0.5], [0.5, 1.0]]), np.array([[0.0, 0.5], [1.0, 1.0]])
    assert improvement_probability(x, y) == (2.5 / 4 + 2 / 4) / 2
    # integer scores are compared as numbers (no unsigned wrap-around); tasks must match
    assert improvement_probability(np.uint8([[0], [1]]), np.uint8([[1], [1]])) == 0.25
    with pytest.raises(LegionError, match="same tasks"):
        improvement_probability(np.ones((2, 3)), np.ones((2, 2)))
    # and the interval is rliable's own bootstrap of rliable's own metric
    est = probability_of_improvement(SCORES + 0.05, SCORES[::-1], reps=300, seed=4)
    np.random.seed(4)  # noqa: NPY002
    points, ci = library.get_interval_estimates(
        {"pair": [SCORES + 0.05, SCORES[::-1]]},
        lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
        reps=300,
        random_state=np.random.RandomState(4),
    )
    assert (est.value, est.ci_low, est.ci_high) == (
        points["pair"][0],
        ci["pair"][0, 0],
        ci["pair"][1, 0],
    )


def test_paired_bootstrap_matches_the_hand_computed_distribution():
    # two pairs, differences 0.2 and 0.4: resampled means are 0.2, 0.3, 0.4 with
    # probabilities 1/4, 1/2, 1/4, so the 95 % interval is [0.2, 0.4] around the mean 0.3
    d = paired_difference([0.7, 0.9], [0.5, 0.5], reps=4000, seed=1)
    assert d.value == pytest.approx(0.3)
    assert (d.ci_low, d.ci_high) == pytest.approx((0.2, 0.4))
    assert d.n_pairs == 2 and not d.inside_noise
    # three pairs, differences 0, 0, 1: the mean of three draws is 1 with probability
    # 1/27 > 2.5 % and 0 with probability 8/27, so the interval is [0, 1]: inside the noise
    d = paired_difference([1.0, 0.5, 1.0], [1.0, 0.5, 0.0], reps=4000, seed=1)
    assert d.value == pytest.approx(1 / 3)
    assert (d.ci_low, d.ci_high) == pytest.approx((0.0, 1.0))
    assert d.inside_noise


def test_pairing_removes_what_the_seeds_share():
    # seed effects much larger than the method effect: unpaired the difference would be
    # noise; paired it is exactly +0.05 in every seed, a zero-width interval
    seed_effect = np.array([0.1, 0.5, 0.9, 0.3, 0.7])
    d = paired_difference(seed_effect + 0.05, seed_effect)
    assert d.value == pytest.approx(0.05)
    assert d.ci_low == pytest.approx(0.05) and d.ci_high == pytest.approx(0.05)


def test_bad_inputs_are_named():
    with pytest.raises(LegionError, match="same number of values"):
        paired_difference([1.0, 2.0], [1.0])
    with pytest.raises(LegionError, match="finite"):
        interval_estimates({"a": [[np.nan, 1.0]]})
    with pytest.raises(LegionError, match="same tasks"):
        probability_of_improvement(np.ones((2, 3)), np.ones((2, 2)))
