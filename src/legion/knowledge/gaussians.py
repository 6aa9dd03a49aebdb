"""Gaussian components with conjugate priors: the factors q(θ_k | λ̂_k) of eq. (9).

Two families share one interface (:class:`DiagGaussian`, :class:`FullGaussian`):

* ``diag``: every dimension d has a mean μ_d and a precision λ_d with a Normal–Gamma prior
  λ_d ~ Gamma(ν/2, rate β_d/2), μ_d | λ_d ~ N(m_d, 1/(κ λ_d)) (bnpy's "DiagGauss");
* ``full``: a Normal–Wishart prior Λ ~ Wishart(ν, B⁻¹), μ | Λ ~ N(m, (κ Λ)⁻¹).

Posteriors are stored by their natural summaries (m, κ, ν, B) plus the expectations that the
local step needs. All functions are vectorised over components; data enter only through the
sufficient statistics N_k, S_k(x) = Σ_n r_nk x_n and S_k(xx) = Σ_n r_nk x_n x_nᵀ (its
diagonal for ``diag``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.linalg import solve_triangular
from scipy.special import digamma, gammaln

LOG2PI = float(np.log(2.0 * np.pi))
#: Counts below this are treated as empty when forming a component's mean.
_TINY = 1e-8


@dataclass(frozen=True)
class Prior:
    """Hyper-parameters λ of the base measure H(θ | λ) in eq. (5).

    ``scale`` is β₀ (shape (D,)) for diagonal components and B₀ (shape (D, D)) for full ones.
    """

    m0: np.ndarray
    kappa0: float
    nu0: float
    scale: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.m0.shape[0])


@dataclass(frozen=True)
class Posterior:
    """Variational parameters λ̂_k of K components (eq. (9)) and cached expectations.

    ``scale`` has shape (K, D) (β̂, diagonal) or (K, D, D) (B̂, full). For diagonal components
    ``e_prec`` is E[λ_kd] (K, D) and ``e_logprec`` E[log λ_kd] (K, D); for full ones
    ``chol`` is the Cholesky factor of B̂_k, ``e_prec`` is E[Λ_k] (K, D, D) and ``e_logprec``
    E[log|Λ_k|] (K,).
    """

    m: np.ndarray
    kappa: np.ndarray
    nu: np.ndarray
    scale: np.ndarray
    e_prec: np.ndarray
    e_logprec: np.ndarray
    chol: np.ndarray | None = None

    @property
    def n_components(self) -> int:
        return int(self.kappa.shape[0])


def _scatter_terms(
    prior: Prior, N: np.ndarray, Sx: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """κ̂, ν̂, m̂ and the mean x̄ of each component, computed without dividing by zero."""
    kappa = prior.kappa0 + N
    nu = prior.nu0 + N
    m = (prior.kappa0 * prior.m0[None, :] + Sx) / kappa[:, None]
    xbar = Sx / np.maximum(N, _TINY)[:, None]
    return kappa, nu, m, xbar


class DiagGaussian:
    """Diagonal-covariance Gaussians with a Normal–Gamma prior per dimension."""

    name: ClassVar[str] = "diag"

    @staticmethod
    def make_prior(dim: int, mean: float, kappa0: float, nu0: float, scale: float) -> Prior:
        """The prior whose expected covariance E[diag(1/λ)] is ``scale`` · I."""
        beta0 = np.full(dim, scale * (nu0 - 2.0))
        return Prior(m0=np.full(dim, float(mean)), kappa0=kappa0, nu0=nu0, scale=beta0)

    @staticmethod
    def stat_shape(dim: int) -> tuple[int, ...]:
        return (dim,)

    @staticmethod
    def second_moment(X: np.ndarray, R: np.ndarray) -> np.ndarray:
        """S_k(xx): Σ_n r_nk x_nd² (K, D)."""
        return R.T @ (X * X)

    @staticmethod
    def posterior(prior: Prior, N: np.ndarray, Sx: np.ndarray, Sxx: np.ndarray) -> Posterior:
        """Global step for q(θ_k): the conjugate update of each component (eq. (9))."""
        kappa, nu, m, xbar = _scatter_terms(prior, N, Sx)
        scatter = np.maximum(Sxx - Sx * xbar, 0.0)
        shrink = (prior.kappa0 * N / kappa)[:, None] * (xbar - prior.m0[None, :]) ** 2
        beta = prior.scale[None, :] + scatter + shrink
        return DiagGaussian.from_params(m, kappa, nu, beta)

    @staticmethod
    def from_params(
        m: np.ndarray, kappa: np.ndarray, nu: np.ndarray, beta: np.ndarray
    ) -> Posterior:
        e_prec = nu[:, None] / beta
        e_logprec = digamma(nu / 2.0)[:, None] - np.log(beta / 2.0)
        return Posterior(m=m, kappa=kappa, nu=nu, scale=beta, e_prec=e_prec, e_logprec=e_logprec)

    @staticmethod
    def expected_loglik(post: Posterior, X: np.ndarray, X2: np.ndarray | None) -> np.ndarray:
        """E_q[log F(x_n | θ_k)] for every point and component, shape (N, K)."""
        dim = X.shape[1]
        if X2 is None:
            X2 = X * X
        w = post.e_prec
        const = (
            -0.5 * dim * LOG2PI
            + 0.5 * post.e_logprec.sum(1)
            - 0.5 * dim / post.kappa
            - 0.5 * (w * post.m**2).sum(1)
        )
        return X2 @ (-0.5 * w).T + X @ (w * post.m).T + const[None, :]

    @staticmethod
    def mahalanobis_sq(post: Posterior, X: np.ndarray, k: np.ndarray) -> np.ndarray:
        """(x_n − m̂_k)ᵀ E[Λ_k] (x_n − m̂_k) for each point n and its component k[n]."""
        return (post.e_prec[k] * (X - post.m[k]) ** 2).sum(1)

    @staticmethod
    def cumulant(post: Posterior) -> np.ndarray:
        """Log-normaliser A(λ̂_k) of each Normal–Gamma factor, summed over dimensions."""
        nu = post.nu[:, None]
        per_dim = (
            0.5 * LOG2PI
            - 0.5 * np.log(post.kappa)[:, None]
            - 0.5 * nu * np.log(post.scale / 2.0)
            + gammaln(nu / 2.0)
        )
        return per_dim.sum(1)

    @staticmethod
    def prior_cumulant(prior: Prior) -> float:
        return float(
            DiagGaussian.cumulant(
                DiagGaussian.from_params(
                    prior.m0[None, :],
                    np.array([prior.kappa0]),
                    np.array([prior.nu0]),
                    prior.scale[None, :],
                )
            )[0]
        )

    @staticmethod
    def kl(q: Posterior, p: Posterior) -> np.ndarray:
        """KL(q_k ‖ p_k) between two sets of Normal–Gamma factors, per component."""
        a1, a2 = q.nu[:, None] / 2.0, p.nu[:, None] / 2.0
        b1, b2 = q.scale / 2.0, p.scale / 2.0
        kl_gamma = (
            (a1 - a2) * digamma(a1)
            - gammaln(a1)
            + gammaln(a2)
            + a2 * (np.log(b1) - np.log(b2))
            + a1 * (b2 - b1) / b1
        )
        ratio = (p.kappa / q.kappa)[:, None]
        maha = p.kappa[:, None] * q.e_prec * (q.m - p.m) ** 2
        kl_mean = 0.5 * (-np.log(ratio) + ratio - 1.0 + maha)
        return (kl_gamma + kl_mean).sum(1)

    @staticmethod
    def expected_covariance(post: Posterior) -> np.ndarray:
        """E_q[Σ_k] = β̂_k / (ν̂_k − 2) per dimension (K, D): the covariance bnpy reports."""
        return post.scale / (post.nu[:, None] - 2.0)

    @staticmethod
    def merge_cumulants(prior: Prior, N: np.ndarray, Sx: np.ndarray, Sxx: np.ndarray) -> np.ndarray:
        """A(λ̂) of the posterior of every merged pair (i, j), shape (K, K)."""
        K, dim = Sx.shape
        Np = N[:, None] + N[None, :]
        Sxp = (Sx[:, None, :] + Sx[None, :, :]).reshape(K * K, dim)
        Sxxp = (Sxx[:, None, :] + Sxx[None, :, :]).reshape(K * K, dim)
        post = DiagGaussian.posterior(prior, Np.reshape(-1), Sxp, Sxxp)
        return DiagGaussian.cumulant(post).reshape(K, K)


def _multigammaln(a: np.ndarray, dim: int) -> np.ndarray:
    j = np.arange(dim)
    return 0.25 * dim * (dim - 1) * np.log(np.pi) + gammaln(a[..., None] - 0.5 * j).sum(-1)


def _multidigamma(a: np.ndarray, dim: int) -> np.ndarray:
    j = np.arange(dim)
    return digamma(a[..., None] - 0.5 * j).sum(-1)


class FullGaussian:
    """Full-covariance Gaussians with a Normal–Wishart prior."""

    name: ClassVar[str] = "full"

    @staticmethod
    def make_prior(dim: int, mean: float, kappa0: float, nu0: float, scale: float) -> Prior:
        """The prior whose expected covariance E[Λ⁻¹] is ``scale`` · I."""
        B0 = np.eye(dim) * scale * (nu0 - dim - 1.0)
        return Prior(m0=np.full(dim, float(mean)), kappa0=kappa0, nu0=nu0, scale=B0)

    @staticmethod
    def stat_shape(dim: int) -> tuple[int, ...]:
        return (dim, dim)

    @staticmethod
    def second_moment(X: np.ndarray, R: np.ndarray) -> np.ndarray:
        """S_k(xx): Σ_n r_nk x_n x_nᵀ (K, D, D)."""
        out = np.empty((R.shape[1], X.shape[1], X.shape[1]))
        for k in range(R.shape[1]):
            out[k] = (X * R[:, k : k + 1]).T @ X
        return out

    @staticmethod
    def posterior(prior: Prior, N: np.ndarray, Sx: np.ndarray, Sxx: np.ndarray) -> Posterior:
        """Global step for q(θ_k): the conjugate Normal–Wishart update (eq. (9))."""
        kappa, nu, m, xbar = _scatter_terms(prior, N, Sx)
        scatter = Sxx - Sx[:, :, None] * xbar[:, None, :]
        scatter = 0.5 * (scatter + scatter.transpose(0, 2, 1))
        d = xbar - prior.m0[None, :]
        shrink = (prior.kappa0 * N / kappa)[:, None, None] * d[:, :, None] * d[:, None, :]
        B = prior.scale[None] + scatter + shrink
        try:
            return FullGaussian.from_params(m, kappa, nu, B)
        except np.linalg.LinAlgError:
            # Round-off in the scatter (a difference of large sums) can leave B̂ slightly
            # indefinite when B₀ is tiny: project the scatter onto the PSD cone.
            w, V = np.linalg.eigh(scatter)
            scatter = (V * np.maximum(w, 0.0)[:, None, :]) @ V.transpose(0, 2, 1)
            B = prior.scale[None] + scatter + shrink
            return FullGaussian.from_params(m, kappa, nu, B)

    @staticmethod
    def from_params(m: np.ndarray, kappa: np.ndarray, nu: np.ndarray, B: np.ndarray) -> Posterior:
        dim = m.shape[1]
        chol = np.linalg.cholesky(B)
        logdet = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
        eye = np.broadcast_to(np.eye(dim), B.shape)
        B_inv = np.linalg.solve(B, eye)
        e_prec = nu[:, None, None] * B_inv
        e_logprec = _multidigamma(nu / 2.0, dim) + dim * np.log(2.0) - logdet
        return Posterior(
            m=m, kappa=kappa, nu=nu, scale=B, e_prec=e_prec, e_logprec=e_logprec, chol=chol
        )

    @staticmethod
    def _maha(post: Posterior, X: np.ndarray, k: int) -> np.ndarray:
        diff = (X - post.m[k]).T
        assert post.chol is not None
        y = solve_triangular(post.chol[k], diff, lower=True, check_finite=False)
        return post.nu[k] * (y * y).sum(0)

    @staticmethod
    def expected_loglik(post: Posterior, X: np.ndarray, X2: np.ndarray | None) -> np.ndarray:
        """E_q[log F(x_n | θ_k)] for every point and component, shape (N, K)."""
        dim = X.shape[1]
        out = np.empty((X.shape[0], post.n_components))
        for k in range(post.n_components):
            out[:, k] = (
                -0.5 * dim * LOG2PI
                + 0.5 * post.e_logprec[k]
                - 0.5 * dim / post.kappa[k]
                - 0.5 * FullGaussian._maha(post, X, k)
            )
        return out

    @staticmethod
    def mahalanobis_sq(post: Posterior, X: np.ndarray, k: np.ndarray) -> np.ndarray:
        out = np.empty(X.shape[0])
        for c in np.unique(k):
            rows = np.flatnonzero(k == c)
            out[rows] = FullGaussian._maha(post, X[rows], int(c))
        return out

    @staticmethod
    def cumulant(post: Posterior) -> np.ndarray:
        """Log-normaliser A(λ̂_k) of each Normal–Wishart factor."""
        dim = post.m.shape[1]
        assert post.chol is not None
        logdet = 2.0 * np.log(np.diagonal(post.chol, axis1=1, axis2=2)).sum(1)
        return (
            0.5 * dim * LOG2PI
            - 0.5 * dim * np.log(post.kappa)
            - 0.5 * post.nu * logdet
            + 0.5 * post.nu * dim * np.log(2.0)
            + _multigammaln(post.nu / 2.0, dim)
        )

    @staticmethod
    def prior_cumulant(prior: Prior) -> float:
        post = FullGaussian.from_params(
            prior.m0[None, :], np.array([prior.kappa0]), np.array([prior.nu0]), prior.scale[None]
        )
        return float(FullGaussian.cumulant(post)[0])

    @staticmethod
    def kl(q: Posterior, p: Posterior) -> np.ndarray:
        """KL(q_k ‖ p_k) between two sets of Normal–Wishart factors, per component."""
        dim = q.m.shape[1]
        assert q.chol is not None and p.chol is not None
        logdet_q = 2.0 * np.log(np.diagonal(q.chol, axis1=1, axis2=2)).sum(1)
        logdet_p = 2.0 * np.log(np.diagonal(p.chol, axis1=1, axis2=2)).sum(1)
        # KL of Wishart(ν_q, B_q⁻¹) from Wishart(ν_p, B_p⁻¹); tr(B_p B_q⁻¹) = tr(B_p E[Λ_q]) / ν_q.
        tr = np.einsum("kij,kji->k", p.scale, q.e_prec) / q.nu
        kl_w = (
            0.5 * (q.nu - p.nu) * _multidigamma(q.nu / 2.0, dim)
            - _multigammaln(q.nu / 2.0, dim)
            + _multigammaln(p.nu / 2.0, dim)
            + 0.5 * p.nu * (logdet_q - logdet_p)
            + 0.5 * q.nu * (tr - dim)
        )
        ratio = p.kappa / q.kappa
        d = q.m - p.m
        maha = np.einsum("ki,kij,kj->k", d, q.e_prec, d)
        kl_mean = 0.5 * (dim * (-np.log(ratio) + ratio - 1.0) + p.kappa * maha)
        return kl_w + kl_mean

    @staticmethod
    def expected_covariance(post: Posterior) -> np.ndarray:
        """E_q[Σ_k] = B̂_k / (ν̂_k − D − 1) (K, D, D)."""
        dim = post.m.shape[1]
        return post.scale / (post.nu - dim - 1.0)[:, None, None]

    @staticmethod
    def merge_cumulants(prior: Prior, N: np.ndarray, Sx: np.ndarray, Sxx: np.ndarray) -> np.ndarray:
        """A(λ̂) of the posterior of every merged pair (i, j), shape (K, K)."""
        K, dim = Sx.shape
        Np = (N[:, None] + N[None, :]).reshape(-1)
        Sxp = (Sx[:, None, :] + Sx[None, :, :]).reshape(K * K, dim)
        Sxxp = (Sxx[:, None] + Sxx[None, :]).reshape(K * K, dim, dim)
        post = FullGaussian.posterior(prior, Np, Sxp, Sxxp)
        return FullGaussian.cumulant(post).reshape(K, K)


ObsModel = type[DiagGaussian] | type[FullGaussian]


def obs_model(covariance: str) -> ObsModel:
    """The component family for ``"diag"`` or ``"full"``."""
    return DiagGaussian if covariance == "diag" else FullGaussian
