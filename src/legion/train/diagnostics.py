"""Why a lifelong learner forgets: measurements of every seen task at every task end.

With ``diagnostics=true`` the loop measures, right after each visit's end-of-task evaluation
(before the method's ``on_task_end``) and for every task of the stream seen so far:

* **value error** (an old task is trained offline, on stale transitions): on the first
  ``diagnostic_episodes`` evaluation layouts of the task, episodes run to their time limit T
  with the evaluation policy; the realised discounted return G = Σ_{t<T} γ^t r_t is set
  against the return the critic implies over the same T steps, Q(s_0, a_0) − γ^T Q(s_T, a_T)
  (:func:`implied_return`; the smaller of the twin critics, at the policy's deterministic
  action and the method's context). Overestimation shows as implied > realised.
* **action drift**: the mean absolute difference per action dimension between the actions the
  policy takes now and those it took at the end of the task's latest visit, on
  ``diagnostic_states`` of the task's stored states kept then (:func:`action_drift`).
* **interference**: the cosine between the gradient of the SAC losses on a batch of the
  current task and on a batch of each earlier task, for the actor's and the critics'
  parameters apart (:func:`gradient_cosine`); below zero, a step for the current task undoes
  part of the earlier one.

Each task's share of the sampled batches is in ``data_ratio.csv`` already. Rows go to
``diagnostics.csv``, one per task end and seen task. The measurements restore every random
stream they draw from (torch's and the replay buffer's) and the networks' running statistics,
so a run with diagnostics trains exactly as the same run without.
"""

from __future__ import annotations

import contextlib
import csv
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from legion.atomic import trim_csv
from legion.tasks.evaluate import Evaluator

if TYPE_CHECKING:
    from legion.agents.method import TaskVisit
    from legion.train.lifelong import Learner

FIELDS = (
    "step",
    "visit",
    "loop",
    "trained_task",
    "task",
    "success",
    "realised_return",
    "implied_return",
    "value_error",
    "action_drift",
    "cos_actor",
    "cos_critic",
)


def implied_return(
    q_first: np.ndarray, q_last: np.ndarray, gamma: float, steps: np.ndarray | int
) -> np.ndarray:
    """The discounted return over ``steps`` steps that a critic implies between an episode's
    first and last state: Q(s_0, a_0) − γ^T Q(s_T, a_T) (from Q(s_0, a_0) = G_T + γ^T Q(s_T, a_T)
    for a critic that is exact for the policy)."""
    return np.asarray(q_first) - np.power(gamma, np.asarray(steps)) * np.asarray(q_last)


def action_drift(actions: np.ndarray, anchor: np.ndarray) -> float:
    """Mean absolute difference per action dimension between two policies' actions on the
    same states."""
    return float(np.abs(np.asarray(actions) - np.asarray(anchor)).mean())


def gradient_cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    """Cosine of two flattened gradients (NaN when either is zero)."""
    na, nb = float(a.norm()), float(b.norm())
    if na == 0.0 or nb == 0.0:
        return math.nan
    return float(torch.dot(a, b)) / (na * nb)


def flat_gradient(loss: torch.Tensor, params: Sequence[torch.nn.Parameter]) -> torch.Tensor:
    """The gradient of ``loss`` with respect to ``params``, flattened into one vector (zeros
    for parameters the loss does not reach)."""
    grads = torch.autograd.grad(loss, list(params), retain_graph=True, allow_unused=True)
    return torch.cat(
        [(torch.zeros_like(p) if g is None else g).flatten() for g, p in zip(grads, params)]
    )


@contextlib.contextmanager
def restored(learner: Learner) -> Iterator[None]:
    """Run a measurement without a trace on training: torch's and the replay buffer's random
    streams and the networks' buffers (running statistics) come back as they were."""
    torch_state = torch.get_rng_state()
    cuda_state = torch.cuda.get_rng_state(learner.device) if learner.device.type == "cuda" else None
    buffer_state = learner.buffer.rng.bit_generator.state
    modules = [m for m in (learner.sac.actor, learner.sac.critic) if m is not None]
    saved = [{k: v.clone() for k, v in m.named_buffers()} for m in modules]
    try:
        yield
    finally:
        torch.set_rng_state(torch_state)
        if cuda_state is not None:
            torch.cuda.set_rng_state(cuda_state, learner.device)
        learner.buffer.rng.bit_generator.state = buffer_state
        for m, state in zip(modules, saved):
            for k, v in m.named_buffers():
                v.copy_(state[k])


