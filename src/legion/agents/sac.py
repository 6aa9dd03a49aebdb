"""Soft actor-critic conditioned on a context vector: the learner every method builds on.

Actor π(a | s, c) is a tanh-squashed Gaussian; the twin critics Q(s, a, c) are one batched
ensemble with Polyak-averaged targets; the entropy temperature α is learned, one per task
(indexed by each transition's task id) or shared. The context c is whatever the method
supplies — the LEGION latent z, a one-hot task id, a language embedding — or nothing.

One update is one forward/backward over ``critic_loss + actor_loss + alpha_loss`` (plus the
method's auxiliary loss): the actor's path through the critics uses detached critic weights,
so each loss only produces gradients on its own parameters; then one fused Adam step over all
parameters and one fused ``lerp_`` for the targets. Nothing in the update synchronises with
the host: its statistics come back as one tensor.

Recipes (options of :class:`SACConfig`, each working under every method):

* ``style`` — the hidden layers (:mod:`legion.agents.networks`): the authors' ``paper``,
  ``relu``, ``layernorm`` (Lyle et al. 2024), ``simba`` (Lee et al. 2024), ``batchrenorm``
  (CrossQ); ``actor_hidden``/``actor_layers`` size the actor apart from the critics (SimBa:
  actor 1 block of 128, critics 2 blocks of 512);
* ``weight_decay`` — decoupled weight decay (AdamW, Loshchilov & Hutter 2019) on the networks,
  never on the temperatures (Lyle et al. 2024 pair it with LayerNorm; SimBa: 1e-2);
* ``running_obs_norm`` — running mean/variance normalisation of the observations (SimBa);
* ``target_network=False`` — CrossQ (Bhatt et al., ICLR 2024): no target critics; (s, a) and
  (s', a') go through the critics as one batch, so batch-renormalisation statistics see both;
  with ``policy_delay`` 3 and ``adam_beta1`` 0.5 as in their code;
* ``reset_every`` — every that many updates, actor, critics, targets, temperatures and the
  optimiser start afresh while the replay buffer stays (Nikishin et al. 2022; D'Oro et al.
  2023); with ``updates_per_step`` > 1 this is the high update-to-data regime of both papers
  and of BRO (Nauman et al. 2024).

``compile`` (``off``, ``default``, ``reduce-overhead``) runs the losses and their backward as
one graph of :func:`torch.compile` (LeanRL's recipe for SAC, which also captures CUDA graphs:
``reduce-overhead``); the optimiser step, target update and the methods' hooks stay eager.
Compiled kernels round differently and draw their noise from their own generator, so a
compiled run is reproducible but not bit-identical to an eager one.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call

from legion.agents.networks import (
    STYLES,
    EnsembleMLP,
    RunningNorm,
    mlp_flops,
    reset_parameters,
    weight_copies,
)

if TYPE_CHECKING:
    from legion.replay import TorchBatch

#: Values of ``SACConfig.compile``: eager, or a mode of :func:`torch.compile`
#: (``reduce-overhead`` captures CUDA graphs on a GPU).
COMPILE_MODES = ("off", "default", "reduce-overhead")

#: Names of the entries of the statistics tensor returned by :meth:`SAC.update`.
STAT_NAMES = ("critic_loss", "actor_loss", "alpha_loss", "aux_loss", "q", "entropy", "alpha")


@dataclass
class SACConfig:
    hidden: int = 256
    """Width of every hidden layer (actor and critics)."""
    layers: int = 2
    """Number of hidden layers."""
    style: str = "relu"
    """Hidden layers: one of ``legion.agents.networks.STYLES`` ('relu'; 'paper': the authors'
    Linear-LayerNorm-Tanh then Linear-LeakyReLU; 'layernorm'; 'simba'; 'batchrenorm')."""
    actor_hidden: int | None = None
    """The actor's width, if not ``hidden``."""
    actor_layers: int | None = None
    """The actor's hidden layers (or residual blocks), if not ``layers``."""
    batch_size: int = 128
    """Transitions per update."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak factor of the target critics."""
    lr: float = 3e-4
    """Adam learning rate (actor, critics and temperature)."""
    adam_beta1: float = 0.9
    """Adam's first-moment decay (CrossQ: 0.5)."""
    weight_decay: float = 0.0
    """Decoupled weight decay of actor and critics (AdamW when > 0); temperatures never."""
    alpha_init: float = 1.0
    """Initial entropy temperature."""
    alpha_per_task: bool = True
    """One temperature per task (indexed by the transition's task id) or one shared."""
    target_entropy: float | None = None
    """Entropy target; None means -|A|."""
    log_std_min: float = -20.0
    """Lower bound of the actor's log standard deviation."""
    log_std_max: float = 2.0
    """Upper bound of the actor's log standard deviation."""
    bf16: bool = False
    """Run forward and backward passes under bfloat16 autocast (AVX512-BF16/AMX CPUs, GPUs)."""
    bf16_weight_copies: bool = True
    """With ``bf16``: each linear layer casts its weight once per update (SAC's autocast
    region, ``networks.weight_copies``) and every pass reuses that cast, the critics' frozen
    pass in the actor loss included; False: autocast's own cache, which misses that pass.
    The same numbers either way; eager only (compiled graphs fuse casts)."""
    normalize_obs: bool = True
    """Map observation positions from the robot's workspace onto [-1, 1] (a fixed map)."""
    running_obs_norm: bool = False
    """Then standardise observations by running statistics of every sampled batch (SimBa)."""
    target_network: bool = True
    """Polyak-averaged target critics; False: CrossQ's joint pass without targets."""
    policy_delay: int = 1
    """Actor and temperature update once every this many critic updates (CrossQ: 3)."""
    reset_every: int = 0
    """Re-initialise actor, critics, temperatures and optimiser every this many updates,
    keeping the replay buffer (0: never)."""
    compile: str = "off"
    """The update's losses and backward through :func:`torch.compile`: one of
    :data:`COMPILE_MODES` ('reduce-overhead' also captures CUDA graphs on a GPU)."""


