"""Aggregation of a metric over seeds: mean, standard deviation and a bootstrap interval."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from legion.errors import LegionError
from legion.metrics._validate import FloatArray, as_float_array, json_number, scalar_or_array

__all__ = ["SeedSummary", "aggregate_seeds"]

#: Bootstrap resamples of every interval the project reports (seeded, so a rebuilt table is
#: identical). rliable's default is 50,000; 2,000 keeps a report of many methods fast while
#: its 95 % interval ends move by about 0.01 between bootstrap seeds.
DEFAULT_REPS = 2_000

#: Cap on the number of bootstrap means held in memory at once.
_CHUNK_VALUES = 4_000_000


@dataclass(frozen=True)
class SeedSummary:
    """Mean, standard deviation and percentile-bootstrap interval of per-seed values.

    Fields are floats for a single metric, arrays (the shape of one seed's values) for
    per-task or per-step metrics. ``n_seeds`` counts the seeds with a value (NaN entries
    are skipped); where it is 0 every statistic is NaN, where it is 1 the standard
    deviation is NaN and the interval collapses to the value.
    """

    mean: FloatArray | float
    std: FloatArray | float
    ci_low: FloatArray | float
    ci_high: FloatArray | float
    n_seeds: np.ndarray | int
    confidence: float

    def scaled(self, factor: float) -> SeedSummary:
        """The same summary for the values times ``factor`` (e.g. 100 for percentages)."""
        low = np.multiply(self.ci_low, factor)
        high = np.multiply(self.ci_high, factor)
        return SeedSummary(
            mean=scalar_or_array(np.multiply(self.mean, factor)),
            std=scalar_or_array(np.multiply(self.std, abs(factor))),
            ci_low=scalar_or_array(np.minimum(low, high)),
            ci_high=scalar_or_array(np.maximum(low, high)),
            n_seeds=self.n_seeds,
            confidence=self.confidence,
        )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (nested lists for arrays, ``None`` for NaN)."""

        def convert(value: FloatArray | float) -> Any:
            array = np.asarray(value, dtype=float)
            if array.ndim == 0:
                return json_number(float(array))
            return [convert(item) for item in array]

        return {
            "mean": convert(self.mean),
            "std": convert(self.std),
            "ci_low": convert(self.ci_low),
            "ci_high": convert(self.ci_high),
            "n_seeds": np.asarray(self.n_seeds).tolist(),
            "confidence": self.confidence,
        }


def aggregate_seeds(
    values: ArrayLike,
    confidence: float = 0.95,
    n_bootstrap: int = DEFAULT_REPS,
    seed: int = 0,
    ddof: int = 1,
) -> SeedSummary:
    """Aggregate per-seed values (axis 0 = seeds) into mean, std and a bootstrap interval.

    ``values`` has shape ``(n_seeds, ...)``; NaN marks a missing entry (for example the
    NA forward transfer of the first task) and is left out of every statistic of that
    entry. The interval is the percentile bootstrap of the mean: seeds are resampled with
    replacement ``n_bootstrap`` times and the ``(1 ± confidence)/2`` quantiles of the
    resampled means are reported. ``seed`` seeds a ``numpy.random.Generator``, so the
    result is deterministic. ``ddof=1`` gives the sample standard deviation.
    """
    data = as_float_array(values, "values")
    if data.ndim == 0:
        raise LegionError("values: expected per-seed values with seeds on axis 0, got a scalar")
    if np.any(np.isinf(data)):
        raise LegionError("values: infinite value; use NaN for a missing entry")
    if not 0.0 < confidence < 1.0:
        raise LegionError(f"confidence must be in (0, 1), got {confidence!r}")
    if int(n_bootstrap) != n_bootstrap or n_bootstrap < 1:
        raise LegionError(f"n_bootstrap must be a positive integer, got {n_bootstrap!r}")
    if ddof < 0:
        raise LegionError(f"ddof must be >= 0, got {ddof!r}")

    shape = data.shape[1:]
    flat = data.reshape(data.shape[0], -1)
    present = np.isfinite(flat)
    count = present.sum(axis=0)
    filled = np.where(present, flat, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, filled.sum(axis=0) / np.maximum(count, 1), np.nan)
        squares = np.where(present, (flat - mean) ** 2, 0.0).sum(axis=0)
        std = np.where(count - ddof > 0, np.sqrt(squares / np.maximum(count - ddof, 1)), np.nan)
    low, high = _bootstrap_interval(flat, present, confidence, int(n_bootstrap), seed)

    def shaped(array: FloatArray) -> FloatArray | float:
        return scalar_or_array(np.asarray(array, dtype=float).reshape(shape))

    return SeedSummary(
        mean=shaped(mean),
        std=shaped(std),
        ci_low=shaped(low),
        ci_high=shaped(high),
        n_seeds=int(count[0]) if shape == () else count.reshape(shape),
        confidence=float(confidence),
    )


def _bootstrap_interval(
    flat: FloatArray, present: np.ndarray, confidence: float, n_bootstrap: int, seed: int
) -> tuple[FloatArray, FloatArray]:
    """Percentile interval of resampled means, column by column of ``flat`` (seeds x entries).

    Entries with the same set of present seeds share their resamples, which keeps the
    computation vectorised; groups are visited in a fixed order, so the result depends only
    on the data and ``seed``.
    """
    rng = np.random.default_rng(seed)
    n_entries = flat.shape[1]
    low = np.full(n_entries, np.nan)
    high = np.full(n_entries, np.nan)
    if n_entries == 0:
        return low, high
    tail = (1.0 - confidence) / 2.0
    patterns, groups = np.unique(present.T, axis=0, return_inverse=True)
    for group, pattern in enumerate(patterns):
        k = int(pattern.sum())
        if k == 0:
            continue
        columns = np.flatnonzero(groups.reshape(-1) == group)
        sample = flat[pattern][:, columns]
        weights = rng.multinomial(k, np.full(k, 1.0 / k), size=n_bootstrap) / k
        step = max(1, _CHUNK_VALUES // n_bootstrap)
        for start in range(0, columns.size, step):
            means = weights @ sample[:, start : start + step]
            bounds = np.quantile(means, [tail, 1.0 - tail], axis=0)
            low[columns[start : start + step]] = bounds[0]
            high[columns[start : start + step]] = bounds[1]
    return low, high
