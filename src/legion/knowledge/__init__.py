"""The knowledge space: a Dirichlet-process Gaussian mixture with memoized variational Bayes,
birth, merge and delete moves (paper, Methods: "Non-parametric knowledge space", eqs.
(5)–(10), and "Knowledge inference and preservation", eq. (11)).

Public API::

    from legion.knowledge import DPMM, DPMMConfig, soft_kl

    model = DPMM(DPMMConfig())                 # authors' defaults
    model.fit(z)                               # from scratch
    model.partial_fit(z_new, batch="task-2")   # warm start, earlier batches memoized
    p = model.predict_proba(z)                 # responsibilities p_ik
    kl = model.kl_to_components(mu, var)       # KL_ik (NumPy)
    means, covs = model.component_tensors()    # for soft_kl (torch, differentiable)
    loss = soft_kl(mu_t, var_t, p_t, means, covs)   # Σ_k p_ik KL_ik, eq. (11)
    model.save("knowledge.npz"); DPMM.load("knowledge.npz")

The package imports nothing from the rest of LEGION except :mod:`legion.errors`, and names
are loaded lazily so that ``import legion.knowledge`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from legion.knowledge.config import DPMMConfig
    from legion.knowledge.dpmm import DPMM, ModelState, as_latents
    from legion.knowledge.io import load_latents, load_model, save_model
    from legion.knowledge.kl import kl_to_components, kl_to_components_np, soft_kl
    from legion.knowledge.scores import adjusted_rand_index, purity
    from legion.knowledge.suffstats import SuffStats

_EXPORTS = {
    "DPMM": "legion.knowledge.dpmm",
    "ModelState": "legion.knowledge.dpmm",
    "as_latents": "legion.knowledge.dpmm",
    "DPMMConfig": "legion.knowledge.config",
    "SuffStats": "legion.knowledge.suffstats",
    "kl_to_components": "legion.knowledge.kl",
    "kl_to_components_np": "legion.knowledge.kl",
    "soft_kl": "legion.knowledge.kl",
    "save_model": "legion.knowledge.io",
    "load_model": "legion.knowledge.io",
    "load_latents": "legion.knowledge.io",
    "adjusted_rand_index": "legion.knowledge.scores",
    "purity": "legion.knowledge.scores",
}

__all__ = [
    "DPMM",
    "DPMMConfig",
    "ModelState",
    "SuffStats",
    "adjusted_rand_index",
    "as_latents",
    "kl_to_components",
    "kl_to_components_np",
    "load_latents",
    "load_model",
    "purity",
    "save_model",
    "soft_kl",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'legion.knowledge' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
