"""The LEGION agent as a method of the lifelong learner (``--agent legion``).

Upstream, a task encoder q(z | s, I) conditioned on the task's language embedding, a language
decoder and a dynamics decoder trained with eq. (12) on their own schedule and optimiser; a
Dirichlet-process knowledge space refit on the encoder's latents on another schedule and held
fixed in between (alternating optimisation), whose components the KL of eq. (11) pulls the
latents towards. Downstream, the learner's SAC with actor and critics on concat(s, z),
per-task temperatures and optimisers re-created at every task switch.

Hooks used (:mod:`legion.agents.method`): ``contexts`` returns z for every SAC batch (one
encoder pass over concat(obs, next_obs), under ``no_grad`` when z is detached), ``context``
and ``act`` for every action; ``after_update`` runs the encoder/decoder update every
``upstream_every`` env steps and the knowledge-space refits; ``on_task_start`` re-creates
the upstream optimiser and restarts the refit schedule; ``on_task_end`` compares the z modes
and records the loops.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from legion.agents.cloning import CloneMemory, cloning_losses, snapshot_outputs
from legion.agents.legion.config import Z_MODES, LegionConfig
from legion.agents.legion.heads import HeadRouter, KnowledgeHeads
from legion.agents.legion.model import UpstreamModel, gaussian_log_scores
from legion.agents.legion.record import KnowledgeRecord, summarize_refit
from legion.agents.legion.runfiles import (
    UPSTREAM_FIELDS,
    append_upstream_row,
    trim_run_files,
    write_probe,
    write_z_modes,
)
from legion.agents.legion.schedule import UpstreamSchedule
from legion.agents.method import Method, TaskVisit, register
from legion.errors import LegionError, NonFiniteError

if TYPE_CHECKING:
    from legion.agents.contract import LearnerView
    from legion.replay import TorchBatch
    from legion.train.config import TrainConfig


@register
class Legion(Method):
    """LEGION: language-conditioned task encoder, generative modules and a knowledge-space
    KL driving a z-conditioned SAC (paper, Fig. 5a; eqs. (11)–(12))."""

    name = "legion"
    help = "LEGION: task encoder + decoders + DPMM knowledge space, SAC on concat(s, z)"
    reset_optimizer = True
    reset_buffer = False
    modes = ("lifelong", "multitask")

    def __init__(self, config: LegionConfig | None = None) -> None:
        super().__init__()
        self._given = config
        self.cfg: LegionConfig = config or LegionConfig()
        self.model: UpstreamModel | None = None
        self.dpmm = None
        self._components: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._forced_mode: str | None = None
        self.schedule = self._make_schedule()  # checkpointed
        self.n_upstream = 0
        self.n_refits = 0
        self.z_mode_rows: list[dict[str, Any]] = []
        self.probe_rows: list[dict[str, Any]] = []
        self._forced_task: int | None = None
        self.loops: list[dict[str, Any]] = []
        self.last_refit: dict[str, Any] | None = None
        self.memory: CloneMemory | None = None
        self.router: HeadRouter | None = None
        self._current_components = torch.zeros(0, dtype=torch.long)

    # ------------------------------------------------------------------ construction

    def configure(self, train_cfg: TrainConfig) -> None:
        """The run's ``legion`` section, unless a config was given to the constructor."""
        if self._given is None:
            self.cfg = getattr(train_cfg, "legion", None) or LegionConfig()
            self.schedule = self._make_schedule()

    def _make_schedule(self) -> UpstreamSchedule:
        cfg = self.cfg
        return UpstreamSchedule(cfg.upstream_every, cfg.first_fit_step, cfg.refit_every)

    def context_dim(self, obs_dim: int, n_tasks: int) -> int:
        self.obs_dim, self.n_tasks = obs_dim, n_tasks
        return self.cfg.z_dim

    def setup(self, learner: LearnerView) -> None:
        from legion.knowledge import DPMM

        super().setup(learner)
        cfg = self.cfg
        sac = learner.sac
        if sac.context_dim != cfg.z_dim:
            raise LegionError(
                f"the SAC was built for a context of {sac.context_dim}, but legion.z_dim is "
                f"{cfg.z_dim}: build the method and its SAC with legion.agents.policy.build_policy"
            )
        self.device = learner.device
        self.tasks = list(learner.tasks)
        side = self._side_table(learner)
        self.model = UpstreamModel(
            sac.obs_dim, sac.action_dim, side, cfg, obs_map=_workspace_map(learner.cfg.obs_layout)
        ).to(self.device)
        self.optimizer = self._make_optimizer()
        self.dpmm = DPMM(cfg.dpmm) if cfg.knowledge_space else None
        if cfg.heads:
            self.router = HeadRouter(
                cfg.heads, slice(sac.obs_dim, sac.obs_dim + cfg.z_dim), cfg.assignment == "hard"
            )
            sac.replace_networks(
                KnowledgeHeads(sac.actor, self.router), KnowledgeHeads(sac.critic, self.router)
            )
        if not cfg.detach_z:
            sac.add_parameters(self.model.encoder_parameters())
        self._stats = torch.zeros(6, device=self.device)
        self._n_stats = 0
        if cfg.cloning:
            self.memory = CloneMemory(
                self.n_tasks,
                cfg.clone_samples,
                sac.obs_dim,
                sac.action_dim,
                device=self.device,
                seed=[int(learner.cfg.seed), 1],
            )
        self._current_components = torch.zeros(0, dtype=torch.long, device=self.device)

    def _side_table(self, learner: LearnerView) -> torch.Tensor:
        cfg = self.cfg
        if cfg.task_input == "onehot":
            table = np.eye(len(self.tasks), dtype=np.float32)
        else:
            from legion.language import task_vectors

            table = task_vectors(
                self.tasks,
                learner.catalogue,
                encoder=cfg.language_encoder,
                mode=cfg.language_mode,
            )
        return torch.as_tensor(table, dtype=torch.float32, device=self.device)

    def _make_optimizer(self) -> torch.optim.Optimizer:
        assert self.model is not None
        params = self.model.encoder_parameters() + self.model.decoder_parameters()
        fused = self.device.type in ("cpu", "cuda")
        return torch.optim.Adam(params, lr=self.cfg.upstream_lr, fused=fused)

    def describe(self) -> dict[str, Any]:
        cfg = self.cfg
        n_params = 0
        if self.model is not None:
            n_params = sum(
                p.numel() for p in self.model.encoder_parameters() + self.model.decoder_parameters()
            )
        return {
            **super().describe(),
            "parts": cfg.parts(),
            "off": cfg.parts_off(),
            "z_dim": cfg.z_dim,
            "z_mode": cfg.z_mode,
            "eval_z_mode": cfg.eval_z_mode,
            "detach_z": cfg.detach_z,
            "heads": cfg.heads,
            "upstream_parameters": n_params,
            "cloning": (
                {
                    "actor_weight": cfg.clone_weight,
                    "critic_weight": cfg.clone_critic_weight,
                    "samples_per_task": cfg.clone_samples,
                    "batch_size": cfg.clone_batch_size,
                    "index": cfg.clone_index,
                }
                if cfg.cloning
                else None
            ),
        }

    # ------------------------------------------------------------------ context

    def act(
        self,
        obs: torch.Tensor,
        task_id: torch.Tensor,
        deterministic: bool,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Actions: deterministic ones (evaluation) use ``eval_z_mode``, sampled ones
        (training) ``z_mode``; ``noise`` (the evaluator's per-episode draws) is the
        reparameterisation noise of a sampled z."""
        assert self.learner is not None
        mode = self.cfg.eval_z_mode if deterministic else self.cfg.z_mode
        if self._forced_task is not None:  # the probe: every row under one task's latent
            task_id = torch.full_like(task_id, self._forced_task)
        with torch.no_grad():
            mu, logvar = self.model.encode(obs, task_id)
            z = self.form_z(mu, logvar, self._forced_mode or mode, eps=noise)
        return self.learner.sac.act(obs, z, deterministic)

    def evaluation_z_mode(self) -> str:
        return self._forced_mode or self.cfg.eval_z_mode

    def evaluation_noise(self) -> int:
        return self.cfg.z_dim if self.evaluation_z_mode() == "sample" else 0

    def context(self, obs: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        """z of observations outside a SAC update (acting, other methods' batches): no
        gradient, in the forced or the training z mode."""
        with torch.no_grad():
            return self.latent(obs, task_id, self._forced_mode or self.cfg.z_mode)

    def contexts(self, batch: TorchBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """z of a SAC batch's observations and next observations, from one encoder pass over
        concat(obs, next_obs); with ``detach_z=false`` the pass keeps its graph, so SAC's
        losses reach the encoder."""
        n = batch.obs.shape[0]
        tid = batch.task.long()
        x = torch.cat([batch.obs, batch.next_obs])
        with torch.set_grad_enabled(not self.cfg.detach_z):
            z = self.latent(x, torch.cat([tid, tid]), self.cfg.z_mode)
        return z[:n], z[n:]

    def latent(self, obs: torch.Tensor, task_id: torch.Tensor, mode: str) -> torch.Tensor:
        """z for observations of the given tasks: ``sample`` (reparameterised), ``mean``, or
        ``recall`` (the mean of the component most responsible for the encoder's mean; the
        mean itself before the first fit)."""
        assert self.model is not None
        mu, logvar = self.model.encode(obs, task_id)
        return self.form_z(mu, logvar, mode)

    def latent_from_side(self, obs: torch.Tensor, side: torch.Tensor, mode: str) -> torch.Tensor:
        """z for observations with explicit side-information rows (an instruction embedded at
        run time, deployment) instead of task ids."""
        assert self.model is not None
        mu, logvar = self.model.encode_side(obs, side)
        return self.form_z(mu, logvar, mode)

    def form_z(
        self,
        mu: torch.Tensor,
        logvar: torch.Tensor,
        mode: str,
        generator: torch.Generator | None = None,
        component: torch.Tensor | None = None,
        eps: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """z from the encoder's mean and log-variance in one of the z modes: ``sample``
        (reparameterised; the noise is ``eps`` when given, else drawn from ``generator``
        when given), ``recall`` (the most responsible component's mean, ``component`` when
        the caller has it already; the mean itself before the first fit) or ``mean``."""
        if mode == "sample":
            if eps is not None:
                eps = eps.to(device=mu.device, dtype=mu.dtype)
            elif generator is not None:
                eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            return UpstreamModel.reparameterize(mu, logvar, eps)
        if mode == "recall" and self._components is not None:
            return self.recall(mu, component)
        return mu

    def recall(self, z: torch.Tensor, component: torch.Tensor | None = None) -> torch.Tensor:
        """Snap each row to the mean of its most responsible knowledge component (given as
        ``component``, the rows' :meth:`component_index`, or computed here)."""
        k = self.component_index(z) if component is None else component
        assert self._components is not None and k is not None
        return self._components[0][k]

    def component_index(self, z: torch.Tensor) -> torch.Tensor | None:
        """Index of each row's most responsible knowledge component (the largest
        w_k N(z; m_k, Σ_k)), or None before the first fit."""
        if self._components is None:
            return None
        means, covs, log_w = self._components
        return gaussian_log_scores(z.detach(), means, covs, log_w).argmax(1)

    # ------------------------------------------------------------------ schedule

    def on_task_start(self, visit: TaskVisit) -> None:
        self.optimizer = self._make_optimizer()
        self.schedule.start_task()
        if self.memory is not None and self.cfg.clone_index == "component":
            self._place_current_task(visit)

    def after_update(self, batch: TorchBatch) -> None:
        learner = self.learner
        assert learner is not None
        g = learner.pos.global_step
        if self.schedule.upstream_due(g):
            self.upstream_update(batch)
        if self.dpmm is not None and self.schedule.refit_due(learner.pos.step):
            self.refit()
        if g % learner.cfg.log_every == 0:
            self._flush_upstream(g)

    # ------------------------------------------------------------------ upstream training

    def _responsibilities(self, z: torch.Tensor) -> torch.Tensor:
        assert self.dpmm is not None
        p = self.dpmm.predict_proba(z.detach().double().cpu().numpy())
        if self.cfg.assignment == "hard":
            p = np.eye(p.shape[1])[p.argmax(1)]
        return torch.as_tensor(p, dtype=z.dtype, device=z.device)

    def upstream_losses(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        task_id: torch.Tensor,
        eps: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """The terms of eq. (12) on a batch, against the current knowledge space."""
        assert self.model is not None
        comps = None if self._components is None else self._components[:2]
        return self.model.losses(
            obs,
            action,
            next_obs,
            task_id,
            components=comps,
            responsibilities=self._responsibilities,
            eps=eps,
        )

    def upstream_update(self, batch: TorchBatch) -> dict[str, torch.Tensor]:
        """One gradient step of the encoder and decoders (the knowledge space held fixed)."""
        assert self.model is not None and self.learner is not None
        n = self.cfg.upstream_batch_size
        if n:
            batch = self.learner.buffer.sample(n, record=False).to_torch(self.device)
        tid = batch.task.long()
        if self.cfg.obs_norm == "running":
            self.model.norm.update(torch.cat([batch.obs, batch.next_obs]))
        out = self.upstream_losses(batch.obs, batch.action, batch.next_obs, tid)
        self.optimizer.zero_grad(set_to_none=True)
        out["total"].backward()
        self.optimizer.step()
        self._stats += torch.stack(
            [out[k].detach() for k in ("total", "dyn", "embed", "kl", "z_std", "mu_norm")]
        )
        self._n_stats += 1
        self.n_upstream += 1
        return out

    def _flush_upstream(self, step: int) -> None:
        if self._n_stats == 0:
            return
        learner = self.learner
        assert learner is not None
        mean = (self._stats / self._n_stats).tolist()
        if not all(np.isfinite(mean)):
            bad = UPSTREAM_FIELDS[2 + int(np.flatnonzero(~np.isfinite(mean))[0])]
            raise NonFiniteError(
                f"non-finite upstream {bad} loss at env step {step:,} (task "
                f"{self._visit().task!r}); the run stopped, its last checkpoint is intact"
            )
        append_upstream_row(learner.run.path, step, self._visit().task, mean, self._n_stats)
        self._stats.zero_()
        self._n_stats = 0

    def _visit(self) -> TaskVisit:
        learner = self.learner
        assert learner is not None
        return learner.schedule[min(learner.pos.visit, len(learner.schedule) - 1)]

    # ------------------------------------------------------------------ knowledge space

    @torch.no_grad()
    def sample_latents(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` transitions drawn uniformly from the buffer and the encoder's sampled latents
        of them: (z (n, D) float64, task index (n,))."""
        assert self.model is not None and self.learner is not None
        b = self.learner.buffer.sample_uniform(n)
        obs = torch.as_tensor(b.obs, device=self.device)
        tid = torch.as_tensor(b.task, dtype=torch.long, device=self.device)
        z = self.latent(obs, tid, "sample")
        return z.double().cpu().numpy(), b.task.astype(np.int64)

    def refit(self) -> dict[str, Any]:
        """Refit the knowledge space on latents of the current encoder (warm start)."""
        assert self.dpmm is not None and self.learner is not None
        cfg, learner = self.cfg, self.learner
        t0 = time.perf_counter()
        z, task = self.sample_latents(cfg.refit_samples)
        recall = self._recall_before_refit(z, task)
        if cfg.memo == "task":
            for t in np.unique(task):
                rows = task == t
                key = self.tasks[int(t)]
                if rows.sum() < cfg.refit_min_points and (
                    self.dpmm.is_fitted and key in self.dpmm.batches
                ):
                    continue
                self.dpmm.partial_fit(z[rows], batch=key)
        else:
            self.dpmm.partial_fit(z, batch="buffer")
        self._cache_components()
        if self.memory is not None:
            cur = self._visit().index
            self._current_components = self._components_of(z[task == cur])
        self.n_refits += 1
        seconds = time.perf_counter() - t0
        visit = self._visit()
        step = learner.pos.global_step
        summary = summarize_refit(self.dpmm, z, task, self.tasks)
        meta = {
            "visit": learner.pos.visit,
            "loop": visit.loop,
            "position": visit.position,
            "task": visit.task,
            "step_in_task": learner.pos.step,
            "refit": self.n_refits,
            "seconds": seconds,
            "memo_batches": [str(k) for k in self.dpmm.batches],
            "recall_before_refit": recall,
            "parts": cfg.parts(),
            "off": cfg.parts_off(),
        }
        KnowledgeRecord(learner.run.path).write_refit(
            step, meta, summary, self.dpmm, z, task, self.tasks, cfg.record_per_task
        )
        purity = ", ".join(f"{t} {v['purity']:.2f}" for t, v in summary["tasks"].items())
        learner.run.log(
            f"knowledge space refit at step {step:,}: K = {summary['n_components']} "
            f"components; purity {purity} ({seconds:.2f} s)"
        )
        self.last_refit = {
            "step": step,
            "n_components": summary["n_components"],
            "task_components": {t: v["component_id"] for t, v in summary["tasks"].items()},
            "component_ids": [c["id"] for c in summary["components"]],
            "owners": {
                str(c["id"]): next(iter(c["tasks"])) for c in summary["components"] if c["tasks"]
            },
        }
        return summary

    def _recall_before_refit(self, z: np.ndarray, task: np.ndarray) -> dict[str, float]:
        """For every task in the sample, the share of its new latents that the knowledge
        space *before* this refit assigns to components that task held at the previous refit
        (1.0: the task's knowledge is recalled; 0.0 for a task seen for the first time)."""
        if self.dpmm is None or not self.dpmm.is_fitted or self.last_refit is None:
            return {}
        owners = self.last_refit.get("owners", {})
        ids = self.dpmm.component_ids_[self.dpmm.predict(z)]
        out = {}
        for t in np.unique(task):
            name = self.tasks[int(t)]
            mine = ids[task == t]
            out[name] = float(np.mean([owners.get(str(int(i))) == name for i in mine]))
        return out

    def _cache_components(self) -> None:
        if self.dpmm is None or not self.dpmm.is_fitted:
            self._components = None
            return
        means, covs = self.dpmm.component_tensors(self.device, torch.float32)
        log_w = torch.as_tensor(np.log(self.dpmm.weights_), dtype=torch.float32).to(self.device)
        self._components = (means, covs, log_w)
        if self.router is not None:
            self._route()

    def _route(self) -> None:
        """Give the knowledge space's components their head slots; a new component's slot
        starts as a copy of the slot its mean was using (actor, critics and targets)."""
        assert self.router is not None and self._components is not None and self.learner
        ids = [int(i) for i in self.dpmm.component_ids_]
        sac = self.learner.sac
        nets = [n for n in (sac.actor, sac.critic, sac.critic_target) if n is not None]
        for dst, src in self.router.assign(ids, self._components):
            for net in nets:
                net.copy_slot(dst, src)

    # ------------------------------------------------------------------ cloning

    def _clone_z_mode(self) -> str:
        """z of the stored states on both sides of the cloning term: the evaluation's z mode
        when it is deterministic, else the encoder's mean (so that the targets are fixed)."""
        return self.cfg.eval_z_mode if self.cfg.eval_z_mode != "sample" else "mean"

    def _components_of(self, z: np.ndarray | torch.Tensor) -> torch.Tensor:
        """The knowledge-space components holding at least 10 % of these latents (indices
        into the cached components; empty before the first fit or without latents)."""
        empty = torch.zeros(0, dtype=torch.long, device=self.device)
        if self._components is None or len(z) == 0:
            return empty
        z = torch.as_tensor(z, dtype=torch.float32, device=self.device)
        k = self.component_index(z)
        share = torch.bincount(k, minlength=self._components[0].shape[0]).float() / len(k)
        return torch.nonzero(share >= 0.1).flatten()

    @torch.no_grad()
    def _place_current_task(self, visit: TaskVisit) -> None:
        """The components a task occupies when its visit begins: those of its stored
        transitions (a task seen before), else none until its first fit."""
        assert self.learner is not None
        self._current_components = self._components_of([])
        have = self.learner.buffer.task_counts().get(visit.index, 0)
        if self._components is None or have == 0:
            return
        b = self.learner.buffer.sample_uniform(min(have, 512), tasks=[visit.index])
        obs = torch.as_tensor(b.obs, device=self.device)
        tid = torch.full((len(obs),), visit.index, dtype=torch.long, device=self.device)
        self._current_components = self._components_of(self.latent(obs, tid, "mean"))

    @torch.no_grad()
    def keep_for_cloning(self, visit: TaskVisit) -> None:
        """At a task's end: up to ``clone_samples`` of its stored states, with the actor's and
        critics' outputs on them now, become the task's cloning targets."""
        learner = self.learner
        assert learner is not None and self.memory is not None
        have = learner.buffer.task_counts().get(visit.index, 0)
        if have == 0:
            return
        n = min(self.cfg.clone_samples, have)
        b = learner.buffer.sample_uniform(n, tasks=[visit.index], replace=False)
        obs = torch.as_tensor(b.obs, device=self.device)
        action = torch.as_tensor(b.action, device=self.device)
        tid = torch.full((n,), visit.index, dtype=torch.long, device=self.device)
        z = self.latent(obs, tid, self._clone_z_mode())
        mu, log_std, q = snapshot_outputs(learner.sac, obs, z, action)
        self.memory.store(visit.index, obs, action, mu, log_std, q)
        learner.run.log(f"cloning: kept {n:,} states of {visit.task!r} with their targets")

    def auxiliary_loss(self, batch: TorchBatch) -> torch.Tensor | None:
        """The cloning terms on stored states of earlier tasks (None when cloning is off or
        nothing is stored yet)."""
        if self.memory is None:
            return None
        cfg = self.cfg
        rows = self.memory.sample(cfg.clone_batch_size, exclude=self._visit().index)
        if rows is None:
            return None
        with torch.no_grad():
            z = self.latent(rows.obs, rows.task, self._clone_z_mode())
        weight = None
        if cfg.clone_index == "component" and len(self._current_components):
            weight = ~torch.isin(self.component_index(z), self._current_components)
        actor_term, critic_term = cloning_losses(
            self.learner.sac, rows, z, weight, critic=cfg.clone_critic_weight > 0
        )
        return cfg.clone_weight * actor_term + cfg.clone_critic_weight * critic_term

    # ------------------------------------------------------------------ task ends

    def on_task_end(self, visit: TaskVisit) -> None:
        learner = self.learner
        assert learner is not None
        self._flush_upstream(learner.pos.global_step)
        if self.memory is not None:
            self.keep_for_cloning(visit)
        if self.cfg.compare_z_modes:
            self.compare_z_modes(visit)
        if self.cfg.probe_every_task:
            self.probe(visit)
        last_of_loop = max(i for i, v in enumerate(learner.schedule) if v.loop == visit.loop)
        if learner.pos.visit == last_of_loop and self.dpmm is not None:
            entry = {
                "loop": visit.loop,
                "step": learner.pos.global_step,
                "n_components": self.dpmm.n_components if self.dpmm.is_fitted else 0,
                "component_ids": (
                    [int(i) for i in self.dpmm.component_ids_] if self.dpmm.is_fitted else []
                ),
                "task_components": (self.last_refit or {}).get("task_components", {}),
            }
            self.loops.append(entry)
            KnowledgeRecord(learner.run.path).write_loops(self.loops)
            if len(self.loops) > 1:
                before, after = self.loops[-2]["n_components"], entry["n_components"]
                learner.run.log(
                    f"knowledge space after loop {visit.loop + 1}: K = {after} "
                    f"(after loop {visit.loop}: {before})"
                )

    def probe(self, visit: TaskVisit) -> list[dict[str, Any]]:
        """Every task's environment under the latent of each task seen so far (rows to
        ``probe.csv``); the diagonal is the ordinary evaluation."""
        learner = self.learner
        assert learner is not None
        seen = sorted({v.index for v in learner.schedule[: learner.pos.visit + 1]})
        rows = []
        for j in seen:
            self._forced_task = j
            try:
                res = learner.evaluate()
            finally:
                self._forced_task = None
            for task, s in res.success_rate.items():
                rows.append(
                    {
                        "step": learner.pos.global_step,
                        "loop": visit.loop,
                        "position": visit.position,
                        "trained_task": visit.task,
                        "latent_task": self.tasks[j],
                        "eval_task": task,
                        "success": float(s),
                    }
                )
        self.probe_rows += rows
        write_probe(learner.run.path, self.probe_rows)
        return rows

    def available_z_modes(self) -> list[str]:
        fitted = self.dpmm is not None and self.dpmm.is_fitted
        return [m for m in Z_MODES if m != "recall" or fitted]

    def compare_z_modes(self, visit: TaskVisit) -> dict[str, float]:
        """Evaluate every task with each z mode (the end-of-task evaluation already used
        ``eval_z_mode``); rows go to ``z_modes.csv``, the summary to ``z_modes.json``."""
        learner = self.learner
        assert learner is not None
        results: dict[str, dict[str, float]] = {}
        last = learner.evals[-1] if learner.evals else None
        modes = self.available_z_modes()
        if (
            last is not None
            and last["end_of_task"]
            and last["step"] == learner.pos.global_step
            and self.cfg.eval_z_mode in modes
        ):
            results[self.cfg.eval_z_mode] = dict(last["success"])
        for mode in modes:
            if mode in results:
                continue
            self._forced_mode = mode
            try:
                res = learner.evaluate()
            finally:
                self._forced_mode = None
            results[mode] = {t: float(s) for t, s in res.success_rate.items()}
        step = learner.pos.global_step
        for mode, success in results.items():
            for task, s in success.items():
                self.z_mode_rows.append(
                    {
                        "step": step,
                        "loop": visit.loop,
                        "position": visit.position,
                        "trained_task": visit.task,
                        "z_mode": mode,
                        "eval_task": task,
                        "success": float(s),
                    }
                )
        write_z_modes(learner.run.path, self.z_mode_rows)
        means = {m: float(np.mean(list(s.values()))) for m, s in results.items()}
        learner.run.log(
            "z modes at step "
            + f"{step:,}: "
            + ", ".join(f"{m} {v:.2f}" for m, v in sorted(means.items()))
        )
        return means

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        assert self.model is not None and self.learner is not None
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "dpmm": _dpmm_bytes(self.dpmm),
            "stats": self._stats.clone(),
            "schedule": {
                "step": self.learner.pos.global_step,
                **self.schedule.state(),
                "n_stats": self._n_stats,
                "n_upstream": self.n_upstream,
                "n_refits": self.n_refits,
            },
            "z_mode_rows": [dict(r) for r in self.z_mode_rows],
            "probe_rows": [dict(r) for r in self.probe_rows],
            "loops": [dict(r) for r in self.loops],
            "last_refit": None if self.last_refit is None else dict(self.last_refit),
            "clone": None if self.memory is None else self.memory.state_dict(),
            "heads": None if self.router is None else self.router.state(),
            "current_components": self._current_components.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        assert self.model is not None and self.learner is not None
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.dpmm is not None:
            self.dpmm = _dpmm_from_bytes(state["dpmm"], self.cfg)
        if self.router is not None:
            self.router.load(state["heads"])
        self._cache_components()
        self._stats.copy_(state["stats"])
        s = state["schedule"]
        self.schedule.load(s)
        self._n_stats = int(s["n_stats"])
        self.n_upstream = int(s["n_upstream"])
        self.n_refits = int(s["n_refits"])
        self.z_mode_rows = [dict(r) for r in state["z_mode_rows"]]
        self.probe_rows = [dict(r) for r in state.get("probe_rows", [])]
        self.loops = [dict(r) for r in state["loops"]]
        self.last_refit = state["last_refit"]
        if self.memory is not None and state.get("clone") is not None:
            self.memory.load_state_dict(state["clone"])
        if "current_components" in state:
            self._current_components = state["current_components"].to(self.device)
        self._trim_files(int(s["step"]))

    def _trim_files(self, step: int) -> None:
        """A resumed run rewrites what it wrote after its checkpoint: drop it first."""
        run = getattr(self.learner, "run", None)
        if run is not None and Path(run.path).is_dir():
            trim_run_files(Path(run.path), step, self.loops, self.z_mode_rows, self.probe_rows)


def _workspace_map(obs_layout: str) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The fixed workspace normalisation of the layout, where the tasks package has one."""
    try:
        from legion.tasks.env import obs_normalizer
    except ImportError:
        return None
    shift, scale = obs_normalizer(obs_layout)
    return torch.as_tensor(shift), torch.as_tensor(scale)


def _dpmm_bytes(dpmm) -> torch.Tensor | None:
    """The knowledge space as the bytes of its own ``.npz`` file (exact, no pickle)."""
    if dpmm is None or not dpmm.is_fitted:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        path = dpmm.save(Path(tmp) / "dpmm.npz")
        data = path.read_bytes()
    return torch.frombuffer(bytearray(data), dtype=torch.uint8).clone()


def _dpmm_from_bytes(data: torch.Tensor | None, cfg: LegionConfig):
    from legion.knowledge import DPMM

    if data is None:
        return DPMM(cfg.dpmm)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "dpmm.npz"
        path.write_bytes(data.numpy().tobytes())
        return DPMM.load(path)
