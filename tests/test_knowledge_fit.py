"""Knowledge space: recovery of synthetic mixtures, memoized VB's ELBO guarantees, moves,
determinism and agreement with scikit-learn's Dirichlet-process mixture."""

from __future__ import annotations

import numpy as np
import pytest

from knowledge_synth import mixture
from legion.knowledge import DPMM, DPMMConfig, adjusted_rand_index
from legion.knowledge.moves import try_births, try_merges
from legion.knowledge.stick import sorted_rank
from legion.knowledge.suffstats import summarize
from legion.knowledge.vb import Fitting, elbo, global_step


def elbo_of_labels(model: DPMM, X: np.ndarray, labels: np.ndarray) -> float:
    """The model's objective (eq. (10)) at a hard clustering, globals at their optimum."""
    st = model.state
    Xc = X - st.origin
    _, lab = np.unique(labels, return_inverse=True)
    R = np.zeros((len(lab), lab.max() + 1))
    R[np.arange(len(lab)), lab] = 1.0
    s = summarize(Xc, R, model.obs.second_moment)
    g = global_step(model.obs, st.prior, model.config.alpha, s, sorted_rank(s.N))
    return elbo(model.obs, st.prior, model.config.alpha, model.obs.prior_cumulant(st.prior), s, g)


def elbo_of_resp(model: DPMM, X: np.ndarray, R: np.ndarray) -> float:
    st = model.state
    s = summarize(X - st.origin, R, model.obs.second_moment)
    g = global_step(model.obs, st.prior, model.config.alpha, s, sorted_rank(s.N))
    return elbo(model.obs, st.prior, model.config.alpha, model.obs.prior_cumulant(st.prior), s, g)


def assert_non_decreasing(history: list[dict], first: int = 0) -> None:
    values = np.array([h["elbo"] for h in history[first:]])
    tol = 1e-8 * np.abs(values).max()
    steps = np.diff(values)
    bad = np.flatnonzero(steps < -tol)
    assert bad.size == 0, [history[first + i + 1] for i in bad]


# ---------------------------------------------------------------------------- recovery
SEPARATED = [
    (1, 2, 300),
    (1, 32, 300),
    (3, 2, 200),
    (3, 16, 200),
    (10, 4, 200),
    (10, 16, 150),
    (30, 2, 100),
    (30, 32, 100),
]


@pytest.mark.parametrize(("k", "dim", "n_per"), SEPARATED)
@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_well_separated_mixtures(k: int, dim: int, n_per: int, seed: int) -> None:
    mx = mixture(k, dim, n_per, separation=10.0, seed=seed)
    model = DPMM(seed=seed).fit(mx.X)
    assert model.n_components == k
    assert adjusted_rand_index(mx.labels, model.predict(mx.X)) >= 0.95


@pytest.mark.parametrize("dim", [2, 8, 32])
@pytest.mark.parametrize("prior_scale", [1e-5, 1e-2])
def test_single_gaussian_is_not_split(dim: int, prior_scale: float) -> None:
    for seed in range(3):
        mx = mixture(1, dim, 500, separation=0.0, seed=seed, anisotropy=0.5)
        model = DPMM(prior_scale=prior_scale, seed=seed).fit(mx.X)
        assert model.n_components == 1, (seed, model.n_components)
        assert any(h["step"] == "birth" for h in model.history_) is False


@pytest.mark.parametrize(("k", "dim", "separation"), [(3, 2, 4.0), (10, 8, 4.0), (30, 8, 4.0)])
def test_moderately_overlapping_mixtures(k: int, dim: int, separation: float) -> None:
    for seed in (0, 2):
        mx = mixture(k, dim, 300, separation=separation, seed=seed)
        model = DPMM(seed=seed).fit(mx.X)
        labels = model.predict(mx.X)
        oracle = adjusted_rand_index(mx.labels, mx.oracle())
        assert model.n_components == k
        assert adjusted_rand_index(mx.labels, labels) >= oracle - 0.02
        # The search reaches at least the objective of the true clustering.
        assert model.elbo() >= elbo_of_labels(model, mx.X, mx.labels) - 1e-6 * abs(model.elbo())


def test_full_covariances_recover_correlated_clusters() -> None:
    rng = np.random.default_rng(0)
    k, dim, n = 5, 4, 300
    centers = np.array([[i * 3.0, (i % 2) * 3.0, 0.0, 0.0] for i in range(k)])
    X, y = [], []
    for i in range(k):
        A = rng.normal(size=(dim, dim))
        cov = 0.15 * (A @ A.T / dim + 0.1 * np.eye(dim))
        X.append(rng.multivariate_normal(centers[i], cov, size=n))
        y.append(np.full(n, i))
    X, y = np.concatenate(X), np.concatenate(y)
    model = DPMM(covariance="full", prior_scale=1e-2).fit(X)
    assert model.n_components == k
    assert adjusted_rand_index(y, model.predict(X)) >= 0.95
    assert model.covariances_.shape == (k, dim, dim)
    assert elbo_of_labels(model, X, y) <= model.elbo() + 1e-6 * abs(model.elbo())


