"""SAC + FiLM: the hidden layers of actor and critics modulated by the task's language
embedding (Perez et al. 2018, "FiLM"; mtrl's "SAC + FiLM encoder" Meta-World baseline).

Before every activation of the actor's and each critic's MLP, ``h <- γ ⊙ h + β`` with
``(γ, β)`` generated from the task's language embedding by a small MLP of each network's own
(:class:`legion.agents.multitask.modules.FiLMNetwork`). The generator starts at γ = 1, β = 0,
so training starts from the plain SAC.

Where it differs from mtrl's: mtrl modulates a 2-layer, 50-wide observation encoder in front
of the SAC with one scalar (γ, β) per layer from a 6-output task encoder; here every hidden
unit of the SAC's own layers is modulated (per-feature FiLM, as the paper describes the
baseline). Generator: ``film.task_hidden`` = 50 wide, ``film.task_layers`` = 2 hidden layers
(mtrl's task encoder: hidden_dim 50, num_layers 2).

Hooks: ``context`` (one-hot task id, which the networks turn into the language embedding),
``setup`` (replaces the SAC's networks). Per-task temperatures, as every method.
"""

from __future__ import annotations

import torch
from torch import nn

from legion.agents.method import register
from legion.agents.multitask.conditioned import LanguageConditioned
from legion.agents.multitask.modules import FiLMNetwork
from legion.agents.options import FiLMOptions
from legion.agents.sac import SAC


@register
class FiLM(LanguageConditioned):
    """SAC whose hidden layers are FiLM-modulated by the task's language embedding."""

    name = "film"
    help = "SAC + FiLM: language-embedding FiLM layers in actor and critics"
    options_class = FiLMOptions

    def build(
        self, sac: SAC, table: torch.Tensor, in_dim: int, out_dim: int, ensemble: int
    ) -> nn.Module:
        cfg, opts = sac.cfg, self.options
        return FiLMNetwork(
            in_dim,
            out_dim,
            obs_dim=sac.obs_dim,
            table=table,
            hidden=cfg.hidden,
            layers=cfg.layers,
            ensemble=ensemble,
            style=cfg.style,
            gen_hidden=opts.task_hidden,
            gen_layers=opts.task_layers,
        )
