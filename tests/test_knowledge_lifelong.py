"""Knowledge space in the lifelong setting: tasks arrive one at a time, old data are gone,
tasks are revisited; components keep their identity; save/load resumes exactly."""

from __future__ import annotations

import numpy as np
import pytest

from legion.knowledge import DPMM


def task_latents(center: np.ndarray, n: int, seed: int, spread: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    scale = spread * rng.uniform(0.6, 1.4, size=center.shape)
    return center + scale * rng.standard_normal((n, center.size))


@pytest.fixture(scope="module")
def centers() -> np.ndarray:
    rng = np.random.default_rng(42)
    return rng.uniform(-1.0, 1.0, size=(4, 10))


def test_task_components_survive_and_revisits_are_absorbed(centers: np.ndarray) -> None:
    model = DPMM()
    t1 = task_latents(centers[0], 1500, seed=1)
    model.partial_fit(t1, batch="task-1")
    assert model.n_components == 1
    id1 = model.component_ids_[0]
    mean1 = model.means_[0].copy()

    t2 = task_latents(centers[1], 1500, seed=2)
    model.partial_fit(t2, batch="task-2")  # task 1's latents are gone
    assert model.n_components == 2
    assert model.component_ids_[0] == id1  # untouched component: same index, same id
    np.testing.assert_allclose(model.means_[0], mean1, atol=1e-3)
    assert (model.predict(t1) == 0).all()
    assert (model.predict(t2) == 1).all()
    id2 = model.component_ids_[1]

    t1_again = task_latents(centers[0], 1500, seed=3)
    model.partial_fit(t1_again, batch="task-1-revisit")
    assert model.n_components == 2  # the revisit creates no component
    assert list(model.component_ids_) == [id1, id2]
    assert (model.predict(t1_again) == 0).all()
    assert (model.predict(t2) == 1).all()
    np.testing.assert_allclose(model.counts_, [3000, 1500], atol=1e-6)

    # memoVB's revisit: the same key replaces task 1's summary instead of adding to it.
    model.partial_fit(task_latents(centers[0], 1000, seed=4), batch="task-1")
    assert model.n_components == 2
    np.testing.assert_allclose(model.counts_, [2500, 1500], atol=1e-6)


def test_a_stream_of_tasks_grows_the_model_one_component_per_task(centers: np.ndarray) -> None:
    model = DPMM()
    ids: list[int] = []
    for t, c in enumerate(centers):
        model.partial_fit(task_latents(c, 800, seed=10 + t), batch=f"task-{t}")
        assert model.n_components == t + 1
        assert list(model.component_ids_[:t]) == ids  # indices of old components stable
        ids = list(model.component_ids_)
    for t, c in enumerate(centers):  # second loop over the stream: nothing new
        z = task_latents(c, 500, seed=20 + t)
        model.partial_fit(z, batch=f"loop-2-task-{t}")
        assert list(model.component_ids_) == ids
        assert (model.predict(z) == t).all()


def test_refits_on_samples_of_a_growing_buffer(centers: np.ndarray) -> None:
    # The authors' schedule: every refit sees latents drawn from the whole buffer and
    # replaces the previous summary.
    model = DPMM()
    for t in range(1, 5):
        z = np.concatenate([task_latents(c, 3000 // t, seed=30 + t) for c in centers[:t]])
        model.partial_fit(z, batch="buffer")
        assert model.n_components == t
        assert model.batches == ["buffer"]


def test_new_far_data_spawn_components_without_moving_old_ones(centers: np.ndarray) -> None:
    model = DPMM().fit(task_latents(centers[0], 1000, seed=5))
    before = model.means_.copy()
    mixed = np.concatenate(
        [task_latents(centers[0], 500, seed=6), task_latents(centers[2], 500, seed=7)]
    )
    model.partial_fit(mixed)
    assert model.n_components == 2
    np.testing.assert_allclose(model.means_[0], before[0], atol=2e-3)


def test_forget_drops_components_that_only_lived_in_that_batch(centers: np.ndarray) -> None:
    model = DPMM()
    model.partial_fit(task_latents(centers[0], 600, seed=8), batch="a")
    model.partial_fit(task_latents(centers[1], 600, seed=9), batch="b")
    keep = model.component_ids_[0]
    model.forget("b")
    assert model.n_components == 1
    assert model.component_ids_[0] == keep
    assert model.batches == ["a"]
    model.forget("a")
    assert not model.is_fitted


def test_save_load_round_trip_and_resume(tmp_path, centers: np.ndarray) -> None:
    model = DPMM(n_batches=2)
    model.partial_fit(task_latents(centers[0], 700, seed=11), batch="task-1")
    model.partial_fit(task_latents(centers[1], 700, seed=12), batch=7)
    path = model.save(tmp_path / "knowledge.npz")
    loaded = DPMM.load(path)
    assert loaded.config == model.config
    assert loaded.batches == ["task-1", 7]
    z = task_latents(centers[1], 50, seed=13)
    np.testing.assert_array_equal(loaded.predict_proba(z), model.predict_proba(z))
    np.testing.assert_array_equal(loaded.means_, model.means_)
    np.testing.assert_array_equal(loaded.covariances_, model.covariances_)
    np.testing.assert_array_equal(loaded.weights_, model.weights_)
    np.testing.assert_array_equal(loaded.component_ids_, model.component_ids_)
    assert loaded.elbo() == pytest.approx(model.elbo(), rel=1e-12)
    # Continuing after a reload gives exactly what continuing without it gives.
    z3 = task_latents(centers[2], 700, seed=14)
    model.partial_fit(z3, batch="task-3")
    loaded.partial_fit(z3, batch="task-3")
    np.testing.assert_array_equal(loaded.means_, model.means_)
    assert loaded.history_ == model.history_
    # The file is plain arrays: readable without pickle.
    with np.load(path, allow_pickle=False) as data:
        assert "header" in data.files


def test_full_covariance_model_round_trips(tmp_path, centers: np.ndarray) -> None:
    model = DPMM(covariance="full").fit(task_latents(centers[3], 400, seed=15)[:, :4])
    loaded = DPMM.load(model.save(tmp_path / "full.npz"))
    z = task_latents(centers[3], 20, seed=16)[:, :4]
    np.testing.assert_allclose(
        loaded.kl_to_components(z, np.full_like(z, 1e-3)),
        model.kl_to_components(z, np.full_like(z, 1e-3)),
    )


def test_soft_kl_of_eq_11_with_the_fitted_components(centers: np.ndarray) -> None:
    import torch

    from legion.knowledge import soft_kl

    model = DPMM()
    for t in range(3):
        model.partial_fit(task_latents(centers[t], 500, seed=40 + t), batch=t)
    mu = torch.tensor(task_latents(centers[1], 8, seed=50), requires_grad=True)
    var = torch.full_like(mu, 0.05**2, requires_grad=True)
    z = (mu + var.sqrt() * torch.randn_like(mu)).detach()
    p = torch.as_tensor(model.predict_proba(z))  # tensors are accepted as latents
    means, covs = model.component_tensors()
    loss = soft_kl(mu, var, p, means, covs)
    kl = model.kl_to_components(mu.detach().numpy(), var.detach().numpy())
    np.testing.assert_allclose(loss.detach().numpy(), (p.numpy() * kl).sum(1), rtol=1e-10)
    assert (p.numpy().argmax(1) == 1).all()
    loss.sum().backward()
    assert torch.isfinite(mu.grad).all() and torch.isfinite(var.grad).all()
    # Moving μ towards its component's mean lowers the loss.
    assert (mu.grad * (mu.detach() - means[1]) > 0).float().mean() > 0.5
