"""Statistics that compare methods across seeds: rliable's aggregates and paired differences.

Three seeds of 0/1 outcomes say little; these functions say how little.

* :func:`interval_estimates` — the mean and the interquartile mean (IQM) of a
  ``(runs, tasks)`` score matrix with stratified-bootstrap 95 % confidence intervals, from
  `rliable <https://github.com/google-research/rliable>`_ (Agarwal et al., "Deep RL at the
  edge of the statistical precipice", NeurIPS 2021), the field's library for this;
* :func:`probability_of_improvement` — P(X > Y), rliable's Mann–Whitney-based probability
  that a run of X beats a run of Y on a task, averaged over tasks, with its bootstrap interval;
* :func:`paired_difference` — where two methods share training seeds and evaluation layouts,
  the mean over seeds of the per-seed difference with a percentile-bootstrap interval that
  resamples the *pairs* (both members of a pair are drawn together, so what the seed shares —
  layouts, networks' initialisation, replay draws — cancels). A difference whose interval
  holds 0 is inside the noise.

Everything is seeded (``seed``), so a report rebuilt from the same summaries prints the same
intervals. rliable 1.2.0 draws its stratified resampling indices from NumPy's *global*
generator (``np.random.choice`` in ``StratifiedBootstrap.update_indices``) whatever
``random_state`` says, so the calls here seed that generator for their duration and restore
its state afterwards. rliable is imported on first use (it pulls in pandas and scipy).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from legion.errors import LegionError
from legion.metrics._validate import as_float_array, json_number
from legion.metrics.aggregate import DEFAULT_REPS

__all__ = [
    "Estimate",
    "PairedDifference",
    "improvement_probability",
    "interquartile_mean",
    "interval_estimates",
    "paired_difference",
    "probability_of_improvement",
]


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval."""

    value: float
    ci_low: float
    ci_high: float
    confidence: float = 0.95

    def contains(self, x: float) -> bool:
        return bool(self.ci_low <= x <= self.ci_high)

    def to_dict(self) -> dict[str, Any]:
        return {
            "value": json_number(self.value),
            "ci_low": json_number(self.ci_low),
            "ci_high": json_number(self.ci_high),
            "confidence": self.confidence,
        }


@dataclass(frozen=True)
class PairedDifference(Estimate):
    """Mean over shared seeds of ``x - y`` and its paired-bootstrap interval."""

    n_pairs: int = 0

    @property
    def inside_noise(self) -> bool:
        """True where the interval holds 0: the data cannot tell the two apart."""
        return self.contains(0.0)

    def to_dict(self) -> dict[str, Any]:
        return {**super().to_dict(), "n_pairs": self.n_pairs, "inside_noise": self.inside_noise}


def _scores(values: ArrayLike, name: str) -> np.ndarray:
    data = as_float_array(values, name)
    if data.ndim == 1:
        data = data[:, None]
    if data.ndim != 2 or data.shape[0] < 1 or data.shape[1] < 1:
        raise LegionError(f"{name}: expected scores of shape (runs, tasks), got {data.shape}")
    if not np.isfinite(data).all():
        raise LegionError(f"{name}: scores must be finite (a missing run has no row)")
    return data


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[np.random.RandomState]:
    """NumPy's global generator seeded with ``seed`` inside the block, restored after; also
    quiets arch's deprecation warning about the ``random_state`` that rliable passes."""
    saved = np.random.get_state()  # noqa: NPY002 (rliable draws from the global generator)
    np.random.seed(seed)  # noqa: NPY002
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="random_state is deprecated")
            yield np.random.RandomState(seed)
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as err:  # a dependency; say what is missing
        raise LegionError(f"rliable is needed for these statistics: {err}") from None
    return library, metrics


def _estimates(library, data: dict, func, reps: int, confidence: float, seed: int):
    """rliable's ``get_interval_estimates`` (percentile method), seeded (:func:`_seeded`)."""
    with _seeded(seed) as state:
        return library.get_interval_estimates(
            data, func, reps=int(reps), confidence_interval_size=confidence, random_state=state
        )


