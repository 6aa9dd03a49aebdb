"""Summaries of a batch: expected counts N_k, sufficient statistics S_k(x), S_k(xx) and the
assignment entropy −Σ_n Σ_k r_nk log r_nk, which is everything eq. (10) needs from the data.

Memoized VB keeps one summary per batch; the whole-data summary is their sum.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import xlogy

#: Responsibilities below this are ignored in merge entropies: a point contributes at most
#: r (1 + log 2 − log r) < 1e-18 nats for r < 1e-20.
NEGLIGIBLE = 1e-20


@dataclass(frozen=True)
class SuffStats:
    """Summary of the responsibilities r_nk of one set of points.

    ``pair_h[i, j]`` is Σ_n h(r_ni, r_nj) with h(a, b) = (a + b) log(a + b) − a log a − b log b,
    the entropy lost when components i and j merge; it is exact when computed from the data
    and an upper bound (h is subadditive) for components produced by earlier merges of a batch
    whose data are gone. ``None`` when not computed.
    """

    N: np.ndarray
    Sx: np.ndarray
    Sxx: np.ndarray
    entropy: float
    n_points: int
    pair_h: np.ndarray | None = None

    @property
    def n_components(self) -> int:
        return int(self.N.shape[0])

    @staticmethod
    def zeros(n_components: int, stat_shape: tuple[int, ...]) -> SuffStats:
        dim = stat_shape[0]
        return SuffStats(
            N=np.zeros(n_components),
            Sx=np.zeros((n_components, dim)),
            Sxx=np.zeros((n_components, *stat_shape)),
            entropy=0.0,
            n_points=0,
            pair_h=np.zeros((n_components, n_components)),
        )

    def __add__(self, other: SuffStats) -> SuffStats:
        if self.n_components != other.n_components:
            raise ValueError("summaries with different numbers of components")
        pair_h = None
        if self.pair_h is not None and other.pair_h is not None:
            pair_h = self.pair_h + other.pair_h
        return SuffStats(
            N=self.N + other.N,
            Sx=self.Sx + other.Sx,
            Sxx=self.Sxx + other.Sxx,
            entropy=self.entropy + other.entropy,
            n_points=self.n_points + other.n_points,
            pair_h=pair_h,
        )

    def pad(self, n_components: int) -> SuffStats:
        """The same summary with empty components appended up to ``n_components``."""
        extra = n_components - self.n_components
        if extra < 0:
            raise ValueError("pad can only add components")
        if extra == 0:
            return self
        pair_h = None
        if self.pair_h is not None:
            pair_h = np.zeros((n_components, n_components))
            pair_h[: self.n_components, : self.n_components] = self.pair_h
        return SuffStats(
            N=np.concatenate([self.N, np.zeros(extra)]),
            Sx=np.concatenate([self.Sx, np.zeros((extra, *self.Sx.shape[1:]))]),
            Sxx=np.concatenate([self.Sxx, np.zeros((extra, *self.Sxx.shape[1:]))]),
            entropy=self.entropy,
            n_points=self.n_points,
            pair_h=pair_h,
        )

    def take(self, index: np.ndarray) -> SuffStats:
        """Components in the order of ``index`` (a permutation or a subset of empty ones)."""
        index = np.asarray(index)
        pair_h = None if self.pair_h is None else self.pair_h[np.ix_(index, index)]
        return SuffStats(
            N=self.N[index],
            Sx=self.Sx[index],
            Sxx=self.Sxx[index],
            entropy=self.entropy,
            n_points=self.n_points,
            pair_h=pair_h,
        )

    def merge(self, i: int, j: int, h_ij: float | None = None) -> SuffStats:
        """Merge component j into i (j is removed, later indices shift down by one).

        ``h_ij`` is the exact entropy loss Σ_n h(r_ni, r_nj) when known; otherwise the stored
        ``pair_h[i, j]`` is used.
        """
        if h_ij is None:
            h_ij = 0.0 if self.pair_h is None else float(self.pair_h[i, j])
        N, Sx, Sxx = self.N.copy(), self.Sx.copy(), self.Sxx.copy()
        N[i] += N[j]
        Sx[i] += Sx[j]
        Sxx[i] += Sxx[j]
        keep = np.delete(np.arange(self.n_components), j)
        pair_h = None
        if self.pair_h is not None:
            ph = self.pair_h.copy()
            ph[i, :] += ph[j, :]
            ph[:, i] += ph[:, j]
            ph[i, i] = 0.0
            pair_h = ph[np.ix_(keep, keep)]
        return SuffStats(
            N=N[keep],
            Sx=Sx[keep],
            Sxx=Sxx[keep],
            entropy=max(self.entropy - h_ij, 0.0),
            n_points=self.n_points,
            pair_h=pair_h,
        )


def summarize(
    X: np.ndarray,
    R: np.ndarray,
    second_moment: object,
    entropy: float | None = None,
    with_pairs: bool = False,
) -> SuffStats:
    """Summary of points X (N, D) with responsibilities R (N, K).

    ``second_moment`` is the observation model's S(xx) function; ``entropy`` may be passed
    when the local step already computed it.
    """
    if entropy is None:
        entropy = assignment_entropy(R)
    return SuffStats(
        N=R.sum(0),
        Sx=R.T @ X,
        Sxx=second_moment(X, R),  # type: ignore[operator]
        entropy=float(entropy),
        n_points=int(X.shape[0]),
        pair_h=pair_entropy(R) if with_pairs else None,
    )


def assignment_entropy(R: np.ndarray) -> float:
    """−Σ_n Σ_k r_nk log r_nk, the entropy term of eq. (10)."""
    return float(-xlogy(R, R).sum())


def merge_entropy_loss(ri: np.ndarray, rj: np.ndarray) -> float:
    """Σ_n h(r_ni, r_nj): how much the entropy of eq. (10) drops when i and j merge."""
    both = (ri > NEGLIGIBLE) & (rj > NEGLIGIBLE)
    if not both.any():
        return 0.0
    a, b = ri[both], rj[both]
    return float((xlogy(a + b, a + b) - xlogy(a, a) - xlogy(b, b)).sum())


def pair_entropy(R: np.ndarray) -> np.ndarray:
    """``pair_h``: Σ_n h(r_ni, r_nj) for every pair of components (K, K), zero diagonal.

    Only points with non-negligible responsibility for both components contribute, so the
    cost is proportional to the overlap of the components.
    """
    K = R.shape[1]
    out = np.zeros((K, K))
    big = R > NEGLIGIBLE
    for i in range(K - 1):
        rows = np.flatnonzero(big[:, i])
        if rows.size == 0:
            continue
        cols = i + 1 + np.flatnonzero(big[rows, i + 1 :].any(0))
        if cols.size == 0:
            continue
        a = R[rows, i : i + 1]
        b = R[np.ix_(rows, cols)]
        b = np.where(b > NEGLIGIBLE, b, 0.0)
        h = xlogy(a + b, a + b) - xlogy(a, a) - xlogy(b, b)
        out[i, cols] = h.sum(0)
    return out + out.T
