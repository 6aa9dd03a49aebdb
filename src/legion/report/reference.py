"""The authors' published average-success curve, shipped with the package.

``data/legion_crl_eval_meanstd.csv`` comes from the authors' repository; its source,
commit and checksum are in ``data/PROVENANCE.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np

__all__ = ["PUBLISHED_FILE", "PublishedCurve", "published_curve"]

#: The shipped file (a resource of ``legion.report``).
PUBLISHED_FILE = "data/legion_crl_eval_meanstd.csv"


@dataclass(frozen=True)
class PublishedCurve:
    """The published LEGION curve on the easy-to-hard stream.

    ``steps`` are global env steps, ``mean``/``std`` the average success over the ten
    tasks (three seeds, population std); ``steps_per_task`` is the authors' Δ.
    """

    steps: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    steps_per_task: int = 1_000_000
    n_tasks: int = 10
    n_seeds: int = 3
    label: str = "authors' LEGION (easy-to-hard, 10 tasks × 1M steps, 3 seeds)"

    @property
    def progress(self) -> np.ndarray:
        """Tasks trained so far, ``step / Δ`` (in [0, 10])."""
        return self.steps / self.steps_per_task


def published_curve() -> PublishedCurve:
    """Read the shipped published curve."""
    text = resources.files("legion.report").joinpath(PUBLISHED_FILE).read_text()
    rows = [line.split(",") for line in text.splitlines()[1:] if line.strip()]
    data = np.array(rows, dtype=float)
    return PublishedCurve(steps=data[:, 0], mean=data[:, 1], std=data[:, 2])