def interval_estimates(
    scores: Mapping[str, ArrayLike],
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, Estimate]]:
    """Mean and IQM of each method's ``(runs, tasks)`` scores with stratified-bootstrap
    intervals (rliable's ``get_interval_estimates``, percentile method; runs are resampled
    within each task). Returns ``{method: {"mean": Estimate, "iqm": Estimate}}``."""
    library, metrics = _rliable()
    data = {k: _scores(v, f"scores[{k!r}]") for k, v in scores.items()}
    if not data:
        raise LegionError("no scores given")

    def aggregate(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_mean(x), interquartile_mean(x)])

    points, intervals = _estimates(library, data, aggregate, reps, confidence, seed)
    out = {}
    for k in data:
        p, ci = points[k], intervals[k]
        out[k] = {
            name: Estimate(float(p[i]), float(ci[0, i]), float(ci[1, i]), confidence)
            for i, name in enumerate(("mean", "iqm"))
        }
    return out


def interquartile_mean(scores: np.ndarray) -> float:
    """The interquartile mean (IQM) of all runs × tasks scores: the mean of what is left
    after a quarter of the scores, ``int(0.25 · n)``, is cut from each end.

    The value of rliable's ``metrics.aggregate_iqm`` (``scipy.stats.trim_mean`` at 0.25),
    computed the same way (a partition, then the mean of the middle) without scipy's
    per-call argument handling, which dominates inside a bootstrap; the tests hold the two
    equal."""
    flat = np.ravel(scores)
    low = int(0.25 * flat.size)
    high = flat.size - low
    return float(np.mean(np.partition(flat, (low, high - 1))[low:high]))


def improvement_probability(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) of two ``(runs, tasks)`` score matrices: on each task, the share of the
    (run of X, run of Y) pairs where X scores higher, ties counting one half (the
    Mann–Whitney U statistic over ``runs_x · runs_y``), averaged over tasks.

    The value of rliable's ``metrics.probability_of_improvement`` (Agarwal et al. 2021),
    which computes it task by task through ``scipy.stats.mannwhitneyu``; this counts the
    pairs at once, about a hundred times faster inside a bootstrap of thousands of
    resamples, and the tests hold it equal to rliable's on matrices with ties."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise LegionError(
            f"expected (runs, tasks) scores of the same tasks, got {x.shape}, {y.shape}"
        )
    diff = x[:, None, :] - y[None, :, :]  # (runs_x, runs_y, tasks)
    wins = (diff > 0).sum(axis=(0, 1)) + 0.5 * (diff == 0).sum(axis=(0, 1))
    return float(np.mean(wins / (x.shape[0] * y.shape[0])))


def probability_of_improvement(
    x: ArrayLike,
    y: ArrayLike,
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> Estimate:
    """P(X > Y) of two methods' ``(runs, tasks)`` scores (rliable's
    ``probability_of_improvement``, computed by :func:`improvement_probability`) with its
    stratified-bootstrap interval."""
    library, _ = _rliable()
    sx, sy = _scores(x, "x"), _scores(y, "y")
    if sx.shape[1] != sy.shape[1]:
        raise LegionError(f"x and y must score the same tasks, got {sx.shape[1]} and {sy.shape[1]}")
    points, intervals = _estimates(
        library,
        {"pair": [sx, sy]},
        lambda a, b: np.array([improvement_probability(a, b)]),
        reps,
        confidence,
        seed,
    )
    ci = intervals["pair"]
    return Estimate(float(points["pair"][0]), float(ci[0, 0]), float(ci[1, 0]), confidence)


def paired_difference(
    x: ArrayLike,
    y: ArrayLike,
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> PairedDifference:
    """Mean of ``x[i] - y[i]`` over pairs ``i`` (per-seed values of two methods on shared
    seeds) and its percentile-bootstrap interval: ``reps`` resamples of the pairs with
    replacement, each giving the mean difference; the interval is their ``(1 ± confidence)/2``
    quantiles. One pair gives a zero-width interval at the difference."""
    dx = as_float_array(x, "x").reshape(-1)
    dy = as_float_array(y, "y").reshape(-1)
    if dx.shape != dy.shape or dx.size == 0:
        raise LegionError(
            f"a paired comparison needs the same number of values on both sides, got "
            f"{dx.size} and {dy.size}"
        )
    if not 0.0 < confidence < 1.0:
        raise LegionError(f"confidence must be in (0, 1), got {confidence!r}")
    d = dx - dy
    if not np.isfinite(d).all():
        raise LegionError("a paired comparison needs finite values on both sides")
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, d.size, size=(int(reps), d.size))
    means = d[picks].mean(axis=1)
    alpha = (1.0 - confidence) / 2
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return PairedDifference(
        float(d.mean()), float(low), float(high), float(confidence), n_pairs=int(d.size)
    )
