"""Knowledge-indexed output heads: one output layer of the actor and of each critic per
knowledge-space component, mixed by the component's responsibility for the row's z.

    f(x) = Σ_k p_k(z) · (W_k h(x) + b_k),   p_k(z) ∝ w_k N(z; m_k, Σ_k)

with ``h`` the network's shared hidden layers and ``z`` the latent inside its input. The
knowledge space (:mod:`legion.knowledge`) already files each task's latents in its own
component; giving each component its own output layer keeps the last layer of one task's
skill out of the gradients of another's, while the hidden layers stay shared (multi-head
continual RL, as Continual World's networks have one head per task; here the heads are
indexed by inferred knowledge, not by a given task id). Responsibilities are constants for
the gradient; with ``legion.assignment=hard`` they are one-hot.

The heads are preallocated (``legion.heads`` slots, fixed shapes for checkpoints and the
optimiser); a :class:`HeadRouter` maps component ids to slots. Before the first fit every row
uses slot 0, so with one component the network is exactly the single-head one. When a refit
brings a new component, it gets the next free slot, initialised as a copy of the slot its mean
was using, so the policy is continuous there; the other slots do not change.
"""

from __future__ import annotations

import torch
from torch import nn

from legion.agents.legion.model import gaussian_log_scores
from legion.agents.networks import EnsembleLinear, EnsembleMLP, reset_parameters


class HeadRouter:
    """Each row's weights over the head slots, from the z inside the network's input.

    Shared by the actor, the critics and the targets (a deep copy of a network keeps the same
    router, so that targets follow the same knowledge space)."""

    def __init__(self, n_slots: int, z_slice: slice, hard: bool = False) -> None:
        self.n_slots = n_slots
        self.z_slice = z_slice
        self.hard = hard
        self.components: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self.slots: torch.Tensor | None = None  # (K,) slot of each component
        self.ids: list[int] = []  # component ids, in the order of ``slots``
        self.owner: dict[int, int] = {}  # component id -> slot

    def __deepcopy__(self, memo) -> HeadRouter:
        return self

    def weights(self, x: torch.Tensor) -> torch.Tensor:
        """(B, n_slots) weights of each row (rows of ``x``, (B, in) or (E, B, in))."""
        z = (x[0] if x.dim() == 3 else x)[:, self.z_slice].detach().float()
        out = torch.zeros(z.shape[0], self.n_slots, device=z.device, dtype=x.dtype)
        if self.components is None:
            out[:, 0] = 1.0
            return out
        scores = gaussian_log_scores(z, *self.components)
        p = torch.softmax(scores, dim=1)
        if self.hard:
            p = torch.nn.functional.one_hot(p.argmax(1), p.shape[1]).to(p.dtype)
        return out.index_add_(1, self.slots, p.to(x.dtype))

    def assign(
        self,
        ids: list[int],
        components: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    ) -> list[tuple[int, int]]:
        """Route a refit's components (ids and (means, covariances, log weights)); returns
        ``(new slot, slot copied from)`` for each new component that got a free slot."""
        copies = []
        means = components[0]
        for k, cid in enumerate(ids):
            if cid in self.owner:
                continue
            # the slot the new component's mean was using under the previous routing
            before = self.weights(_rows_with_z(means[k : k + 1], self.z_slice))
            source = int(before[0].argmax())
            used = set(self.owner.values())
            free = [s for s in range(self.n_slots) if s not in used]
            if not self.owner:  # the first fit: its first component keeps slot 0
                free = [0] + [s for s in free if s != 0]
            if free:
                slot = free[0]
                if slot != source:
                    copies.append((slot, source))
            else:  # no slot left: share the one it was using
                slot = source
            self.owner[cid] = slot
        self.ids = list(ids)
        self.slots = torch.as_tensor([self.owner[c] for c in ids], device=means.device)
        self.components = components
        return copies

    def state(self) -> dict:
        return {"owner": {str(k): v for k, v in self.owner.items()}}

    def load(self, state: dict) -> None:
        self.owner = {int(k): int(v) for k, v in state["owner"].items()}


def _rows_with_z(z: torch.Tensor, z_slice: slice) -> torch.Tensor:
    """An input row holding ``z`` at its slice (the rest zeros): what the router reads."""
    x = torch.zeros(z.shape[0], z_slice.stop, device=z.device, dtype=z.dtype)
    x[:, z_slice] = z
    return x


class KnowledgeHeads(nn.Module):
    """An :class:`EnsembleMLP`'s hidden layers with its output layer replicated per slot."""

    def __init__(self, base: EnsembleMLP, router: HeadRouter) -> None:
        super().__init__()
        layers = list(base.net)
        last = layers[-1]
        assert isinstance(last, EnsembleLinear)
        self.ensemble = base.ensemble
        self.trunk = nn.Sequential(*layers[:-1])
        n = router.n_slots
        # every slot starts as the base network's output layer
        self.weight = nn.Parameter(last.weight.detach().clone().unsqueeze(0).repeat(n, 1, 1, 1))
        self.bias = nn.Parameter(last.bias.detach().clone().unsqueeze(0).repeat(n, 1, 1, 1))
        self.router = router

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.router.weights(x)  # (B, H)
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.ensemble, *x.shape)
        h = self.trunk(x)  # (E, B, hidden)
        heads = torch.einsum("ebi,heio->hebo", h, self.weight) + self.bias  # (H, E, B, out)
        return torch.einsum("hebo,bh->ebo", heads, w)

    @torch.no_grad()
    def copy_slot(self, dst: int, src: int) -> None:
        self.weight[dst].copy_(self.weight[src])
        self.bias[dst].copy_(self.bias[src])

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Hidden layers drawn anew and one new output layer copied into every slot."""
        reset_parameters(self.trunk)
        layer = EnsembleLinear(self.ensemble, self.weight.shape[2], self.weight.shape[3])
        self.weight.copy_(layer.weight.to(self.weight.device).expand_as(self.weight))
        self.bias.copy_(layer.bias.to(self.bias.device).expand_as(self.bias))
