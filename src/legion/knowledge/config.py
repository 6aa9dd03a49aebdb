"""Settings of the knowledge space (:class:`DPMMConfig`).

The defaults are the authors' settings (diagonal Gaussians, memoized VB with birth and
merge moves, concentration γ₀ = 5, prior scale sF = 1e-5); see ``docs/knowledge.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any, Literal

from legion.errors import LegionError

CovarianceType = Literal["diag", "full"]


@dataclass(frozen=True)
class DPMMConfig:
    """Every knob of :class:`~legion.knowledge.DPMM`, with the authors' values as defaults."""

    covariance: CovarianceType = "diag"
    """Covariance of each component: ``"diag"`` (Normal–Gamma prior on each dimension's mean
    and precision, the authors' choice) or ``"full"`` (Normal–Wishart prior)."""

    alpha: float = 5.0
    """Concentration α of the Dirichlet process (γ₀ in bnpy). Larger values make new
    components cheaper."""

    prior_scale: float = 1e-5
    """sF: the prior's expected covariance of a component is ``prior_scale`` times the
    identity (bnpy's ``ECovMat='eye'``)."""

    prior_kappa: float = 1e-4
    """κ₀: pseudo-count of the prior on component means (mean ~ N(m₀, Σ / κ₀)); small values
    leave the means to the data."""

    prior_nu: float | None = None
    """ν₀: degrees of freedom of the prior on precisions; ``None`` means D + 2 (bnpy's
    default), the smallest value for which the prior's expected covariance exists."""

    prior_mean: float | None = None
    """m₀: every coordinate of the prior mean of the components; ``None`` means the mean of
    the first data the model sees, which makes fits translation invariant (bnpy's default,
    ``MMat='zero'``, is 0.0: with κ₀ tied to each component's precision, a prior mean far
    from tight clusters inflates their variances)."""

    init_components: int = 1
    """Components of a fit from scratch before any move (k-means++ seeding when > 1; the
    authors started from one component and let births grow the model)."""

    n_batches: int = 1
    """Batches each call's data are split into for memoized VB; the global step runs after
    every batch visit."""

    max_laps: int = 20
    """Passes over the data of one ``fit``/``partial_fit`` call."""

    tol: float = 1e-5
    """Stop when a lap changes the ELBO by less than this many nats per data point and no move
    was accepted."""

    birth: bool = True
    """Run birth moves (fresh components fitted to poorly explained points)."""

    birth_fresh_components: int = 10
    """K′: components of the small mixture fitted to the targeted points of one birth."""

    birth_max_points: int = 1000
    """At most this many targeted points are used to fit a birth's fresh components."""

    birth_min_points: int = 16
    """Smallest number of targeted points (and of points per fresh component) for a birth."""

    birth_max_targets: int = 10
    """Birth proposals tried per lap."""

    birth_stop_lap: int = 10
    """No births after this lap of a call (laps count from 1)."""

    birth_outlier_quantile: float = 0.999
    """A point is poorly explained when its squared Mahalanobis distance to its component
    exceeds this quantile of the χ²(D) distribution."""

    merge: bool = True
    """Run merge moves."""

    merge_max_pairs: int = 25
    """Candidate pairs, ranked by the merge's change of the ELBO, evaluated exactly per
    merge round."""

    delete: bool = True
    """Run delete moves on small components."""

    delete_max_mass: float = 20.0
    """Components whose expected count N_k is below this are proposed for deletion (their
    points are reassigned to the others); empty ones are always pruned this way."""

    seed: int = 0
    """Seed of every random choice (k-means++ seeding, subsampling, batch splits)."""

    def __post_init__(self) -> None:
        if self.covariance not in ("diag", "full"):
            raise LegionError(
                f"DPMMConfig.covariance must be 'diag' or 'full', got {self.covariance!r}"
            )
        positive = {
            "alpha": self.alpha,
            "prior_scale": self.prior_scale,
            "prior_kappa": self.prior_kappa,
            "tol": self.tol,
            "delete_max_mass": self.delete_max_mass,
        }
        for name, value in positive.items():
            if not (isinstance(value, int | float) and value > 0 and value < float("inf")):
                raise LegionError(f"DPMMConfig.{name} must be a positive number, got {value!r}")
        at_least_one = {
            "init_components": self.init_components,
            "n_batches": self.n_batches,
            "max_laps": self.max_laps,
            "birth_fresh_components": self.birth_fresh_components,
            "birth_max_points": self.birth_max_points,
            "birth_min_points": self.birth_min_points,
            "birth_max_targets": self.birth_max_targets,
            "merge_max_pairs": self.merge_max_pairs,
        }
        for name, value in at_least_one.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise LegionError(f"DPMMConfig.{name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.birth_stop_lap, int) or self.birth_stop_lap < 0:
            raise LegionError(
                f"DPMMConfig.birth_stop_lap must be an integer >= 0, got {self.birth_stop_lap!r}"
            )
        if not 0.5 < self.birth_outlier_quantile < 1:
            raise LegionError(
                "DPMMConfig.birth_outlier_quantile must lie in (0.5, 1), "
                f"got {self.birth_outlier_quantile!r}"
            )
        if self.prior_nu is not None and not self.prior_nu > 0:
            raise LegionError(f"DPMMConfig.prior_nu must be positive, got {self.prior_nu!r}")
        if not isinstance(self.seed, int):
            raise LegionError(f"DPMMConfig.seed must be an integer, got {self.seed!r}")

    def nu0(self, dim: int) -> float:
        """ν₀ for data of dimension ``dim``, checked so that the prior's expected covariance
        exists (ν₀ > 2 for diagonal, ν₀ > D + 1 for full covariances)."""
        nu = float(dim + 2) if self.prior_nu is None else float(self.prior_nu)
        least = 2.0 if self.covariance == "diag" else dim + 1.0
        if nu <= least:
            raise LegionError(
                f"DPMMConfig.prior_nu = {nu} is too small for {self.covariance} covariances in "
                f"{dim} dimensions: it must exceed {least:g}"
            )
        return nu

    def replace(self, **changes: Any) -> DPMMConfig:
        """A copy with some fields changed (unknown names raise :class:`LegionError`)."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise LegionError(f"unknown DPMMConfig field(s): {', '.join(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DPMMConfig:
        """The inverse of :meth:`to_dict`; unknown keys raise :class:`LegionError`."""
        return cls().replace(**data)
