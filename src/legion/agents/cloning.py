"""Behaviour cloning of earlier skills on stored states (the mechanism of ClonEx-SAC).

Wołczyk et al. 2022, "Disentangling transfer in continual reinforcement learning" (NeurIPS),
keep, at every task switch, a sample of the finished task's states together with what the
actor (and optionally the critics) output on them, and add to every later update a term that
pulls the current networks back toward those outputs on a minibatch of the stored states:

    L_BC = λ_π · E_s [ KL(π_old(· | s) ‖ π(· | s)) ]
         + λ_Q · E_(s,a) [ Σ_i (Q_i(s, a) − Q_i^old(s, a))² ]

Facts taken from the authors' public code (``ClonExSAC``): the memory is drawn from the replay
buffer when a task ends, a fixed number of examples per task; the targets are the networks'
outputs at that moment, stored with the states; the actor term is a KL from the stored
distribution to the current one; critic regularisation is a switch (their
``regularize_critic``), an MSE of each critic's prediction to its stored one.

The KL is between the actor's pre-tanh Gaussians: tanh is a bijection, so it equals the KL of
the squashed action distributions (:func:`gaussian_kl`).

This module knows no method: :class:`CloneMemory` stores rows and draws minibatches of them;
the method supplies the context of the stored states (for LEGION, z from its current encoder)
and which rows count (:func:`cloning_losses`' ``weight``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from legion.agents.sac import SAC


def gaussian_kl(
    mu_p: torch.Tensor, log_std_p: torch.Tensor, mu_q: torch.Tensor, log_std_q: torch.Tensor
) -> torch.Tensor:
    """KL(p ‖ q) of diagonal Gaussians, per row (summed over the last dimension):

    Σ_d [ log σ_q − log σ_p + (σ_p² + (μ_p − μ_q)²) / (2 σ_q²) − ½ ].
    """
    var_p = torch.exp(2.0 * log_std_p)
    var_q = torch.exp(2.0 * log_std_q)
    return (log_std_q - log_std_p + (var_p + (mu_p - mu_q) ** 2) / (2.0 * var_q) - 0.5).sum(-1)


@dataclass
class CloneRows:
    """A minibatch of stored rows: states, actions, and the networks' outputs on them when
    their task ended (actor μ and log σ, the critics' Q), and each row's task."""

    obs: torch.Tensor
    action: torch.Tensor
    mu: torch.Tensor
    log_std: torch.Tensor
    q: torch.Tensor  # (B, n_critics)
    task: torch.Tensor  # (B,) long


class CloneMemory:
    """Up to ``per_task`` stored rows for each of ``n_tasks`` tasks, preallocated on
    ``device``; a task's rows are replaced when it ends again (a second loop)."""

    def __init__(
        self,
        n_tasks: int,
        per_task: int,
        obs_dim: int,
        action_dim: int,
        n_critics: int = 2,
        device: torch.device | str = "cpu",
        seed: int | Sequence[int] = 0,
    ) -> None:
        self.n_tasks, self.per_task = n_tasks, per_task
        size = n_tasks * per_task
        f = dict(dtype=torch.float32, device=device)
        self.obs = torch.zeros(size, obs_dim, **f)
        self.action = torch.zeros(size, action_dim, **f)
        self.mu = torch.zeros(size, action_dim, **f)
        self.log_std = torch.zeros(size, action_dim, **f)
        self.q = torch.zeros(size, n_critics, **f)
        self.task = torch.arange(n_tasks, device=device).repeat_interleave(per_task)
        self.count = np.zeros(n_tasks, dtype=np.int64)
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return int(self.count.sum())

    def store(
        self,
        task: int,
        obs: torch.Tensor,
        action: torch.Tensor,
        mu: torch.Tensor,
        log_std: torch.Tensor,
        q: torch.Tensor,
    ) -> None:
        """Replace task ``task``'s rows by these (at most ``per_task``; ``q`` is (n, n_critics))."""
        n = min(int(obs.shape[0]), self.per_task)
        lo = task * self.per_task
        for dst, src in (
            (self.obs, obs),
            (self.action, action),
            (self.mu, mu),
            (self.log_std, log_std),
            (self.q, q),
        ):
            dst[lo : lo + n] = src[:n].detach().to(dst.dtype)
        self.count[task] = n

    def sample(self, n: int, exclude: int | None = None) -> CloneRows | None:
        """``n`` rows drawn uniformly, with replacement, from the stored rows of every task
        but ``exclude`` (the task being learned); None when there are none."""
        counts = self.count.copy()
        if exclude is not None:
            counts[exclude] = 0
        total = int(counts.sum())
        if total == 0:
            return None
        u = self.rng.integers(0, total, size=n)
        ends = np.cumsum(counts)
        task = np.searchsorted(ends, u, side="right")
        row = u - (ends[task] - counts[task])
        idx = torch.as_tensor(task * self.per_task + row, device=self.obs.device)
        return CloneRows(
            self.obs[idx],
            self.action[idx],
            self.mu[idx],
            self.log_std[idx],
            self.q[idx],
            self.task[idx],
        )

    def state_dict(self) -> dict[str, Any]:
        keep = np.concatenate(
            [np.arange(t * self.per_task, t * self.per_task + c) for t, c in enumerate(self.count)]
        )
        rows = torch.as_tensor(keep, dtype=torch.long, device=self.obs.device)
        return {
            "count": self.count.tolist(),
            "rng": self.rng.bit_generator.state,
            **{k: getattr(self, k)[rows].clone() for k in ("obs", "action", "mu", "log_std", "q")},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        count = np.asarray(state["count"], dtype=np.int64)
        if count.shape != self.count.shape or (count > self.per_task).any():
            from legion.errors import LegionError

            raise LegionError(
                f"the checkpoint's cloning memory holds {count.tolist()} rows per task, which "
                f"does not fit {self.n_tasks} tasks of {self.per_task} rows"
            )
        offset = 0
        for t, c in enumerate(count.tolist()):
            lo = t * self.per_task
            for k in ("obs", "action", "mu", "log_std", "q"):
                getattr(self, k)[lo : lo + c] = state[k][offset : offset + c].to(self.obs.device)
            offset += c
        self.count = count
        self.rng.bit_generator.state = state["rng"]


@torch.no_grad()
def snapshot_outputs(
    sac: SAC, obs: torch.Tensor, context: torch.Tensor | None, action: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The targets of later cloning: the actor's (μ, log σ) and the critics' Q(s, a) (rows
    × critics) on stored states, with the context they have now."""
    mu, log_std = sac.distribution(obs, context)
    q = sac.q_values(obs, context, action).T
    return mu, log_std, q


def cloning_losses(
    sac: SAC,
    rows: CloneRows,
    context: torch.Tensor | None,
    weight: torch.Tensor | None = None,
    critic: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(actor term, critic term) on a minibatch of stored rows: the mean over rows of
    KL(π_old ‖ π) and of Σ_i (Q_i − Q_i^old)², each row weighted by ``weight`` (1 or 0: whether
    it counts; the mean is over the rows that count). Gradients reach only the actor's
    parameters through the first term and only the critics' through the second (the context
    is taken as given); the critic term is zero (and untouched) without ``critic``."""
    mu, log_std = sac.distribution(rows.obs, context)
    kl = gaussian_kl(rows.mu, rows.log_std, mu, log_std)
    w = torch.ones_like(kl) if weight is None else weight.to(kl.dtype)
    denom = w.sum().clamp_min(1.0)
    actor_term = (w * kl).sum() / denom
    if not critic:
        return actor_term, torch.zeros((), device=kl.device)
    q = sac.q_values(rows.obs, context, rows.action).T  # (B, n_critics)
    critic_term = (w * ((q - rows.q) ** 2).sum(-1)).sum() / denom
    return actor_term, critic_term