# ---------------------------------------------------------------------------- memoized VB
def test_elbo_never_decreases_and_moves_increase_it() -> None:
    mx = mixture(10, 6, 200, separation=4.0, seed=3)
    model = DPMM(n_batches=4, seed=3).fit(mx.X)
    history = model.history_
    # After the first visit of every batch the data set is fixed: every recorded step
    # (local step, global step, reorder, birth, merge, delete) must not lower the ELBO.
    first_full = [i for i, h in enumerate(history) if h["step"] == "global"][3]
    assert_non_decreasing(history, first_full)
    moves = [i for i, h in enumerate(history) if h["step"] in ("birth", "merge")]
    assert moves, "the fit should need births and merges"
    for i in moves:
        assert history[i]["elbo"] > history[i - 1]["elbo"]
    assert np.isclose(model.elbo(), history[-1]["elbo"], rtol=1e-10)


def test_local_and_global_steps_each_increase_the_elbo_from_a_poor_start() -> None:
    mx = mixture(4, 3, 200, separation=6.0, seed=0)
    model = DPMM(birth=False, merge=False, delete=False, init_components=4, n_batches=3)
    model.fit(mx.X)
    kinds = [h["step"] for h in model.history_]
    assert set(kinds) <= {"local", "global", "reorder"}
    assert_non_decreasing(model.history_, first=5)
    values = [h["elbo"] for h in model.history_[5:]]
    assert values[-1] > values[0]


def _fitting(model: DPMM, X: np.ndarray, n_batches: int) -> Fitting:
    st = model.state
    Xc = X - st.origin
    rng = np.random.default_rng(0)
    batches = [np.sort(b) for b in np.array_split(rng.permutation(len(X)), n_batches)]
    return Fitting(
        obs=model.obs,
        prior=st.prior,
        cfg=model.config,
        X=Xc,
        batches=batches,
        frozen={},
        g=st.globals,
        ids=st.ids,
        next_id=st.next_id,
        rng=rng,
    )


