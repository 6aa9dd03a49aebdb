"""Batched MLP ensembles: E networks of one shape evaluated as one batched matmul per layer.

The twin critics of SAC are one :class:`EnsembleMLP` with ``ensemble=2``; the actor is the same
class with ``ensemble=1``. Each layer is ``torch.baddbmm`` over weights of shape
``(E, in, out)``, so two critics cost one kernel launch per layer, not two.

Hidden-layer styles (:data:`STYLES`), each a recipe of the learner (``sac.style``):

* ``relu`` — Linear-ReLU throughout (CleanRL, Stable-Baselines3);
* ``paper`` — the authors': first layer Linear-LayerNorm-Tanh, then Linear-LeakyReLU;
* ``layernorm`` — Linear-LayerNorm-ReLU in every hidden layer (Lyle et al. 2024, "Disentangling
  the causes of plasticity loss in neural networks": LayerNorm, with weight decay, keeps a
  network trainable on a changing objective);
* ``simba`` — SimBa (Lee et al. 2024): a linear embedding, ``layers`` pre-LayerNorm residual
  blocks :class:`ResidualBlock`, a final LayerNorm, then the output layer;
* ``batchrenorm`` — batch renormalisation of the input, then Linear-ReLU-BatchRenorm in every
  hidden layer: CrossQ's critic and actor (Bhatt et al., ICLR 2024; the layer order of
  their public code, ``sbx/sac/policies.py``), :class:`EnsembleBatchRenorm`.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator
from typing import NamedTuple

import torch
from torch import nn

#: Hidden-layer styles (see the module's docstring).
STYLES = ("relu", "paper", "layernorm", "simba", "batchrenorm")

#: SimBa's inverted-bottleneck expansion of its residual blocks (Lee et al. 2024: 4).
SIMBA_EXPANSION = 4


class _WeightCopy(NamedTuple):
    source: torch.Tensor  # the weight it was made from (held, so its address is not reused)
    version: int  # the source's version counter when it was made
    copy: torch.Tensor  # the cast, with its graph when the source requires grad


#: The low-precision weight copies of the active :func:`weight_copies` region, by the
#: source's storage address (None: no region).
_COPIES: contextvars.ContextVar[dict[int, _WeightCopy] | None] = contextvars.ContextVar(
    "legion_weight_copies", default=None
)


@contextlib.contextmanager
def weight_copies(enabled: bool = True) -> Iterator[None]:
    """A region in which every :class:`EnsembleLinear` under autocast casts each weight once
    and reuses that cast for every later use of the same weight, or of a detached alias of it
    (the critics' frozen pass in SAC's actor loss): one cast per weight per update, where
    autocast's own cache covers only the parameters themselves. The copies are dropped when
    the outermost region ends; nested regions share them."""
    outer = _COPIES.get()
    token = _COPIES.set((outer if outer is not None else {}) if enabled else None)
    try:
        yield
    finally:
        _COPIES.reset(token)


def _weight_copy(w: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``w`` in ``dtype``: the active region's cast of it (or of the parameter it is a detached
    alias of), made on first use; differentiable where ``w`` requires grad, exactly as
    autocast's own cast, which is what runs outside a region."""
    copies = _COPIES.get()
    if copies is None or w.dtype == dtype or torch._C._functorch.is_functorch_wrapped_tensor(w):
        return w
    key = w.data_ptr()
    c = copies.get(key)
    if (
        c is not None
        and c.version == w._version
        and c.source.shape == w.shape
        and c.source.stride() == w.stride()
        and (c.copy.requires_grad or not w.requires_grad)
    ):
        return c.copy if w.requires_grad and torch.is_grad_enabled() else c.copy.detach()
    with torch.enable_grad():  # kept with its graph for a later pass with gradients
        copy = w.to(dtype)
    copies[key] = _WeightCopy(w, w._version, copy)
    return copy if torch.is_grad_enabled() else copy.detach()


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps: ``x (E, B, in) -> (E, B, out)``.

    Under autocast inside a :func:`weight_copies` region it multiplies with the region's cast
    of its weight (the same numbers as autocast's own cast, made once per region).
    """

    def __init__(self, ensemble: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_dim))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """nn.Linear's default initialisation, U(-1/√in, 1/√in), drawn anew."""
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        self.weight.uniform_(-bound, bound)
        self.bias.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight
        if not torch.compiler.is_compiling() and torch.is_autocast_enabled(x.device.type):
            w = _weight_copy(w, torch.get_autocast_dtype(x.device.type))
        return torch.baddbmm(self.bias, x, w)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last axis with a separate affine transform per ensemble member."""

    def __init__(self, ensemble: int, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(ensemble, 1, dim))
        self.bias = nn.Parameter(torch.zeros(ensemble, 1, dim))
        self.eps = eps

    @torch.no_grad()
    def reset_parameters(self) -> None:
        self.weight.fill_(1.0)
        self.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.nn.functional.layer_norm(x, x.shape[-1:], eps=self.eps)
        return x * self.weight + self.bias


class EnsembleBatchRenorm(nn.Module):
    """Batch renormalisation (Ioffe 2017) over the batch axis, per ensemble member, as CrossQ
    uses it in its critics (Bhatt et al., ICLR 2024).

    In training mode each member normalises with its batch's statistics, corrected towards the
    running ones by ``r = clip(σ_B/σ, 1/r_max, r_max)`` and ``d = clip((μ_B-μ)/σ, -d_max,
    d_max)`` (both without gradient); the corrections are off (r = 1, d = 0, plain batch norm)
    for the first ``warmup`` training-mode calls. Defaults are CrossQ's: momentum 0.99,
    warmup 100,000 calls, r_max 3, d_max 5, eps 0.001. Running statistics move by
    ``1 - momentum`` per call. In evaluation mode it uses the running statistics only.
    """

    def __init__(
        self,
        ensemble: int,
        dim: int,
        momentum: float = 0.99,
        warmup: int = 100_000,
        r_max: float = 3.0,
        d_max: float = 5.0,
        eps: float = 1e-3,
    ) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(ensemble, 1, dim))
        self.bias = nn.Parameter(torch.zeros(ensemble, 1, dim))
        self.register_buffer("running_mean", torch.zeros(ensemble, 1, dim))
        self.register_buffer("running_var", torch.ones(ensemble, 1, dim))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))
        self.momentum, self.warmup, self.r_max, self.d_max, self.eps = (
            momentum,
            warmup,
            r_max,
            d_max,
            eps,
        )

    @torch.no_grad()
    def reset_parameters(self) -> None:
        self.weight.fill_(1.0)
        self.bias.zero_()
        self.running_mean.zero_()
        self.running_var.fill_(1.0)
        self.steps.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            x = (x - self.running_mean) / (self.running_var + self.eps).sqrt()
            return x * self.weight + self.bias
        mean = x.mean(1, keepdim=True)
        var = x.var(1, keepdim=True, unbiased=False)
        std = (var + self.eps).sqrt()
        with torch.no_grad():
            running_std = (self.running_var + self.eps).sqrt()
            on = (self.steps >= self.warmup).to(x.dtype)  # no host sync: a 0/1 factor
            r = 1.0 + on * ((std / running_std).clamp(1 / self.r_max, self.r_max) - 1.0)
            d = on * ((mean - self.running_mean) / running_std).clamp(-self.d_max, self.d_max)
            self.running_mean.lerp_(mean.float(), 1.0 - self.momentum)
            self.running_var.lerp_(var.float(), 1.0 - self.momentum)
            self.steps += 1
        x = (x - mean) / std * r + d
        return x * self.weight + self.bias


class ResidualBlock(nn.Module):
    """SimBa's pre-LayerNorm inverted-bottleneck block: ``x + W2 ReLU(W1 LN(x))``, with ``W1``
    widening ``dim`` by :data:`SIMBA_EXPANSION` and ``W2`` narrowing it back (Lee et al. 2024)."""

    def __init__(self, ensemble: int, dim: int) -> None:
        super().__init__()
        self.norm = EnsembleLayerNorm(ensemble, dim)
        self.up = EnsembleLinear(ensemble, dim, SIMBA_EXPANSION * dim)
        self.down = EnsembleLinear(ensemble, SIMBA_EXPANSION * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.down(torch.relu(self.up(self.norm(x))))


class RunningNorm(nn.Module):
    """Per-dimension running mean and variance over every row it was shown (Chan et al.'s
    parallel update; no decay, so the statistics settle as data accumulate)."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.register_buffer("count", torch.zeros(()))
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("m2", torch.zeros(dim))
        self.eps = eps

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        n = x.shape[0]
        batch_mean = x.mean(0)
        batch_m2 = ((x - batch_mean) ** 2).sum(0)
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * (n / total)
        self.m2 += batch_m2 + delta**2 * (self.count * n / total)
        self.count.copy_(total)

    def std(self) -> torch.Tensor:
        # before any data: the identity map (count 0 gives var 1)
        var = torch.where(self.count > 1, self.m2 / (self.count - 1).clamp(min=1), 1.0)
        return (var + self.eps).sqrt()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std()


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
        self.style = style
        mods: list[nn.Module] = []
        if style == "simba":
            mods.append(EnsembleLinear(ensemble, in_dim, hidden))
            mods += [ResidualBlock(ensemble, hidden) for _ in range(layers)]
            mods.append(EnsembleLayerNorm(ensemble, hidden))
        else:
            if style == "batchrenorm":
                mods.append(EnsembleBatchRenorm(ensemble, in_dim))
            dim = in_dim
            for i in range(layers):
                mods.append(EnsembleLinear(ensemble, dim, hidden))
                if style == "paper" and i == 0:
                    mods += [EnsembleLayerNorm(ensemble, hidden), nn.Tanh()]
                elif style == "paper":
                    mods.append(nn.LeakyReLU())
                elif style == "layernorm":
                    mods += [EnsembleLayerNorm(ensemble, hidden), nn.ReLU()]
                elif style == "batchrenorm":
                    mods += [nn.ReLU(), EnsembleBatchRenorm(ensemble, hidden)]
                else:
                    mods.append(nn.ReLU())
                dim = hidden
        mods.append(EnsembleLinear(ensemble, hidden, out_dim))
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.ensemble, *x.shape)
        return self.net(x)


def reset_parameters(module: nn.Module) -> None:
    """Draw every parameter of ``module`` anew from its initialisation (and clear the running
    statistics of its normalisation layers): a reset in the sense of Nikishin et al. 2022."""
    if hasattr(module, "reset_parameters"):
        module.reset_parameters()
        return
    for child in module.children():
        reset_parameters(child)


def mlp_flops(in_dim: int, out_dim: int, hidden: int, layers: int, style: str = "relu") -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward pass of one member, per sample (the
    linear layers only)."""
    if style == "simba":
        block = 2 * 2 * hidden * SIMBA_EXPANSION * hidden
        return 2 * in_dim * hidden + layers * block + 2 * hidden * out_dim
    dims = [in_dim] + [hidden] * layers + [out_dim]
    return sum(2 * a * b for a, b in zip(dims[:-1], dims[1:]))
