"""The stick-breaking factors q(β_k | α̂_k1, α̂_k0) of eq. (9) and their share of eq. (10).

π_k(β) = β_k Π_{l before k} (1 − β_l) with β_k ~ Beta(1, α) a priori (eqs. (5) and (7)).
The order of the sticks is a permutation ``rank`` (``rank[k]`` is the position of component
k on the stick), so that components keep their index while the stick is re-sorted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import digamma, gammaln


@dataclass(frozen=True)
class Sticks:
    """Beta(eta1_k, eta0_k) factors of K sticks and their order."""

    eta1: np.ndarray
    eta0: np.ndarray
    rank: np.ndarray

    @property
    def n_components(self) -> int:
        return int(self.eta1.shape[0])


def mass_after(N: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Σ of N_l over the components l after k on the stick, for every k."""
    order = np.argsort(rank, kind="stable")
    sorted_n = N[order]
    after_sorted = np.concatenate([np.cumsum(sorted_n[::-1])[::-1][1:], [0.0]])
    out = np.empty_like(N, dtype=float)
    out[order] = after_sorted
    return out


def stick_posterior(N: np.ndarray, alpha: float, rank: np.ndarray) -> Sticks:
    """Global step for q(β_k): α̂_k1 = 1 + N_k, α̂_k0 = α + Σ_{l after k} N_l (eq. (9))."""
    N = np.asarray(N, dtype=float)
    return Sticks(eta1=1.0 + N, eta0=alpha + mass_after(N, rank), rank=np.asarray(rank).copy())


def expected_log_weights(sticks: Sticks) -> np.ndarray:
    """E_q[log π_k(β)] = E[log β_k] + Σ_{l before k} E[log(1 − β_l)], the prior term of the
    local step and of eq. (10)."""
    total = digamma(sticks.eta1 + sticks.eta0)
    e_log_b = digamma(sticks.eta1) - total
    e_log_1mb = digamma(sticks.eta0) - total
    order = np.argsort(sticks.rank, kind="stable")
    before = np.concatenate([[0.0], np.cumsum(e_log_1mb[order])[:-1]])
    out = np.empty_like(e_log_b)
    out[order] = e_log_b[order] + before
    return out


def expected_weights(sticks: Sticks) -> np.ndarray:
    """E_q[π_k] = E[β_k] Π_{l before k} E[1 − β_l] (sums to less than one: the rest of the
    stick belongs to components not yet instantiated)."""
    e_b = sticks.eta1 / (sticks.eta1 + sticks.eta0)
    order = np.argsort(sticks.rank, kind="stable")
    rest = np.concatenate([[1.0], np.cumprod(1.0 - e_b[order])[:-1]])
    out = np.empty_like(e_b)
    out[order] = e_b[order] * rest
    return out


def _log_beta_norm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """c_B(a, b) = log Γ(a + b) − log Γ(a) − log Γ(b)."""
    return gammaln(a + b) - gammaln(a) - gammaln(b)


def kl_beta(a1: np.ndarray, b1: np.ndarray, a2: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """KL(Beta(a1, b1) ‖ Beta(a2, b2)), elementwise."""
    total = digamma(a1 + b1)
    return (
        _log_beta_norm(a1, b1)
        - _log_beta_norm(a2, b2)
        + (a1 - a2) * (digamma(a1) - total)
        + (b1 - b2) * (digamma(b1) - total)
    )


def elbo_alloc(N: np.ndarray, alpha: float, sticks: Sticks) -> float:
    """The allocation share of eq. (10): Σ_k N_k E[log π_k] + E[log B(β_k | 1, α) / q(β_k)].

    Written as its maximum over q(β) minus KL(q ‖ q*), where q* is the stick posterior of
    the counts N (same order): the maximum is Σ_k [log α − c_B(1 + N_k, α + N_{>k})].
    """
    best = stick_posterior(N, alpha, sticks.rank)
    top = np.sum(np.log(alpha) - _log_beta_norm(best.eta1, best.eta0))
    gap = np.sum(kl_beta(sticks.eta1, sticks.eta0, best.eta1, best.eta0))
    return float(top - gap)


def elbo_alloc_optimal(N: np.ndarray, alpha: float, rank: np.ndarray) -> float:
    """:func:`elbo_alloc` at q = q* (right after the global step): Σ_k [log α − c_B(α̂*)]."""
    N = np.asarray(N, dtype=float)
    eta0 = alpha + mass_after(N, rank)
    return float(np.sum(np.log(alpha) - _log_beta_norm(1.0 + N, eta0)))


def sorted_rank(N: np.ndarray) -> np.ndarray:
    """The stick order that puts larger components first (ties keep index order)."""
    order = np.argsort(-np.asarray(N, dtype=float), kind="stable")
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return rank


def compact_rank(rank: np.ndarray) -> np.ndarray:
    """Ranks 0..K−1 in the order of ``rank`` (after components were removed or added)."""
    order = np.argsort(rank, kind="stable")
    out = np.empty(len(order), dtype=np.int64)
    out[order] = np.arange(len(order))
    return out
