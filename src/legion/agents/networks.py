"""Batched MLP ensembles: E networks of one shape evaluated as one batched matmul per layer.

The twin critics of SAC are one :class:`EnsembleMLP` with ``ensemble=2``; the actor is the same
class with ``ensemble=1``. Each layer is ``torch.baddbmm`` over weights of shape
``(E, in, out)``, so two critics cost one kernel launch per layer, not two.
"""

from __future__ import annotations

import math

import torch
from torch import nn

#: Hidden-layer styles: ``paper`` (the authors': first layer Linear-LayerNorm-Tanh, then
#: Linear-LeakyReLU) or ``relu`` (Linear-ReLU throughout, as in CleanRL/SB3).
STYLES = ("paper", "relu")


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps: ``x (E, B, in) -> (E, B, out)``."""

    def __init__(self, ensemble: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default initialisation
        self.weight = nn.Parameter(torch.empty(ensemble, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last axis with a separate affine transform per ensemble member."""

    def __init__(self, ensemble: int, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(ensemble, 1, dim))
        self.bias = nn.Parameter(torch.zeros(ensemble, 1, dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.nn.functional.layer_norm(x, x.shape[-1:], eps=self.eps)
        return x * self.weight + self.bias


class EnsembleMLP(nn.Module):
    """``E`` MLPs of identical shape: ``in_dim -> hidden x layers -> out_dim``.

    ``forward`` takes ``(B, in_dim)`` (shared by all members) or ``(E, B, in_dim)`` and returns
    ``(E, B, out_dim)``.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: int = 256,
        layers: int = 2,
        ensemble: int = 1,
        style: str = "relu",
    ) -> None:
        super().__init__()
        if style not in STYLES:
            raise ValueError(f"unknown network style {style!r}; valid: {', '.join(STYLES)}")
        if layers < 1:
            raise ValueError("an MLP needs at least one hidden layer")
        self.ensemble = ensemble
        mods: list[nn.Module] = []
        dim = in_dim
        for i in range(layers):
            mods.append(EnsembleLinear(ensemble, dim, hidden))
            if style == "paper" and i == 0:
                mods += [EnsembleLayerNorm(ensemble, hidden), nn.Tanh()]
            elif style == "paper":
                mods.append(nn.LeakyReLU())
            else:
                mods.append(nn.ReLU())
            dim = hidden
        mods.append(EnsembleLinear(ensemble, dim, out_dim))
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.ensemble, *x.shape)
        return self.net(x)


def mlp_flops(in_dim: int, out_dim: int, hidden: int, layers: int) -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward pass of one member, per sample."""
    dims = [in_dim] + [hidden] * layers + [out_dim]
    return sum(2 * a * b for a, b in zip(dims[:-1], dims[1:]))
