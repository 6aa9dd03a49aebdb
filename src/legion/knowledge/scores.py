"""Agreement between a clustering and reference labels: purity and adjusted Rand index."""

from __future__ import annotations

import numpy as np


def _contingency(labels_true: np.ndarray, labels_pred: np.ndarray) -> np.ndarray:
    a = np.asarray(labels_true).reshape(-1)
    b = np.asarray(labels_pred).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"{a.shape[0]} reference labels for {b.shape[0]} predictions")
    _, ia = np.unique(a, return_inverse=True)
    _, ib = np.unique(b, return_inverse=True)
    table = np.zeros((ia.max() + 1, ib.max() + 1), dtype=np.int64)
    np.add.at(table, (ia, ib), 1)
    return table


def adjusted_rand_index(labels_true: np.ndarray, labels_pred: np.ndarray) -> float:
    """Adjusted Rand index (Hubert & Arabie): 1 for identical partitions, ≈ 0 for chance."""
    table = _contingency(labels_true, labels_pred)
    n = table.sum()

    def pairs(x: np.ndarray) -> float:
        x = x.astype(np.float64)
        return float((x * (x - 1) / 2).sum())

    sum_cells = pairs(table)
    sum_rows = pairs(table.sum(1))
    sum_cols = pairs(table.sum(0))
    total = n * (n - 1) / 2
    expected = sum_rows * sum_cols / total if total else 0.0
    top = 0.5 * (sum_rows + sum_cols)
    if top == expected:
        return 1.0
    return float((sum_cells - expected) / (top - expected))


def purity(labels_true: np.ndarray, labels_pred: np.ndarray) -> float:
    """Fraction of points whose cluster's most common reference label is their own."""
    table = _contingency(labels_true, labels_pred)
    return float(table.max(0).sum() / table.sum())
