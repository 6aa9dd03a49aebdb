"""Checks shared by the metric functions: every problem with input raises LegionError."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from legion.errors import LegionError

FloatArray = NDArray[np.float64]


def as_float_array(values: ArrayLike, what: str) -> FloatArray:
    """``values`` as a float array; non-numeric input raises LegionError naming ``what``."""
    try:
        array = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as err:
        raise LegionError(f"{what}: not an array of numbers ({err})") from None
    return array


def check_finite(array: FloatArray, what: str) -> None:
    """Raise if ``array`` holds NaN or infinity."""
    if not np.all(np.isfinite(array)):
        bad = np.argwhere(~np.isfinite(array))[0]
        raise LegionError(f"{what}: non-finite value at index {tuple(int(i) for i in bad)}")


def check_range(array: FloatArray, what: str, low: float = 0.0, high: float = 1.0) -> None:
    """Raise if ``array`` is not finite or has values outside ``[low, high]``."""
    check_finite(array, what)
    outside = (array < low) | (array > high)
    if np.any(outside):
        index = np.argwhere(outside)[0]
        value = array[tuple(index)]
        raise LegionError(
            f"{what}: value {value:g} at index {tuple(int(i) for i in index)} "
            f"is outside [{low:g}, {high:g}]"
        )


def check_steps(steps: ArrayLike, what: str = "steps", strict: bool = True) -> FloatArray:
    """A 1-D, finite, strictly increasing (``strict=False``: non-decreasing) array of steps."""
    array = as_float_array(steps, what)
    if array.ndim != 1:
        raise LegionError(f"{what}: expected a 1-D array, got shape {array.shape}")
    check_finite(array, what)
    if not strict:
        if np.any(np.diff(array) < 0):
            raise LegionError(f"{what}: the records' steps must not decrease")
        return array
    if array.size and np.any(np.diff(array) <= 0):
        index = int(np.argmax(np.diff(array) <= 0)) + 1
        raise LegionError(
            f"{what}: steps must be strictly increasing; "
            f"step {array[index]:g} at index {index} follows {array[index - 1]:g}"
        )
    return array


def check_positive(value: float, what: str) -> float:
    """``value`` as a float, raising unless it is finite and > 0."""
    number = float(value)
    if not np.isfinite(number) or number <= 0:
        raise LegionError(f"{what} must be a positive number, got {value!r}")
    return number


def check_window(window: int) -> int:
    """A window size of at least one evaluation."""
    if int(window) != window or window < 1:
        raise LegionError(f"window must be a positive integer, got {window!r}")
    return int(window)


def mean_last_axis(array: FloatArray) -> FloatArray | float:
    """Mean over the last axis; NaN (without a warning) where that axis is empty."""
    empty = array.shape[-1] == 0
    return scalar_or_array(np.full(array.shape[:-1], np.nan) if empty else array.mean(axis=-1))


def scalar_or_array(array: FloatArray | float) -> FloatArray | float:
    """A Python float for 0-d results, the array otherwise."""
    array = np.asarray(array, dtype=float)
    return float(array) if array.ndim == 0 else array


def json_number(value: float) -> float | None:
    """``None`` for NaN; otherwise the float, rounded to 12 decimals to drop float noise."""
    number = float(value)
    if math.isnan(number):
        return None
    return round(number, 12) + 0.0
