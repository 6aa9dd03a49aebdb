"""KL divergence from the task encoder's diagonal Gaussian to each knowledge component, and
the soft-assignment loss of eq. (11).

The torch functions take tensors on any device and dtype and are differentiable with
respect to the encoder's μ and σ²; the responsibilities p_ik are treated as constants.
Importing this module does not import torch; the torch functions import it when called.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

#: Rows per chunk in the NumPy version (bounds the (rows, K, D) temporary).
_CHUNK_ELEMENTS = 4_000_000


def kl_to_components_np(
    mu: np.ndarray, var: np.ndarray, means: np.ndarray, covariances: np.ndarray
) -> np.ndarray:
    """KL_ik = KL(N(μ_i, diag σ²_i) ‖ N(m_k, Σ_k)) for all i, k (NumPy, float64).

    ``covariances`` are (K, D) variances of diagonal components or (K, D, D) matrices; the
    closed form is ½ [log|Σ_k| − Σ_d log σ²_id + tr(Σ_k⁻¹ diag σ²_i) + (μ_i − m_k)ᵀ Σ_k⁻¹
    (μ_i − m_k) − D].
    """
    mu = np.asarray(mu, dtype=np.float64)
    var = np.asarray(var, dtype=np.float64)
    n, dim = mu.shape
    K = means.shape[0]
    out = np.empty((n, K))
    step = max(1, _CHUNK_ELEMENTS // max(1, K * dim))
    if covariances.ndim == 2:
        s = covariances
        logdet = np.log(s).sum(1)
        for a in range(0, n, step):
            m_, v_ = mu[a : a + step], var[a : a + step]
            maha = ((m_[:, None, :] - means[None]) ** 2 / s[None]).sum(2)
            tr = v_ @ (1.0 / s).T
            out[a : a + step] = 0.5 * (logdet[None] - np.log(v_).sum(1)[:, None] + tr + maha - dim)
        return out
    chol = np.linalg.cholesky(covariances)
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
    prec = np.linalg.inv(covariances)
    prec_diag = np.diagonal(prec, axis1=1, axis2=2)
    for a in range(0, n, step):
        m_, v_ = mu[a : a + step], var[a : a + step]
        d = m_[:, None, :] - means[None]
        maha = np.einsum("nkd,kde,nke->nk", d, prec, d)
        tr = v_ @ prec_diag.T
        out[a : a + step] = 0.5 * (logdet[None] - np.log(v_).sum(1)[:, None] + tr + maha - dim)
    return out


def kl_to_components(
    mu: torch.Tensor, var: torch.Tensor, means: torch.Tensor, covariances: torch.Tensor
) -> torch.Tensor:
    """KL_ik of eq. (11): KL(N(μ_i, diag σ²_i) ‖ N(m_k, Σ_k)) for all i, k, shape (N, K).

    ``mu``, ``var`` (N, D) are the encoder's mean and variance σ² (not log σ²); ``means``
    (K, D) and ``covariances`` ((K, D) variances or (K, D, D) matrices) come from
    :meth:`DPMM.component_tensors`. Differentiable with respect to ``mu`` and ``var``.
    """
    import torch

    dim = mu.shape[-1]
    means = means.to(mu)
    covariances = covariances.to(mu)
    log_var_sum = torch.log(var).sum(-1, keepdim=True)
    if covariances.dim() == 2:
        s = covariances
        diff = mu[:, None, :] - means[None]
        maha = (diff * diff / s[None]).sum(-1)
        tr = var @ (1.0 / s).T
        logdet = torch.log(s).sum(-1)
    else:
        chol = torch.linalg.cholesky(covariances)
        logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
        prec = torch.cholesky_inverse(chol)
        diff = mu[:, None, :] - means[None]
        maha = torch.einsum("nkd,kde,nke->nk", diff, prec, diff)
        tr = var @ torch.diagonal(prec, dim1=-2, dim2=-1).T
    return 0.5 * (logdet[None] - log_var_sum + tr + maha - dim)


def soft_kl(
    mu: torch.Tensor,
    var: torch.Tensor,
    resp: torch.Tensor,
    means: torch.Tensor,
    covariances: torch.Tensor,
) -> torch.Tensor:
    """L_KL_i = Σ_k p_ik KL_ik of eq. (11), one value per point (N,).

    ``resp`` are the responsibilities p_ik (N, K), e.g. ``DPMM.predict_proba`` of sampled
    latents; they are detached, so gradients flow only into ``mu`` and ``var``.
    """
    import torch

    p = torch.as_tensor(resp).to(mu).detach()
    return (p * kl_to_components(mu, var, means, covariances)).sum(-1)
