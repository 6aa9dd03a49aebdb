"""CARE, contextual attention-based representations (Sodhani, Zhang & Pineau 2021; mtrl's
``agent.encoder.type_to_select=moe`` with ``task_id_to_encoder_id_cfg.mode=attention``).

Each of the actor and the two critics has ``k`` observation encoders (one batched
ensemble), a task encoder of the language embedding, and an attention network that turns the
task encoding into softmax weights over the encoders; the weighted mixture of the encodings,
concatenated with the task encoding (and the action, for a critic), feeds the SAC's MLP
(:class:`legion.agents.multitask.modules.CARENetwork`).

Hyperparameters (``method.care.*``), from mtrl's CARE command for MT10 and
``config/agent/components/metaworld_encoder.yaml``: k = 4 encoders, each one 50-wide hidden
layer to a 50-d feature; task encoding 50-d; attention 50 wide, temperature 1.0, soft
attention, reading the task encoding detached. mtrl's task encoder projects the pretrained
RoBERTa vector through two layers first; ours reads the centred MiniLM vector with one 50-wide
hidden layer. The SAC's MLP keeps the run's ``sac.*`` sizes.

Hooks: ``context`` (one-hot task id), ``setup`` (replaces the SAC's networks).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from legion.agents.method import register
from legion.agents.multitask.conditioned import LanguageConditioned
from legion.agents.multitask.modules import CARENetwork
from legion.agents.options import CAREOptions
from legion.agents.sac import SAC


@register
class CARE(LanguageConditioned):
    """SAC on a mixture of k observation encoders attended by the language embedding."""

    name = "care"
    help = "CARE: mixture of k encoders attended by the language embedding"
    options_class = CAREOptions

    def build(
        self, sac: SAC, table: torch.Tensor, in_dim: int, out_dim: int, ensemble: int
    ) -> nn.Module:
        cfg = sac.cfg
        opts = dataclasses.asdict(self.options)
        for key in ("language_encoder", "language_mode"):
            opts.pop(key)
        return CARENetwork(
            in_dim,
            out_dim,
            obs_dim=sac.obs_dim,
            table=table,
            hidden=cfg.hidden,
            layers=cfg.layers,
            ensemble=ensemble,
            style=cfg.style,
            **opts,
        )