def test_memoized_summaries_equal_a_from_scratch_computation() -> None:
    mx = mixture(5, 4, 200, separation=5.0, seed=1)
    model = DPMM(seed=1).fit(mx.X[:500])
    fit = _fitting(model, mx.X, n_batches=5)
    fit.run(3, births=True, merges=True, deletes=True)
    memo_total = fit.total()
    scratch = summarize(fit.X, fit.R, model.obs.second_moment)
    np.testing.assert_allclose(memo_total.N, scratch.N, rtol=1e-12)
    np.testing.assert_allclose(memo_total.Sx, scratch.Sx, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(memo_total.Sxx, scratch.Sxx, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(memo_total.entropy, scratch.entropy, rtol=1e-9, atol=1e-9)
    assert memo_total.n_points == len(mx.X)
    # At convergence the model's memo matches one local step over all data.
    model = DPMM(n_batches=4, seed=1, tol=1e-9, max_laps=60).fit(mx.X)
    full = model.summarize(mx.X)
    np.testing.assert_allclose(model.summary().N, full.N, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(model.summary().Sx, full.Sx, rtol=1e-5, atol=1e-6)


def test_revisiting_a_batch_replaces_its_summary() -> None:
    rng = np.random.default_rng(0)
    a1 = rng.normal(size=(300, 3)) * 0.1
    b = rng.normal(size=(200, 3)) * 0.1 + 2.0
    a2 = rng.normal(size=(250, 3)) * 0.1
    model = DPMM()
    model.partial_fit(a1, batch="a").partial_fit(b, batch="b")
    assert model.summary().N.sum() == pytest.approx(500)
    model.partial_fit(a2, batch="a")
    assert model.batches == ["b", "a"]
    assert model.summary().N.sum() == pytest.approx(450)
    assert model.summary().n_points == 450
    model.partial_fit(a2)  # a new integer key
    assert model.batches == ["b", "a", 0]
    assert model.summary().N.sum() == pytest.approx(700)


def test_birth_splits_a_component_covering_two_clusters() -> None:
    mx = mixture(2, 3, 300, separation=12.0, seed=0)
    model = DPMM(birth=False).fit(mx.X)
    assert model.n_components == 1
    fit = _fitting(DPMM().fit(mx.X[:2]), mx.X, 1)  # one component, fitted on two points
    fit.sweep()
    before = fit.elbo_now
    assert try_births(fit) >= 1
    assert fit.elbo_now > before and fit.n_components >= 2


def test_merge_joins_two_components_of_one_cluster() -> None:
    mx = mixture(1, 3, 400, separation=0.0, seed=0)
    model = DPMM(init_components=2, birth=False, merge=False, delete=False, max_laps=3)
    model.fit(mx.X)
    assert model.n_components == 2
    fit = _fitting(model, mx.X, 1)
    fit.sweep()
    before = fit.elbo_now
    assert try_merges(fit) == 1
    assert fit.n_components == 1 and fit.elbo_now > before
    assert fit.trace[-1][1] == "merge"


def test_fits_are_deterministic_under_a_seed() -> None:
    mx = mixture(6, 5, 150, separation=5.0, seed=4)
    a = DPMM(seed=7, n_batches=3).fit(mx.X)
    b = DPMM(seed=7, n_batches=3).fit(mx.X)
    np.testing.assert_array_equal(a.means_, b.means_)
    assert a.history_ == b.history_
    np.testing.assert_array_equal(a.predict_proba(mx.X), b.predict_proba(mx.X))


def test_predict_proba_predict_and_component_parameters() -> None:
    mx = mixture(3, 2, 100, separation=10.0, seed=5)
    model = DPMM().fit(mx.X)
    p = model.predict_proba(mx.X)
    assert p.shape == (300, 3)
    np.testing.assert_allclose(p.sum(1), 1.0)
    np.testing.assert_array_equal(model.predict(mx.X), p.argmax(1))
    assert model.weights_.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(np.sort(model.weights_), [1 / 3] * 3, atol=0.02)
    order = np.argsort(model.means_[:, 0])
    np.testing.assert_allclose(
        model.means_[order], mx.centers[np.argsort(mx.centers[:, 0])], atol=0.03
    )
    var = model.covariances_[order]
    true_var = (mx.stds**2)[np.argsort(mx.centers[:, 0])]
    np.testing.assert_allclose(var, true_var, rtol=0.35)
    assert len(model.component_ids_) == 3 and len(set(model.component_ids_)) == 3


def test_fits_are_translation_invariant() -> None:
    mx = mixture(4, 3, 150, separation=8.0, seed=8, sigma=0.01)
    a = DPMM().fit(mx.X)
    b = DPMM().fit(mx.X + 1000.0)
    assert a.n_components == b.n_components == 4
    np.testing.assert_array_equal(a.predict(mx.X), b.predict(mx.X + 1000.0))
    np.testing.assert_allclose(b.means_ - 1000.0, a.means_, atol=1e-9)
    # bnpy's prior mean 0 is available; far from the data it inflates the variances.
    far = DPMM(prior_mean=0.0).fit(mx.X + 1000.0)
    assert far.n_components < 4


def test_tiny_inputs() -> None:
    assert DPMM().fit(np.zeros((1, 3))).n_components == 1
    model = DPMM(n_batches=8).fit(np.arange(5.0).reshape(-1, 1))
    assert model.n_components >= 1
    np.testing.assert_allclose(model.predict_proba([[2.0]]).sum(), 1.0)


# ---------------------------------------------------------------------------- scikit-learn
def test_agrees_with_scikit_learn_dirichlet_process_mixture() -> None:
    from sklearn.mixture import BayesianGaussianMixture

    mx = mixture(6, 4, 300, separation=5.0, seed=6)
    model = DPMM().fit(mx.X)
    sk = BayesianGaussianMixture(
        n_components=30,
        covariance_type="diag",
        weight_concentration_prior_type="dirichlet_process",
        weight_concentration_prior=5.0,
        max_iter=500,
        random_state=0,
    ).fit(mx.X)
    ours_ari = adjusted_rand_index(mx.labels, model.predict(mx.X))
    sk_ari = adjusted_rand_index(mx.labels, sk.predict(mx.X))
    assert ours_ari >= sk_ari - 1e-9
    # The same objective (eq. (10), our prior) at scikit-learn's responsibilities.
    n = len(mx.X)
    sk_resp = sk.predict_proba(mx.X)
    sk_resp = sk_resp[:, sk_resp.sum(0) > 1e-8]
    assert model.elbo() / n >= elbo_of_resp(model, mx.X, sk_resp) / n - 0.01


def test_config_validation() -> None:
    from legion.errors import LegionError

    with pytest.raises(LegionError, match="alpha"):
        DPMMConfig(alpha=0)
    with pytest.raises(LegionError, match="covariance"):
        DPMMConfig(covariance="spherical")  # type: ignore[arg-type]
    with pytest.raises(LegionError, match="unknown DPMMConfig field"):
        DPMM(learning_rate=1.0)
    with pytest.raises(LegionError, match="prior_nu"):
        DPMM(prior_nu=2.0).fit(np.zeros((3, 2)))
    assert DPMMConfig.from_dict(DPMMConfig(alpha=2.0).to_dict()) == DPMMConfig(alpha=2.0)