@contextlib.contextmanager
def _with_weight_copies(cast: torch.autocast) -> Iterator[None]:
    with cast, weight_copies():
        yield


class SAC:
    """Actor, twin critics, targets, temperatures and one optimiser, on one device."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        context_dim: int = 0,
        n_tasks: int = 1,
        config: SACConfig | None = None,
        device: str | torch.device = "cpu",
        obs_normalizer: tuple[Any, Any] | None = None,
    ) -> None:
        """``obs_normalizer``: ``(shift, scale)`` applied as ``(obs - shift) / scale`` when
        ``config.normalize_obs`` (see :func:`legion.tasks.env.obs_normalizer`)."""
        self.cfg = cfg = config or SACConfig()
        self.obs_dim, self.action_dim, self.context_dim = obs_dim, action_dim, context_dim
        self.device = torch.device(device)
        shift, scale = obs_normalizer if obs_normalizer is not None else (0.0, 1.0)
        if not cfg.normalize_obs:
            shift, scale = 0.0, 1.0
        self.obs_shift = torch.as_tensor(shift, dtype=torch.float32, device=self.device)
        self.obs_scale = torch.as_tensor(scale, dtype=torch.float32, device=self.device)
        if cfg.style not in STYLES:
            raise ValueError(f"unknown network style {cfg.style!r}; valid: {', '.join(STYLES)}")
        if cfg.style == "batchrenorm" and cfg.target_network:
            raise ValueError("style 'batchrenorm' is CrossQ's and needs target_network=False")
        if cfg.compile not in COMPILE_MODES:
            raise ValueError(f"unknown compile {cfg.compile!r}; valid: {', '.join(COMPILE_MODES)}")
        self.obs_norm = RunningNorm(obs_dim).to(self.device) if cfg.running_obs_norm else None
        in_dim = obs_dim + context_dim
        self.actor = EnsembleMLP(
            in_dim,
            2 * action_dim,
            hidden=cfg.actor_hidden or cfg.hidden,
            layers=cfg.actor_layers or cfg.layers,
            style=cfg.style,
            ensemble=1,
        ).to(self.device)
        net = dict(hidden=cfg.hidden, layers=cfg.layers, style=cfg.style)
        self.critic = EnsembleMLP(in_dim + action_dim, 1, ensemble=2, **net).to(self.device)
        self.critic_target: nn.Module | None = None
        self.n_alpha = n_tasks if cfg.alpha_per_task else 1
        self.log_alpha = nn.Parameter(torch.empty(self.n_alpha, device=self.device))
        self._init_alpha()
        self._copy_targets()
        self._batchnorm = cfg.style == "batchrenorm"
        self._eval_mode()
        self.updates = 0
        """Updates made so far (for ``policy_delay`` and ``reset_every``; checkpointed)."""
        self._actor_stats: dict[str, torch.Tensor] | None = None
        self.target_entropy = (
            float(-action_dim) if cfg.target_entropy is None else float(cfg.target_entropy)
        )
        self.extra_params: list[nn.Parameter] = []
        self.optimizer: torch.optim.Optimizer
        self.reset_optimizer()
        self._update_losses: Callable[..., dict[str, torch.Tensor]] = self.losses
        if cfg.compile != "off":
            # guards on the modules: a reset or a method's replaced networks recompile
            self._update_losses = torch.compile(self.losses, mode=cfg.compile)

    # ------------------------------------------------------------------ parameters

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        return {
            "actor": list(self.actor.parameters()),
            "critic": list(self.critic.parameters()),
            "alpha": [self.log_alpha],
        }

    def parameters(self) -> list[nn.Parameter]:
        return [p for group in self.parameter_groups().values() for p in group] + list(
            self.extra_params
        )

    def reset_optimizer(self) -> None:
        """A fresh Adam over all parameters (the paper re-creates it at every task switch);
        AdamW with decoupled decay on the networks when ``weight_decay`` > 0."""
        cfg = self.cfg
        fused = self.device.type in ("cpu", "cuda")
        betas = (cfg.adam_beta1, 0.999)
        if cfg.weight_decay > 0:
            decayed = [p for p in self.parameters() if p is not self.log_alpha]
            groups = [
                {"params": decayed, "weight_decay": cfg.weight_decay},
                {"params": [self.log_alpha], "weight_decay": 0.0},
            ]
            self.optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=betas, fused=fused)
        else:
            self.optimizer = torch.optim.Adam(
                self.parameters(), lr=cfg.lr, betas=betas, fused=fused
            )

    def _init_alpha(self) -> None:
        with torch.no_grad():
            self.log_alpha.fill_(math.log(self.cfg.alpha_init))

    def _copy_targets(self) -> None:
        if self.cfg.target_network:
            self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)

    def _eval_mode(self) -> None:
        """Acting, targets and the actor's path through the critics use running statistics
        (batch renormalisation); only the losses' own forward passes switch to training."""
        for m in (self.actor, self.critic, self.critic_target):
            if m is not None:
                m.eval()

    def reset(self) -> None:
        """Actor, critics, targets and temperatures drawn anew, and a fresh optimiser; the
        method's own parameters (``extra_params``) and the replay buffer are kept
        (Nikishin et al. 2022, "The primacy bias in deep RL": a full reset of the agent)."""
        reset_parameters(self.actor)
        reset_parameters(self.critic)
        self._init_alpha()
        self._copy_targets()
        self._eval_mode()
        self.reset_optimizer()

    def replace_networks(self, actor: nn.Module, critic: nn.Module) -> None:
        """Use other networks of the same call signature as the MLPs (e.g. FiLM- or
        CARE-conditioned ones): ``actor(x) -> (1, B, 2|A|)`` and ``critic(x) -> (2, B, 1)`` for
        ``x`` of shape ``(B, in)``. The targets are copied and Adam is re-created."""
        self.actor = actor.to(self.device)
        self.critic = critic.to(self.device)
        self._copy_targets()
        self._eval_mode()
        self.reset_optimizer()

    def add_parameters(self, params: list[nn.Parameter]) -> None:
        """Parameters a method wants trained by the same optimiser (e.g. a FiLM layer)."""
        self.extra_params.extend(params)
        self.reset_optimizer()

    # ------------------------------------------------------------------ policy

    def inputs(self, obs: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        """The networks' input: the normalised observation, then the context."""
        x = (obs - self.obs_shift) / self.obs_scale
        if self.obs_norm is not None:
            x = self.obs_norm(x)
        return x if context is None else torch.cat([x, context], dim=-1)

    def squash_log_std(self, raw: torch.Tensor) -> torch.Tensor:
        """The actor's raw log σ squashed smoothly into [log_std_min, log_std_max] (as the
        authors' code does)."""
        lo, hi = self.cfg.log_std_min, self.cfg.log_std_max
        return lo + 0.5 * (hi - lo) * (torch.tanh(raw) + 1.0)

    def _dist(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, raw = self.actor(x)[0].chunk(2, dim=-1)
        return mu, self.squash_log_std(raw)

    def sample_action(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised tanh-Gaussian sample and its log-probability (per row)."""
        mu, log_std = self._dist(x)
        u = mu + log_std.exp() * torch.randn_like(mu)
        # log N(u; mu, σ) - log|d tanh(u)/du|, the latter as 2(log 2 - u - softplus(-2u))
        logp = (-0.5 * ((u - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(
            -1
        ) - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), logp

    def distribution(
        self, obs: torch.Tensor, context: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's pre-tanh Gaussian (μ, log σ) of observations in contexts, with its
        graph (e.g. for a cloning term on the actor)."""
        with self._autocast():
            mu, log_std = self._dist(self.inputs(obs, context))
        return mu.float(), log_std.float()

    def q_values(
        self, obs: torch.Tensor, context: torch.Tensor | None, action: torch.Tensor
    ) -> torch.Tensor:
        """Every online critic's Q(s, a, c), shape (n_critics, B), with its graph."""
        x = torch.cat([self.inputs(obs, context), action], -1)
        with self._autocast():
            return self.critic(x).float().squeeze(-1)

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, context: torch.Tensor | None, deterministic: bool
    ) -> torch.Tensor:
        """Actions for a batch of observations: tanh(μ) if ``deterministic``, else a sample."""
        x = self.inputs(obs, context)
        with self._autocast():
            a = torch.tanh(self._dist(x)[0]) if deterministic else self.sample_action(x)[0]
        return a.float()

    def _autocast(self) -> contextlib.AbstractContextManager:
        cfg = self.cfg
        cast = torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=cfg.bf16)
        if cfg.bf16 and cfg.bf16_weight_copies and cfg.compile == "off":
            return _with_weight_copies(cast)
        return cast  # what torch.compile traces: autocast alone

    # ------------------------------------------------------------------ update

    def losses(
        self,
        batch: TorchBatch,
        context: torch.Tensor | None = None,
        next_context: torch.Tensor | None = None,
        actor: bool = True,
    ) -> dict[str, torch.Tensor]:
        """The SAC losses on one batch (each touches only its own parameters);
        ``context``/``next_context``: the method's contexts of ``batch.obs``/``batch.next_obs``.
        Without ``actor``, only the critic's (``policy_delay``)."""
        x = self.inputs(batch.obs, context)
        nx = self.inputs(batch.next_obs, next_context)
        reward, terminal = batch.reward, batch.terminal.float()
        task_id, action = batch.task.long(), batch.action
        log_alpha = self.log_alpha if self.log_alpha.numel() == 1 else self.log_alpha[task_id]
        alpha = log_alpha.detach().exp()
        with self._autocast():
            with torch.no_grad():
                next_a, next_logp = self.sample_action(nx)
            if self.critic_target is not None:
                with torch.no_grad():
                    q_next = self.critic_target(torch.cat([nx, next_a], -1))
                with self._training(self.critic):
                    q = self.critic(torch.cat([x, action], -1))
            else:
                # CrossQ: one pass of (s, a) and (s', a') through the critics in training mode
                both = torch.cat([torch.cat([x, action], -1), torch.cat([nx, next_a], -1)])
                with self._training(self.critic):
                    q, q_next = self.critic(both).split(x.shape[0], dim=1)
                q_next = q_next.detach()
            q = q.float().squeeze(-1)  # (2, B)
            v_next = q_next.float().min(0).values.squeeze(-1) - alpha * next_logp.float()
            target = reward + self.cfg.gamma * (1.0 - terminal) * v_next
            critic_loss = 0.5 * ((q - target) ** 2).mean(1).sum()
            out = {"critic_loss": critic_loss, "q": q.detach().mean(), "alpha": alpha.mean()}
            if not actor:
                return out

            with self._training(self.actor):
                pi, logp = self.sample_action(x)
            frozen = {k: v.detach() for k, v in self.critic.named_parameters()}
            q_pi = functional_call(self.critic, frozen, (torch.cat([x, pi], -1),))
            q_pi = q_pi.float().min(0).values.squeeze(-1)
            logp = logp.float()
            actor_loss = (alpha * logp - q_pi).mean()
        alpha_loss = -(log_alpha * (logp.detach() + self.target_entropy)).mean()
        out.update(actor_loss=actor_loss, alpha_loss=alpha_loss, entropy=-logp.detach().mean())
        return out

    @contextlib.contextmanager
    def _training(self, module: nn.Module):
        """``module`` in training mode for one forward pass (batch renormalisation only)."""
        if not self._batchnorm:
            yield
            return
        module.train()
        try:
            yield
        finally:
            module.eval()

    def update(
        self,
        batch: TorchBatch,
        context: torch.Tensor | None = None,
        next_context: torch.Tensor | None = None,
        auxiliary_loss: torch.Tensor | None = None,
        adjust_gradients: Callable[[], None] | None = None,
    ) -> torch.Tensor:
        """One gradient step; returns the statistics of :data:`STAT_NAMES` as one tensor
        (on a critic-only step of ``policy_delay``, the actor's of its last step)."""
        cfg = self.cfg
        if cfg.reset_every and self.updates and self.updates % cfg.reset_every == 0:
            self.reset()
        if self.obs_norm is not None:
            self.obs_norm.update((batch.obs - self.obs_shift) / self.obs_scale)
        actor = self.updates % cfg.policy_delay == 0
        if cfg.compile == "reduce-overhead":
            torch.compiler.cudagraph_mark_step_begin()  # the last step's outputs are done
        out = self._update_losses(batch, context, next_context, actor=actor)
        total = out["critic_loss"]
        if actor:
            total = total + out["actor_loss"] + out["alpha_loss"]
            # kept past later (critic-only) steps: copies, not a graph's reused outputs
            self._actor_stats = {
                k: out[k].detach().clone() for k in ("actor_loss", "alpha_loss", "entropy")
            }
        aux = torch.zeros((), device=self.device) if auxiliary_loss is None else auxiliary_loss
        self.optimizer.zero_grad(set_to_none=True)
        (total + aux).backward()
        if adjust_gradients is not None:
            adjust_gradients()
        self.optimizer.step()
        self.update_targets()
        self.updates += 1
        last = self._actor_stats
        zero = torch.zeros((), device=self.device)
        return torch.stack(
            [
                out["critic_loss"].detach(),
                last["actor_loss"] if last else zero,
                last["alpha_loss"] if last else zero,
                aux.detach().float(),
                out["q"],
                last["entropy"] if last else zero,
                out["alpha"],
            ]
        )

    @torch.no_grad()
    def update_targets(self) -> None:
        """Polyak averaging θ' ← θ' + τ(θ − θ'), one fused call (none without targets)."""
        if self.critic_target is None:
            return
        torch._foreach_lerp_(
            list(self.critic_target.parameters()), list(self.critic.parameters()), self.cfg.tau
        )

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
        }
        if self.critic_target is not None:
            state["critic_target"] = self.critic_target.state_dict()
        if self.obs_norm is not None:
            state["obs_norm"] = self.obs_norm.state_dict()
        if self._actor_stats is not None:
            state["actor_stats"] = dict(self._actor_stats)
        return state

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        if self.critic_target is not None:
            self.critic_target.load_state_dict(state["critic_target"])
        if self.obs_norm is not None:
            self.obs_norm.load_state_dict(state["obs_norm"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state.get("updates", 0))  # checkpoints before recipes: 0
        stats = state.get("actor_stats")
        self._actor_stats = {k: v.to(self.device) for k, v in stats.items()} if stats else None

    def update_flops(self, batch_size: int) -> int:
        """FLOPs of one update: critic forward on (s, a) and on (s', a') by the target,
        actor forward on s and s', critic forward on (s, π(s)); backward ≈ 2× forward for the
        networks that receive gradients (actor, online critic)."""
        cfg = self.cfg
        x = self.obs_dim + self.context_dim
        a_hidden, a_layers = cfg.actor_hidden or cfg.hidden, cfg.actor_layers or cfg.layers
        actor = mlp_flops(x, 2 * self.action_dim, a_hidden, a_layers, cfg.style)
        critic = 2 * mlp_flops(x + self.action_dim, 1, cfg.hidden, cfg.layers, cfg.style)
        forward = 2 * actor + 3 * critic  # actor(s), actor(s'), Q(s,a), Q'(s',a'), Q(s,π)
        backward = 2 * (actor + 2 * critic)  # actor, Q(s,a), Q(s,π) (input grads)
        return batch_size * (forward + backward)