class Diagnostics:
    """The measurements of one run (see the module doc), its anchors and its CSV file."""

    def __init__(self, learner: Learner) -> None:
        self.learner = learner
        cfg = learner.cfg
        k = cfg.diagnostic_episodes
        from legion.train.lifelong import evaluator_options

        common = dict(
            evaluator_options(cfg, learner.catalogue), stop_on_success=False, discount=cfg.sac.gamma
        )
        if learner.eval_layouts is not None:
            layouts = {t: v[:k] for t, v in learner.eval_layouts.items()}
            self.evaluator = Evaluator(learner.tasks, layouts=layouts, **common)
        else:
            self.evaluator = Evaluator(
                learner.tasks, episodes=k, layout_mode=cfg.layout_mode, **common
            )
        #: task index -> (states, actions) at the end of the task's latest visit
        self.anchors: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.path = Path(learner.run.path) / "diagnostics.csv"

    # ------------------------------------------------------------------ pieces

    def _actions(self, obs: torch.Tensor, task: int) -> torch.Tensor:
        """The evaluation policy's actions, with a sampling method's noise at zero."""
        method = self.learner.method
        tid = torch.full((len(obs),), task, dtype=torch.long, device=obs.device)
        dim = method.evaluation_noise()
        noise = torch.zeros(len(obs), dim, device=obs.device) if dim else None
        with torch.no_grad():
            return method.act(obs, tid, True, noise=noise)

    def _values(self, obs: np.ndarray, task: int) -> np.ndarray:
        """min_i Q_i(s, a, c) at the policy's deterministic action, with the method's context."""
        learner = self.learner
        o = torch.as_tensor(obs, dtype=torch.float32, device=learner.device)
        tid = torch.full((len(o),), task, dtype=torch.long, device=learner.device)
        with torch.no_grad():
            ctx = learner.method.context(o, tid)
            a = self._actions(o, task)
            return learner.sac.q_values(o, ctx, a).min(0).values.cpu().numpy()

    def _gradients(self, task: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(actor, critic) gradients of the SAC losses on a batch of ``task``'s stored
        transitions (None without any)."""
        learner = self.learner
        if learner.buffer.task_counts().get(task, 0) == 0:
            return None
        n = learner.cfg.diagnostic_batch
        batch = learner.buffer.sample_uniform(n, tasks=[task]).to_torch(learner.device)
        with torch.no_grad():
            ctx, next_ctx = learner.method.contexts(batch)
        out = learner.sac.losses(batch, ctx, next_ctx)
        groups = learner.sac.parameter_groups()
        return (
            flat_gradient(out["actor_loss"], groups["actor"]),
            flat_gradient(out["critic_loss"], groups["critic"]),
        )

    def _anchor_states(self, task: int) -> torch.Tensor | None:
        learner = self.learner
        have = learner.buffer.task_counts().get(task, 0)
        if have == 0:
            return None
        n = min(learner.cfg.diagnostic_states, have)
        b = learner.buffer.sample_uniform(n, tasks=[task], replace=False)
        return torch.as_tensor(b.obs, device=learner.device)

    # ------------------------------------------------------------------ the measurement

    def measure(self, visit: TaskVisit) -> list[dict[str, Any]]:
        """Every seen task's row at the end of ``visit`` (appended to ``diagnostics.csv``)."""
        learner = self.learner
        seen = sorted({v.index for v in learner.schedule[: learner.pos.visit + 1]})
        last = learner.evals[-1]["success"] if learner.evals else {}
        gamma = learner.cfg.sac.gamma
        rows = []
        with restored(learner):
            res = learner.evaluate(self.evaluator)
            current = self._gradients(visit.index)
            for t in seen:
                name = learner.tasks[t]
                first = self._values(res.first_obs[t], t)
                final = self._values(res.last_obs[t], t)
                implied = implied_return(first, final, gamma, res.lengths[t])
                realised = res.discounted[t]
                drift = math.nan
                if t in self.anchors:
                    obs, anchor = self.anchors[t]
                    drift = action_drift(self._actions(obs, t).cpu().numpy(), anchor.cpu().numpy())
                cos = (math.nan, math.nan)
                if t != visit.index and current is not None:
                    other = self._gradients(t)
                    if other is not None:
                        cos = tuple(gradient_cosine(a, b) for a, b in zip(current, other))
                rows.append(
                    {
                        "step": learner.pos.global_step,
                        "visit": learner.pos.visit,
                        "loop": visit.loop,
                        "trained_task": visit.task,
                        "task": name,
                        "success": float(last.get(name, math.nan)),
                        "realised_return": float(realised.mean()),
                        "implied_return": float(implied.mean()),
                        "value_error": float((implied - realised).mean()),
                        "action_drift": drift,
                        "cos_actor": cos[0],
                        "cos_critic": cos[1],
                    }
                )
            obs = self._anchor_states(visit.index)
            if obs is not None:
                self.anchors[visit.index] = (obs, self._actions(obs, visit.index))
        self._append(rows)
        return rows

    def _append(self, rows: list[dict[str, Any]]) -> None:
        new = not self.path.exists()
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            if new:
                w.writeheader()
            for r in rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        return {
            "tasks": sorted(self.anchors),
            "obs": [self.anchors[t][0] for t in sorted(self.anchors)],
            "actions": [self.anchors[t][1] for t in sorted(self.anchors)],
        }

    def load_state_dict(self, state: dict[str, Any], step: int) -> None:
        """The anchors of a checkpoint at ``step``; rows written after it are dropped."""
        device = self.learner.device
        self.anchors = {
            int(t): (o.to(device), a.to(device))
            for t, o, a in zip(state["tasks"], state["obs"], state["actions"])
        }
        if self.path.exists():
            trim_csv(self.path, step, header=list(FIELDS))
