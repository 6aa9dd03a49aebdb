"""The networks a run acts with, built from its configuration.

The learner (:mod:`legion.train.lifelong`) and the frozen deployment loader
(:mod:`legion.deploy.frozen`) build the method and its SAC through :func:`build_policy`, so a
checkpoint's tensors always fit the networks they are loaded into.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from legion.agents.method import Method, make_method
from legion.agents.sac import SAC

if TYPE_CHECKING:
    from legion.train.config import TrainConfig


def build_policy(cfg: TrainConfig, n_tasks: int, device: str | torch.device) -> tuple[Method, SAC]:
    """The run's method (not yet set up) and its SAC, sized for ``n_tasks`` tasks and the
    run's observation layout, with the layout's fixed observation normalisation."""
    from legion.tasks.env import ACTION_DIM, OBS_LAYOUTS, obs_normalizer

    obs_dim = OBS_LAYOUTS[cfg.obs_layout]
    method = make_method(cfg.agent, **cfg.method.options_for(cfg.agent))
    method.configure(cfg)
    ctx_dim = method.context_dim(obs_dim, n_tasks)
    sac = SAC(
        obs_dim,
        ACTION_DIM,
        ctx_dim,
        n_tasks,
        cfg.sac,
        device,
        obs_normalizer=obs_normalizer(cfg.obs_layout),
    )
    return method, sac
