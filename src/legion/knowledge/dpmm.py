"""The knowledge space: a Dirichlet-process Gaussian mixture fitted by memoized VB.

:class:`DPMM` is the public model. ``fit`` starts from scratch; ``partial_fit`` warm-starts
from the previous state and keeps the summaries of earlier batches, so components whose data
are gone survive, data from a revisited task are absorbed by its old component, and data far
from every component spawn new ones (birth moves).
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from legion.errors import LegionError
from legion.knowledge.config import DPMMConfig
from legion.knowledge.gaussians import ObsModel, Prior, obs_model
from legion.knowledge.stick import compact_rank, expected_weights, sorted_rank
from legion.knowledge.suffstats import SuffStats, summarize
from legion.knowledge.vb import Fitting, Globals, elbo, global_step, kmeans_pp_labels, local_step

if TYPE_CHECKING:
    import torch

BatchKey = str | int


def as_latents(X: Any, *, dim: int | None = None, name: str = "latents") -> np.ndarray:
    """``X`` as a float64 array of shape (n_points, n_dims), or a :class:`LegionError` naming
    the problem (wrong shape, no rows, the first non-finite entry, wrong dimension).
    Torch tensors (any device, with or without gradients) are accepted."""
    if hasattr(X, "detach") and hasattr(X, "cpu"):
        X = X.detach().cpu().double().numpy()
    try:
        arr = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise LegionError(f"{name}: cannot be read as numbers ({err})") from None
    if arr.ndim != 2:
        hint = " (use X.reshape(-1, 1) for one-dimensional latents)" if arr.ndim == 1 else ""
        raise LegionError(
            f"{name}: expected a 2-D array of shape (n_points, n_dims), got a {arr.ndim}-D "
            f"array of shape {arr.shape}{hint}"
        )
    if arr.shape[0] == 0:
        raise LegionError(f"{name}: no data points (shape {arr.shape})")
    if arr.shape[1] == 0:
        raise LegionError(f"{name}: points have no dimensions (shape {arr.shape})")
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = (int(v) for v in np.argwhere(bad)[0])
        what = "NaN" if np.isnan(arr[row, col]) else "infinite"
        raise LegionError(
            f"{name}: row {row} (column {col}) is {what}; {int(bad.any(1).sum())} of "
            f"{arr.shape[0]} rows are not finite"
        )
    if dim is not None and arr.shape[1] != dim:
        raise LegionError(f"{name}: points have {arr.shape[1]} dimensions, the model has {dim}")
    return arr


def _check_key(batch: Any) -> BatchKey:
    if isinstance(batch, bool) or not isinstance(batch, str | int | np.integer):
        raise LegionError(f"batch key must be a str or an int, got {batch!r}")
    return int(batch) if isinstance(batch, np.integer) else batch


@dataclass
class ModelState:
    """Everything a fitted :class:`DPMM` knows (what :mod:`legion.knowledge.io` saves)."""

    dim: int
    origin: np.ndarray
    prior: Prior
    globals: Globals
    ids: np.ndarray
    next_id: int
    memo: dict[Hashable, SuffStats]
    n_calls: int = 0


class DPMM:
    """Dirichlet-process mixture of Gaussians with memoized VB, birth, merge and delete moves.

    Components are indexed 0..K−1 (columns of :meth:`predict_proba`); indices of existing
    components stay stable across refits except that a merge or delete removes one index and
    shifts the later ones down. :attr:`component_ids_` are permanent ids that never change.

    Example::

        model = DPMM()                       # the authors' settings (DPMMConfig defaults)
        model.partial_fit(z_task1, batch="reach")
        model.partial_fit(z_task2, batch="push")
        p = model.predict_proba(z)           # p_ik of eq. (11)
    """

    def __init__(self, config: DPMMConfig | None = None, **overrides: Any) -> None:
        cfg = config if config is not None else DPMMConfig()
        if overrides:
            cfg = cfg.replace(**overrides)
        self.config: DPMMConfig = cfg
        self._state: ModelState | None = None
        self.history_: list[dict[str, Any]] = []

    # ------------------------------------------------------------------ properties
    @property
    def obs(self) -> ObsModel:
        return obs_model(self.config.covariance)

    @property
    def is_fitted(self) -> bool:
        return self._state is not None

    def _fitted(self) -> ModelState:
        if self._state is None:
            raise LegionError("the knowledge space is not fitted yet: call fit or partial_fit")
        return self._state

    @property
    def dim(self) -> int:
        """Dimension D of the latents."""
        return self._fitted().dim

    @property
    def n_components(self) -> int:
        """Number K of components."""
        return self._fitted().globals.n_components

    @property
    def means_(self) -> np.ndarray:
        """Posterior means E[μ_k] of the components (K, D)."""
        st = self._fitted()
        return st.globals.post.m + st.origin[None, :]

    @property
    def covariances_(self) -> np.ndarray:
        """Expected covariances E[Σ_k]: (K, D) variances for ``diag``, (K, D, D) for ``full``."""
        return self.obs.expected_covariance(self._fitted().globals.post)

    @property
    def weights_(self) -> np.ndarray:
        """Expected mixture weights E[π_k], normalised over the K components (K,)."""
        w = expected_weights(self._fitted().globals.sticks)
        return w / w.sum()

    @property
    def counts_(self) -> np.ndarray:
        """Expected counts N_k over all memoized batches (K,)."""
        return self.summary().N

    @property
    def component_ids_(self) -> np.ndarray:
        """Permanent id of every component (K,), assigned at birth and never reused."""
        return self._fitted().ids.copy()

    @property
    def batches(self) -> list[BatchKey]:
        """Keys of the memoized batches."""
        return list(self._fitted().memo.keys())  # type: ignore[arg-type]

    @property
    def elbo_trace_(self) -> np.ndarray:
        """ELBO after every step of the last ``fit``/``partial_fit`` call."""
        return np.array([h["elbo"] for h in self.history_])

    @property
    def state(self) -> ModelState:
        """The fitted state (read-only use)."""
        return self._fitted()

    # ------------------------------------------------------------------ fitting
    def fit(self, X: Any, batch: BatchKey = 0) -> DPMM:
        """Fit from scratch on ``X`` (n_points, n_dims), forgetting any previous state."""
        X = as_latents(X)
        key = _check_key(batch)
        self._run(X, key, state=None)
        return self

    def partial_fit(self, X: Any, batch: BatchKey | None = None) -> DPMM:
        """Warm-started refit on new latents ``X``.

        ``batch`` names the batch: a new key adds a batch, an existing key replaces that
        batch's summary (memoized VB's revisit), ``None`` picks a new integer key. Summaries of
        the other batches are kept, so their components survive without their data.
        """
        state = self._state
        X = as_latents(X, dim=None if state is None else state.dim)
        if batch is None:
            key: BatchKey = 0 if state is None else self._next_key(state)
        else:
            key = _check_key(batch)
        self._run(X, key, state=state)
        return self

    def forget(self, batch: BatchKey) -> DPMM:
        """Drop a batch's summary; components left without mass are removed."""
        st = self._fitted()
        if batch not in st.memo:
            raise LegionError(f"no batch {batch!r}; batches are {self.batches}")
        memo = {k: v for k, v in st.memo.items() if k != batch}
        if not memo:
            self._state = None
            return self
        total = _sum(memo.values())
        floor = 1e-8 * max(1.0, float(total.N.sum()))
        counts = total.N
        keep = np.flatnonzero(counts > floor)
        memo = {k: v.take(keep) for k, v in memo.items()}
        total = total.take(keep)
        rank = compact_rank(st.globals.sticks.rank[keep])
        g = global_step(self.obs, st.prior, self.config.alpha, total, rank)
        self._state = ModelState(
            dim=st.dim,
            origin=st.origin,
            prior=st.prior,
            globals=g,
            ids=st.ids[keep],
            next_id=st.next_id,
            memo=memo,
            n_calls=st.n_calls,
        )
        return self

    def _next_key(self, state: ModelState) -> int:
        used = [k for k in state.memo if isinstance(k, int)]
        return max(used, default=-1) + 1

    def _initial_state(self, X: np.ndarray, rng: np.random.Generator) -> ModelState:
        cfg = self.config
        dim = X.shape[1]
        origin = X.mean(0)
        obs = self.obs
        prior = obs.make_prior(dim, 0.0, cfg.prior_kappa, cfg.nu0(dim), cfg.prior_scale)
        # Internal coordinates are shifted by the origin: m₀ becomes m₀ − origin.
        m0 = np.zeros(dim) if cfg.prior_mean is None else cfg.prior_mean - origin
        prior = Prior(m0=m0, kappa0=prior.kappa0, nu0=prior.nu0, scale=prior.scale)
        Xc = X - origin
        k0 = min(cfg.init_components, X.shape[0])
        labels = kmeans_pp_labels(Xc, k0, rng) if k0 > 1 else np.zeros(X.shape[0], dtype=int)
        used = np.unique(labels)
        labels = np.searchsorted(used, labels)
        R = np.zeros((X.shape[0], len(used)))
        R[np.arange(X.shape[0]), labels] = 1.0
        stats = summarize(Xc, R, obs.second_moment)
        g = global_step(obs, prior, cfg.alpha, stats, sorted_rank(stats.N))
        return ModelState(
            dim=dim,
            origin=origin,
            prior=prior,
            globals=g,
            ids=np.arange(len(used), dtype=np.int64),
            next_id=len(used),
            memo={},
        )

    def _run(self, X: np.ndarray, key: BatchKey, state: ModelState | None) -> None:
        cfg = self.config
        calls = 0 if state is None else state.n_calls
        rng = np.random.default_rng([cfg.seed, calls])
        if state is None:
            state = self._initial_state(X, rng)
        Xc = X - state.origin[None, :]
        n = X.shape[0]
        order = rng.permutation(n)
        batches = [np.sort(b) for b in np.array_split(order, min(cfg.n_batches, n))]
        frozen = {k: v for k, v in state.memo.items() if k != key}
        fit = Fitting(
            obs=self.obs,
            prior=state.prior,
            cfg=cfg,
            X=Xc,
            batches=batches,
            frozen=frozen,
            g=state.globals,
            ids=state.ids,
            next_id=state.next_id,
            rng=rng,
        )
        fit.run(cfg.max_laps, births=cfg.birth, merges=cfg.merge, deletes=cfg.delete)
        memo = fit.finish(key)
        self._state = ModelState(
            dim=state.dim,
            origin=state.origin,
            prior=state.prior,
            globals=fit.g,
            ids=fit.ids,
            next_id=fit.next_id,
            memo=memo,
            n_calls=calls + 1,
        )
        self.history_ = [
            {"lap": lap, "step": kind, "n_components": k, "elbo": value}
            for lap, kind, k, value in fit.trace
        ]

    # ------------------------------------------------------------------ inference
    def _centered(self, X: Any, name: str = "latents") -> tuple[np.ndarray, ModelState]:
        st = self._fitted()
        return as_latents(X, dim=st.dim, name=name) - st.origin[None, :], st

    def predict_proba(self, X: Any) -> np.ndarray:
        """Responsibilities p_ik (N, K) of eq. (11): the local step of eq. (9) for new points."""
        Xc, st = self._centered(X)
        R, _ = local_step(self.obs, st.globals, Xc, Xc * Xc if self.obs.name == "diag" else None)
        return R

    def predict(self, X: Any) -> np.ndarray:
        """Most responsible component of each point (N,)."""
        return self.predict_proba(X).argmax(1)

    def summarize(self, X: Any) -> SuffStats:
        """Summary (N_k, S_k(x), S_k(xx), entropy) of ``X`` under the current global factors,
        without changing the model (in the model's internal, origin-shifted coordinates)."""
        Xc, st = self._centered(X)
        X2 = Xc * Xc if self.obs.name == "diag" else None
        R, H = local_step(self.obs, st.globals, Xc, X2)
        return summarize(Xc, R, self.obs.second_moment, entropy=H)

    def summary(self) -> SuffStats:
        """Sum of the memoized summaries of all batches."""
        st = self._fitted()
        return _sum(st.memo.values(), st.globals.n_components, self.obs.stat_shape(st.dim))

    def elbo(self) -> float:
        """ELBO (eq. (10)) of the memoized summaries under the current global factors."""
        st = self._fitted()
        obs = self.obs
        return elbo(
            obs,
            st.prior,
            self.config.alpha,
            obs.prior_cumulant(st.prior),
            self.summary(),
            st.globals,
        )

    def kl_to_components(self, mu: Any, var: Any) -> np.ndarray:
        """KL(N(μ_i, diag σ²_i) ‖ N(means_k, covariances_k)) for every point and component
        (N, K): the KL_ik of eq. (11). ``var`` are the variances σ² (not log-variances)."""
        from legion.knowledge.kl import kl_to_components_np

        st = self._fitted()
        mu_a = as_latents(mu, dim=st.dim, name="mu")
        var_a = as_latents(var, dim=st.dim, name="var")
        if mu_a.shape != var_a.shape:
            raise LegionError(f"mu has shape {mu_a.shape} but var has shape {var_a.shape}")
        if (var_a <= 0).any():
            row = int(np.argwhere(var_a <= 0)[0, 0])
            raise LegionError(f"var: row {row} has a variance <= 0")
        return kl_to_components_np(mu_a, var_a, self.means_, self.covariances_)

    def component_tensors(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(means, covariances)`` as torch tensors for :func:`legion.knowledge.soft_kl`."""
        import torch

        dtype = dtype or torch.float64
        means = torch.as_tensor(self.means_, dtype=dtype, device=device)
        covs = torch.as_tensor(self.covariances_, dtype=dtype, device=device)
        return means, covs

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        """Write the model to ``path`` (``.npz`` arrays plus a JSON header; no pickle)."""
        from legion.knowledge.io import save_model

        return save_model(self, path)

    @classmethod
    def load(cls, path: str | Path) -> DPMM:
        """Read a model written by :meth:`save`."""
        from legion.knowledge.io import load_model

        return load_model(path)

    def __repr__(self) -> str:
        if self._state is None:
            return f"DPMM(covariance={self.config.covariance!r}, unfitted)"
        return (
            f"DPMM(covariance={self.config.covariance!r}, dim={self.dim}, "
            f"n_components={self.n_components}, batches={len(self._state.memo)})"
        )


def _sum(
    stats: Any, n_components: int | None = None, stat_shape: tuple[int, ...] | None = None
) -> SuffStats:
    items = list(stats)
    if not items:
        assert n_components is not None and stat_shape is not None
        return SuffStats.zeros(n_components, stat_shape)
    total = items[0]
    for st in items[1:]:
        total = total + st
    return total
