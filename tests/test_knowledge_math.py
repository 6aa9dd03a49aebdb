"""Knowledge space: the formulas (KL of eq. (11), conjugate factors, ELBO of eq. (10), sticks,
scores) against closed forms, torch.distributions and direct computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.special import digamma, gammaln, logsumexp
from torch.distributions import (
    Gamma,
    MultivariateNormal,
    Normal,
    Wishart,
    kl_divergence,
)

from legion.knowledge import adjusted_rand_index, kl_to_components, kl_to_components_np, purity
from legion.knowledge import soft_kl as soft_kl_fn
from legion.knowledge.gaussians import DiagGaussian, FullGaussian
from legion.knowledge.stick import (
    Sticks,
    elbo_alloc,
    expected_log_weights,
    expected_weights,
    stick_posterior,
)
from legion.knowledge.suffstats import pair_entropy, summarize
from legion.knowledge.vb import elbo, global_step


def _random_spd(rng: np.random.Generator, k: int, d: int) -> np.ndarray:
    A = rng.normal(size=(k, d, d))
    return A @ A.transpose(0, 2, 1) / d + 0.3 * np.eye(d)


# ---------------------------------------------------------------------------- eq. (11)
def _reference_kl(mu, var, means, covs):
    """Closed form, one pair at a time."""
    out = np.empty((mu.shape[0], means.shape[0]))
    for i in range(mu.shape[0]):
        for k in range(means.shape[0]):
            S = np.diag(covs[k]) if covs.ndim == 2 else covs[k]
            P = np.linalg.inv(S)
            d = mu[i] - means[k]
            out[i, k] = 0.5 * (
                np.linalg.slogdet(S)[1]
                - np.log(var[i]).sum()
                + np.trace(P @ np.diag(var[i]))
                + d @ P @ d
                - mu.shape[1]
            )
    return out


@pytest.mark.parametrize("full", [False, True])
def test_kl_matches_closed_form_and_torch_distributions(full: bool) -> None:
    rng = np.random.default_rng(3)
    n, k, d = 7, 4, 5
    mu = rng.normal(size=(n, d))
    var = rng.uniform(0.05, 2.0, size=(n, d))
    means = rng.normal(size=(k, d))
    covs = _random_spd(rng, k, d) if full else rng.uniform(0.1, 3.0, size=(k, d))
    ref = _reference_kl(mu, var, means, covs)
    np.testing.assert_allclose(kl_to_components_np(mu, var, means, covs), ref, rtol=1e-10)
    t = torch.from_numpy
    ours = kl_to_components(t(mu), t(var), t(means), t(covs)).numpy()
    np.testing.assert_allclose(ours, ref, rtol=1e-10)
    q = MultivariateNormal(t(mu)[:, None, :], covariance_matrix=torch.diag_embed(t(var))[:, None])
    cov_t = t(covs) if full else torch.diag_embed(t(covs))
    p = MultivariateNormal(t(means)[None], covariance_matrix=cov_t[None])
    np.testing.assert_allclose(ours, kl_divergence(q, p).numpy(), rtol=1e-9)


def test_kl_is_zero_for_identical_gaussians_and_positive_otherwise() -> None:
    rng = np.random.default_rng(0)
    means = rng.normal(size=(3, 4))
    covs = rng.uniform(0.5, 2.0, size=(3, 4))
    kl = kl_to_components_np(means, covs, means, covs)
    np.testing.assert_allclose(np.diag(kl), 0.0, atol=1e-12)
    assert (kl[~np.eye(3, dtype=bool)] > 0).all()


def test_soft_kl_weights_by_constant_responsibilities_and_differentiates() -> None:
    rng = np.random.default_rng(1)
    n, k, d = 6, 3, 4
    mu = torch.tensor(rng.normal(size=(n, d)), requires_grad=True)
    var = torch.tensor(rng.uniform(0.2, 1.5, size=(n, d)), requires_grad=True)
    resp = torch.tensor(rng.dirichlet(np.ones(k), size=n), requires_grad=True)
    means = torch.tensor(rng.normal(size=(k, d)))
    covs = torch.tensor(rng.uniform(0.3, 2.0, size=(k, d)))
    loss = soft_kl_fn(mu, var, resp, means, covs)
    expected = (resp.detach() * kl_to_components(mu, var, means, covs)).sum(1)
    torch.testing.assert_close(loss, expected)
    loss.sum().backward()
    assert mu.grad is not None and var.grad is not None
    assert resp.grad is None  # p_ik are constants in eq. (11)
    assert torch.autograd.gradcheck(
        lambda m, v: soft_kl_fn(m, v, resp.detach(), means, covs),
        (mu.detach().clone().requires_grad_(), var.detach().clone().requires_grad_()),
    )


def test_kl_runs_in_float32_close_to_float64() -> None:
    rng = np.random.default_rng(2)
    mu = rng.normal(size=(50, 10))
    var = rng.uniform(1e-3, 1e-2, size=(50, 10))
    means = mu[:5] + 0.01
    covs = rng.uniform(1e-4, 1e-3, size=(5, 10))
    t32 = [torch.tensor(a, dtype=torch.float32) for a in (mu, var, means, covs)]
    k32 = kl_to_components(*t32).double().numpy()
    k64 = kl_to_components_np(mu, var, means, covs)
    np.testing.assert_allclose(k32, k64, rtol=1e-4)


# ---------------------------------------------------------------------------- q(θ)
def _diag_post(rng, k, d):
    return DiagGaussian.from_params(
        rng.normal(size=(k, d)),
        rng.uniform(0.5, 20.0, size=k),
        rng.uniform(3.0, 40.0, size=k),
        rng.uniform(0.1, 5.0, size=(k, d)),
    )


def test_normal_gamma_kl_matches_torch() -> None:
    rng = np.random.default_rng(4)
    q, p = _diag_post(rng, 5, 3), _diag_post(rng, 5, 3)
    t = torch.from_numpy
    gamma_kl = kl_divergence(
        Gamma(t(q.nu[:, None] / 2 * np.ones(3)), t(q.scale / 2)),
        Gamma(t(p.nu[:, None] / 2 * np.ones(3)), t(p.scale / 2)),
    ).numpy()
    # The mean's KL is affine in λ, so its expectation is its value at λ = E[λ].
    lam = q.e_prec
    normal_kl = kl_divergence(
        Normal(t(q.m), t(1 / np.sqrt(q.kappa[:, None] * lam))),
        Normal(t(p.m), t(1 / np.sqrt(p.kappa[:, None] * lam))),
    ).numpy()
    np.testing.assert_allclose(DiagGaussian.kl(q, p), (gamma_kl + normal_kl).sum(1), rtol=1e-10)
    np.testing.assert_allclose(DiagGaussian.kl(q, q), 0.0, atol=1e-10)


@pytest.mark.filterwarnings("ignore:Singular sample detected")
def test_normal_wishart_kl_matches_monte_carlo() -> None:
    rng = np.random.default_rng(5)
    d = 3
    make = lambda: FullGaussian.from_params(  # noqa: E731
        rng.normal(size=(1, d)),
        rng.uniform(1.0, 5.0, size=1),
        rng.uniform(6.0, 12.0, size=1),
        _random_spd(rng, 1, d) * 3,
    )
    q, p = make(), make()
    torch.manual_seed(0)
    t = torch.from_numpy

    def log_density(post, mu, lam):
        wish = Wishart(df=t(post.nu)[0], precision_matrix=t(post.scale[0]))
        normal = MultivariateNormal(t(post.m[0]), precision_matrix=t(post.kappa)[0] * lam)
        return wish.log_prob(lam) + normal.log_prob(mu)

    lam = Wishart(df=t(q.nu)[0], precision_matrix=t(q.scale[0])).sample((40000,))
    mu = MultivariateNormal(t(q.m[0]), precision_matrix=t(q.kappa)[0] * lam).sample()
    diff = (log_density(q, mu, lam) - log_density(p, mu, lam)).numpy()
    se = diff.std() / np.sqrt(diff.size)
    assert abs(FullGaussian.kl(q, p)[0] - diff.mean()) < 4 * se
    assert abs(FullGaussian.kl(q, q)[0]) < 1e-10


@pytest.mark.filterwarnings("ignore:Singular sample detected")
@pytest.mark.parametrize("obs", [DiagGaussian, FullGaussian])
def test_expected_loglik_matches_monte_carlo(obs) -> None:
    rng = np.random.default_rng(6)
    d = 2
    X = rng.normal(size=(4, d))
    if obs is DiagGaussian:
        post = _diag_post(rng, 1, d)
    else:
        post = FullGaussian.from_params(
            rng.normal(size=(1, d)), np.array([3.0]), np.array([8.0]), _random_spd(rng, 1, d)
        )
    t = torch.from_numpy
    if obs is DiagGaussian:
        lam = Gamma(t(post.nu / 2).expand(d), t(post.scale[0] / 2)).sample((200000,))
        mu = Normal(t(post.m[0]), 1 / torch.sqrt(t(post.kappa) * lam)).sample()
        logp = Normal(mu[:, None, :], 1 / torch.sqrt(lam[:, None, :])).log_prob(t(X)).sum(-1)
    else:
        lam = Wishart(df=t(post.nu)[0], precision_matrix=t(post.scale[0])).sample((200000,))
        mu = MultivariateNormal(t(post.m[0]), precision_matrix=t(post.kappa)[0] * lam).sample()
        logp = MultivariateNormal(mu[:, None], precision_matrix=lam[:, None]).log_prob(t(X))
    mc = logp.mean(0).numpy()
    se = logp.std(0).numpy() / np.sqrt(logp.shape[0])
    ours = obs.expected_loglik(post, X, X * X)[:, 0]
    assert (np.abs(ours - mc) < 5 * se + 1e-3).all()


# ---------------------------------------------------------------------------- eq. (10)
def _direct_elbo_diag(X, R, prior, post, sticks, alpha):
    """Eq. (10) term by term from its definition, point by point (diagonal Gaussians)."""
    n, d = X.shape
    # E_q[log F(x_n | θ_k)] from the elementary expectations.
    e_lam, e_loglam = post.e_prec, post.e_logprec
    e_quad = 1 / post.kappa[None, :, None] + e_lam[None] * (X[:, None] - post.m[None]) ** 2
    loglik = (-0.5 * np.log(2 * np.pi) + 0.5 * e_loglam[None] - 0.5 * e_quad).sum(2)
    data = (R * loglik).sum()

    # E_q[log H(θ_k) − log q(θ_k)] per dimension (Normal–Gamma densities).
    def e_log_ng(m0, kappa0, nu0, beta0):
        a, b = nu0 / 2, beta0 / 2
        e_quad_prior = 1 / post.kappa[:, None] + e_lam * (post.m - m0) ** 2
        return (
            a * np.log(b)
            - gammaln(a)
            + (a - 1) * e_loglam
            - b * e_lam
            + 0.5 * (np.log(kappa0) - np.log(2 * np.pi) + e_loglam - kappa0 * e_quad_prior)
        ).sum()

    log_prior = e_log_ng(prior.m0[None], prior.kappa0, prior.nu0, prior.scale[None])
    log_q = e_log_ng(post.m, post.kappa[:, None], post.nu[:, None], post.scale)
    # Sticks: N_k E[log π_k] + E[log Beta(β_k | 1, α) − log q(β_k)].
    e_log_pi = expected_log_weights(sticks)
    a1, a0 = sticks.eta1, sticks.eta0
    e_lb = digamma(a1) - digamma(a1 + a0)
    e_l1b = digamma(a0) - digamma(a1 + a0)
    log_beta_prior = np.log(alpha) + (alpha - 1) * e_l1b
    log_beta_q = gammaln(a1 + a0) - gammaln(a1) - gammaln(a0) + (a1 - 1) * e_lb + (a0 - 1) * e_l1b
    alloc = (R.sum(0) * e_log_pi).sum() + (log_beta_prior - log_beta_q).sum()
    entropy = -(R * np.log(R)).sum()
    return data + log_prior - log_q + alloc + entropy


def test_elbo_from_summaries_equals_the_direct_formula_for_any_posterior() -> None:
    rng = np.random.default_rng(7)
    n, k, d, alpha = 40, 3, 2, 5.0
    X = rng.normal(size=(n, d))
    R = rng.dirichlet(np.ones(k), size=n)
    prior = DiagGaussian.make_prior(d, 0.3, 0.5, d + 2.0, 0.7)
    post = _diag_post(rng, k, d)
    sticks = Sticks(eta1=rng.uniform(1, 9, k), eta0=rng.uniform(1, 9, k), rank=np.array([2, 0, 1]))
    stats = summarize(X, R, DiagGaussian.second_moment)
    from legion.knowledge.vb import Globals

    g = Globals(post=post, sticks=sticks, elog_pi=expected_log_weights(sticks))
    ours = elbo(DiagGaussian, prior, alpha, DiagGaussian.prior_cumulant(prior), stats, g)
    np.testing.assert_allclose(
        ours, _direct_elbo_diag(X, R, prior, post, sticks, alpha), rtol=1e-10
    )


@pytest.mark.parametrize("obs", [DiagGaussian, FullGaussian])
def test_global_step_maximises_the_elbo(obs) -> None:
    rng = np.random.default_rng(8)
    n, k, d, alpha = 60, 3, 3, 5.0
    X = rng.normal(size=(n, d))
    R = rng.dirichlet(np.ones(k), size=n)
    prior = obs.make_prior(d, 0.0, 1e-2, d + 2.0, 0.5)
    stats = summarize(X, R, obs.second_moment)
    A0 = obs.prior_cumulant(prior)
    best = global_step(obs, prior, alpha, stats, np.arange(k))
    top = elbo(obs, prior, alpha, A0, stats, best)
    for _ in range(5):
        noisy = summarize(X, rng.dirichlet(np.ones(k), size=n), obs.second_moment)
        other = global_step(obs, prior, alpha, noisy, np.arange(k))
        assert elbo(obs, prior, alpha, A0, stats, other) < top


# ---------------------------------------------------------------------------- sticks
def test_stick_expectations() -> None:
    rng = np.random.default_rng(9)
    N = np.array([5.0, 50.0, 0.0, 20.0])
    rank = np.array([2, 0, 3, 1])
    sticks = stick_posterior(N, 5.0, rank)
    order = np.argsort(rank)
    # Mass after each component along the stick order.
    np.testing.assert_allclose(sticks.eta0[order], 5.0 + np.array([25.0, 5.0, 0.0, 0.0]))
    w = expected_weights(sticks)
    assert 0 < w.sum() < 1
    beta = rng.beta(sticks.eta1, sticks.eta0, size=(200000, 4))
    pi = beta[:, order] * np.concatenate(
        [np.ones((beta.shape[0], 1)), np.cumprod(1 - beta[:, order], 1)[:, :-1]], 1
    )
    mc = np.empty(4)
    mc[order] = np.log(pi).mean(0)
    np.testing.assert_allclose(expected_log_weights(sticks), mc, atol=0.02)
    # At the optimum the allocation term equals Σ log α − c_B(α̂).
    assert elbo_alloc(N, 5.0, sticks) > elbo_alloc(N, 5.0, stick_posterior(N[::-1], 5.0, rank))


def test_pair_entropy_is_the_entropy_lost_by_merging() -> None:
    rng = np.random.default_rng(10)
    R = rng.dirichlet(np.ones(4) * 0.5, size=30)
    H = -(R * np.log(R)).sum()
    pairs = pair_entropy(R)
    merged = np.delete(R, 3, axis=1)
    merged[:, 1] += R[:, 3]
    np.testing.assert_allclose(H - pairs[1, 3], -(merged * np.log(merged)).sum(), rtol=1e-12)
    assert (pairs >= 0).all() and np.allclose(pairs, pairs.T)


def test_local_step_responsibilities_are_a_softmax() -> None:
    from legion.knowledge.vb import local_step

    rng = np.random.default_rng(11)
    X = rng.normal(size=(20, 3))
    prior = DiagGaussian.make_prior(3, 0.0, 1e-2, 5.0, 1.0)
    stats = summarize(X, rng.dirichlet(np.ones(4), size=20), DiagGaussian.second_moment)
    g = global_step(DiagGaussian, prior, 5.0, stats, np.arange(4))
    R, H = local_step(DiagGaussian, g, X, X * X)
    L = DiagGaussian.expected_loglik(g.post, X, X * X) + g.elog_pi
    np.testing.assert_allclose(R, np.exp(L - logsumexp(L, 1, keepdims=True)), rtol=1e-12)
    np.testing.assert_allclose(H, -(R * np.log(R)).sum(), rtol=1e-10)


# ---------------------------------------------------------------------------- scores
def test_adjusted_rand_index_and_purity() -> None:
    from sklearn.metrics import adjusted_rand_score

    rng = np.random.default_rng(12)
    for _ in range(5):
        a, b = rng.integers(0, 4, 200), rng.integers(0, 6, 200)
        assert adjusted_rand_index(a, b) == pytest.approx(adjusted_rand_score(a, b), abs=1e-12)
    a = np.array([0, 0, 1, 1, 2, 2])
    assert adjusted_rand_index(a, (a + 1) % 3) == 1.0
    assert purity(a, np.array([5, 5, 5, 7, 7, 7])) == pytest.approx(4 / 6)
    assert adjusted_rand_index(np.zeros(5), np.zeros(5)) == 1.0
