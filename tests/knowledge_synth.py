"""Synthetic latents for the knowledge-space tests: Gaussian clusters with known parameters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mixture:
    X: np.ndarray
    labels: np.ndarray
    centers: np.ndarray
    stds: np.ndarray

    def oracle(self) -> np.ndarray:
        """Bayes-optimal labels under the true parameters (equal weights)."""
        z = (self.X[:, None, :] - self.centers[None]) / self.stds[None]
        loglik = -0.5 * (z**2).sum(2) - np.log(self.stds).sum(1)[None]
        return loglik.argmax(1)


def centers_apart(k: int, dim: int, min_dist: float, rng: np.random.Generator) -> np.ndarray:
    """``k`` centers, pairwise at least ``min_dist`` apart, uniform in a box."""
    side = min_dist * max(1.0, k ** (1.0 / dim)) * 1.5
    while True:
        centers: list[np.ndarray] = []
        for _ in range(200 * k):
            c = rng.uniform(0.0, side, size=dim)
            if all(np.linalg.norm(c - o) >= min_dist for o in centers):
                centers.append(c)
                if len(centers) == k:
                    return np.array(centers) - side / 2.0
        side *= 1.3


def mixture(
    k: int,
    dim: int,
    n_per: int,
    *,
    separation: float,
    seed: int,
    sigma: float = 0.1,
    anisotropy: float = 0.3,
) -> Mixture:
    """``k`` diagonal Gaussians of ``n_per`` points; centers ≥ ``separation`` · ``sigma``
    apart; per-dimension standard deviations ``sigma`` · U(1 − anisotropy, 1 + anisotropy)."""
    rng = np.random.default_rng(seed)
    centers = centers_apart(k, dim, separation * sigma, rng)
    stds = sigma * rng.uniform(1.0 - anisotropy, 1.0 + anisotropy, size=(k, dim))
    labels = np.repeat(np.arange(k), n_per)
    X = centers[labels] + stds[labels] * rng.standard_normal((labels.size, dim))
    perm = rng.permutation(labels.size)
    return Mixture(X=X[perm], labels=labels[perm], centers=centers, stds=stds)
