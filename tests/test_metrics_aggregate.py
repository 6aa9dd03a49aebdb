"""Aggregation over seeds: mean, std, percentile bootstrap interval."""

import numpy as np
import pytest

from legion.errors import LegionError
from legion.metrics import aggregate_seeds, forward_transfer, mean_forward_transfer


def test_mean_and_std_over_seeds():
    values = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    summary = aggregate_seeds(values)
    assert summary.mean == pytest.approx(0.3)
    assert summary.std == pytest.approx(np.std(values, ddof=1))
    assert aggregate_seeds(values, ddof=0).std == pytest.approx(np.std(values))
    assert summary.n_seeds == 5
    assert summary.ci_low <= summary.mean <= summary.ci_high
    assert values.min() <= summary.ci_low and summary.ci_high <= values.max()


def test_bootstrap_is_deterministic_and_seeded():
    rng = np.random.default_rng(0)
    values = rng.uniform(size=(7, 4))
    first = aggregate_seeds(values, seed=3)
    again = aggregate_seeds(values, seed=3)
    other = aggregate_seeds(values, seed=4)
    np.testing.assert_array_equal(first.ci_low, again.ci_low)
    np.testing.assert_array_equal(first.ci_high, again.ci_high)
    assert not np.array_equal(first.ci_low, other.ci_low)


def test_interval_matches_normal_theory_for_many_seeds():
    rng = np.random.default_rng(1)
    values = rng.normal(loc=0.5, scale=0.1, size=400)
    summary = aggregate_seeds(values, confidence=0.95, n_bootstrap=4000)
    half_width = 1.96 * values.std(ddof=1) / np.sqrt(values.size)
    assert summary.ci_high - summary.ci_low == pytest.approx(2 * half_width, rel=0.1)
    wider = aggregate_seeds(values, confidence=0.99, n_bootstrap=4000)
    assert wider.ci_high - wider.ci_low > summary.ci_high - summary.ci_low


def test_nan_entries_are_left_out():
    # Forward transfer per task for three seeds: the first task is NA in every seed.
    rng = np.random.default_rng(2)
    matrices = rng.uniform(size=(3, 5, 5))
    per_seed = forward_transfer(matrices)
    summary = aggregate_seeds(per_seed)
    assert np.isnan(summary.mean[0]) and np.isnan(summary.ci_low[0])
    np.testing.assert_array_equal(summary.n_seeds, [0, 3, 3, 3, 3])
    np.testing.assert_allclose(summary.mean[1:], per_seed[:, 1:].mean(axis=0))
    overall = aggregate_seeds(mean_forward_transfer(matrices))
    assert overall.mean == pytest.approx(np.mean(mean_forward_transfer(matrices)))
    # A seed missing one entry only: that entry averages the other seeds.
    partial = np.array([[1.0, 0.2], [np.nan, 0.4], [0.0, 0.6]])
    summary = aggregate_seeds(partial)
    np.testing.assert_allclose(summary.mean, [0.5, 0.4])
    np.testing.assert_array_equal(summary.n_seeds, [2, 3])
    assert 0.0 <= summary.ci_low[0] <= summary.ci_high[0] <= 1.0


def test_single_seed():
    summary = aggregate_seeds([0.7])
    assert summary.mean == pytest.approx(0.7)
    assert np.isnan(summary.std)
    assert summary.ci_low == pytest.approx(0.7) and summary.ci_high == pytest.approx(0.7)


def test_shapes_are_kept():
    values = np.random.default_rng(5).uniform(size=(4, 3, 2))
    summary = aggregate_seeds(values)
    for field in (summary.mean, summary.std, summary.ci_low, summary.ci_high):
        assert np.shape(field) == (3, 2)
    document = summary.to_dict()
    assert len(document["mean"]) == 3 and len(document["mean"][0]) == 2


def test_scaled_to_percent():
    summary = aggregate_seeds([0.1, 0.2, 0.3])
    percent = summary.scaled(100)
    assert percent.mean == pytest.approx(20.0)
    assert percent.ci_low == pytest.approx(100 * summary.ci_low)
    flipped = summary.scaled(-1)
    assert flipped.ci_low == pytest.approx(-summary.ci_high)


def test_bad_input():
    with pytest.raises(LegionError, match="scalar"):
        aggregate_seeds(0.5)
    with pytest.raises(LegionError, match="infinite"):
        aggregate_seeds([0.5, np.inf])
    with pytest.raises(LegionError, match="confidence"):
        aggregate_seeds([0.5, 0.6], confidence=1.5)
    with pytest.raises(LegionError, match="n_bootstrap"):
        aggregate_seeds([0.5, 0.6], n_bootstrap=0)
