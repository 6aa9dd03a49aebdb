"""What the executor drives: a policy that acts on one subtask at a time.

A policy for long-horizon commands implements :class:`SubtaskPolicy`:

* ``obs_layout`` — the observation it reads (``"paper12"`` or ``"full39"``, as in
  :mod:`legion.tasks.env`);
* ``uses_language`` — whether it reads the subtask's instruction embedding (the executor
  embeds instructions only for policies that do);
* ``begin(subtask, obs)`` — called once when a subtask starts, with the first observation
  ``(1, obs_dim)``: a trained agent clears its per-subtask state and embeds the
  instruction here; a LEGION agent then infers its task latent ``z`` from the observation
  and the instruction at every step in ``act`` (in ``recall`` mode also the knowledge
  component whose mean it acts with), as during training;
* ``act(obs, subtask)`` — ``(B, obs_dim)`` float32 observations to ``(B, 4)`` actions in
  ``[-1, 1]``;
* ``knowledge_component(subtask)`` — the knowledge-space component the policy used for
  the subtask, or ``None`` when it has none (recorded per subtask).

:class:`ExpertPolicy` drives Meta-World's scripted experts (the scene's upper bound and
its validation); :class:`WithExperts` lets them do the subtasks a trained agent has not
learned (``legion compose --experts-for push,drawer-open``). A trained agent's run folder
is loaded frozen by :func:`legion.deploy.agents.load_frozen_agent` and wrapped by
:class:`AgentPolicy`. Any
other policy plugs in as ``--policy package.module:factory``, where ``factory(mode=...)``
returns a :class:`SubtaskPolicy`.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from legion.errors import LegionError

#: How a trained agent forms its task latent ``z`` (as in :mod:`legion.deploy`): a sample or
#: the mean of its encoder's posterior, or ``recall``: the mean of the knowledge-space
#: component the posterior is assigned to.
POLICY_MODES = ("sample", "mean", "recall")


@dataclass
class Subtask:
    """One subtask of a command, as the policy sees it."""

    index: int
    name: str  #: the scene task, e.g. ``table/drawer-close``
    task: str  #: the Meta-World task, e.g. ``drawer-close``
    env_id: str
    instruction: str
    embedding: np.ndarray | None = field(default=None, repr=False)


@runtime_checkable
class SubtaskPolicy(Protocol):
    obs_layout: str
    uses_language: bool

    def begin(self, subtask: Subtask, obs: np.ndarray) -> None: ...

    def act(self, obs: np.ndarray, subtask: Subtask) -> np.ndarray: ...

    def knowledge_component(self, subtask: Subtask) -> int | None: ...


class BasePolicy:
    """Defaults for the optional parts of :class:`SubtaskPolicy`."""

    name = "policy"
    obs_layout = "paper12"
    uses_language = True

    def begin(self, subtask: Subtask, obs: np.ndarray) -> None:
        return None

    def act(self, obs: np.ndarray, subtask: Subtask) -> np.ndarray:
        raise NotImplementedError

    def knowledge_component(self, subtask: Subtask) -> int | None:
        return None


class ExpertPolicy(BasePolicy):
    """Meta-World's scripted expert of each subtask's task (reads the 39-d observation)."""

    name = "expert"
    obs_layout = "full39"
    uses_language = False

    def __init__(self) -> None:
        import warnings

        self._experts: dict[str, Any] = {}
        # Meta-World's experts warn on every large action they clip; the executor clips too.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")

    def _expert(self, env_id: str):
        if env_id not in self._experts:
            from metaworld.policies import ENV_POLICY_MAP

            if env_id not in ENV_POLICY_MAP:
                raise LegionError(f"{env_id} has no scripted expert policy")
            self._experts[env_id] = ENV_POLICY_MAP[env_id]()
        return self._experts[env_id]

    def act(self, obs: np.ndarray, subtask: Subtask) -> np.ndarray:
        expert = self._expert(subtask.env_id)
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, 39)
        return np.stack([expert.get_action(o) for o in obs]).astype(np.float32)


class WithExperts(BasePolicy):
    """A policy on its subtasks and Meta-World's scripted experts on the others.

    A command whose subtasks a trained agent has not all learned (a stream of some of the
    scene's subtasks, or a budget that learns only some) can still be measured as a command:
    the experts do the subtasks named in ``expert_tasks`` (Meta-World task names, e.g.
    ``push``), so whole-command success measures whether the agent's own subtasks succeed
    where the command puts them, after the others changed the scene. The executor records
    which subtasks the experts did (:attr:`legion.compose.executor.SubtaskRecord.by_expert`).
    It reads the 39-d observation and hands the wrapped policy its own layout of it.
    """

    obs_layout = "full39"

    def __init__(self, policy: SubtaskPolicy, expert_tasks: Iterable[str]) -> None:
        from legion.tasks.env import check_obs_layout

        self.policy = policy
        self.expert_tasks = frozenset(t.split("/", 1)[-1] for t in expert_tasks)
        self.expert = ExpertPolicy()
        self.uses_language = bool(getattr(policy, "uses_language", False))
        self._layout = check_obs_layout(policy.obs_layout)
        inner = getattr(policy, "name", type(policy).__name__)
        self.name = f"{inner} + experts on {', '.join(sorted(self.expert_tasks))}"

    def by_expert(self, subtask: Subtask) -> bool:
        """Whether the scripted expert does ``subtask``."""
        return subtask.task in self.expert_tasks

    def _own(self, obs: np.ndarray) -> np.ndarray:
        from legion.tasks.env import select_obs

        return select_obs(np.asarray(obs), self._layout)

    def begin(self, subtask: Subtask, obs: np.ndarray) -> None:
        if not self.by_expert(subtask):
            self.policy.begin(subtask, self._own(obs))

    def act(self, obs: np.ndarray, subtask: Subtask) -> np.ndarray:
        if self.by_expert(subtask):
            return self.expert.act(obs, subtask)
        return self.policy.act(self._own(obs), subtask)

    def knowledge_component(self, subtask: Subtask) -> int | None:
        if self.by_expert(subtask):
            return None
        return self.policy.knowledge_component(subtask)


def by_expert(policy: Any, subtask: Subtask) -> bool:
    """Whether ``policy`` hands ``subtask`` to the scripted experts (:class:`WithExperts`)."""
    check = getattr(policy, "by_expert", None)
    return bool(check(subtask)) if check is not None else False


def load_policy(spec: str, mode: str = "sample", experts_for: Iterable[str] = ()) -> SubtaskPolicy:
    """``"expert"``, a run folder of a trained agent, or ``package.module:factory``; with
    ``experts_for`` (task names), the scripted experts do those subtasks
    (:class:`WithExperts`)."""
    experts_for = tuple(experts_for)
    policy = _load_policy(spec, mode)
    if experts_for and spec != "expert":
        from legion.compose.subtasks import SUBTASKS

        unknown = sorted({t.split("/", 1)[-1] for t in experts_for} - set(SUBTASKS))
        if unknown:
            raise LegionError(
                f"--experts-for: unknown subtask(s) {', '.join(unknown)}; "
                f"known: {', '.join(sorted(SUBTASKS))}"
            )
        return WithExperts(policy, experts_for)
    return policy


def _load_policy(spec: str, mode: str) -> SubtaskPolicy:
    if mode not in POLICY_MODES:
        raise LegionError(f"unknown policy mode {mode!r}; valid: {', '.join(POLICY_MODES)}")
    if spec == "expert":
        return ExpertPolicy()
    path = Path(spec)
    if path.is_dir():
        return _run_folder_policy(path, mode)
    if ":" in spec and not path.exists():
        module, _, attr = spec.partition(":")
        try:
            factory = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as err:
            raise LegionError(f"cannot import policy {spec!r}: {err}") from None
        policy = factory(mode=mode)
        _check_policy(policy, spec)
        return policy
    raise LegionError(
        f"unknown policy {spec!r}: use 'expert', a run folder, or package.module:factory"
    )


def _check_policy(policy: Any, spec: str) -> None:
    missing = [a for a in ("obs_layout", "act") if not hasattr(policy, a)]
    if missing:
        raise LegionError(f"policy {spec!r} lacks {', '.join(missing)} (see SubtaskPolicy)")
    if policy.obs_layout not in ("paper12", "full39"):
        raise LegionError(f"policy {spec!r}: unknown obs_layout {policy.obs_layout!r}")


def _run_folder_policy(path: Path, mode: str) -> SubtaskPolicy:
    """A trained agent's run folder, loaded frozen by :mod:`legion.deploy`."""
    from legion.deploy.agents import load_frozen_agent

    agent = load_frozen_agent(path, z_mode=mode)
    return AgentPolicy(agent, name=f"{path} ({agent.summary()})")


class AgentPolicy(BasePolicy):
    """A deployable agent (:class:`legion.deploy.interface.Agent`: ``reset()``,
    ``act(observation, instruction)``, optionally ``prepare(instruction)``) as a
    :class:`SubtaskPolicy`. The agent embeds the instruction itself; its
    ``knowledge_component()``, when it has one, is recorded."""

    uses_language = False

    def __init__(self, agent: Any, name: str = "agent") -> None:
        self.agent = agent
        self.name = name
        self.obs_layout = agent.obs_layout

    def begin(self, subtask: Subtask, obs: np.ndarray) -> None:
        self.agent.reset()
        prepare = getattr(self.agent, "prepare", None)
        if prepare is not None:
            prepare(subtask.instruction)

    def act(self, obs: np.ndarray, subtask: Subtask) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        return np.stack([np.asarray(self.agent.act(o, subtask.instruction)) for o in obs])

    def knowledge_component(self, subtask: Subtask) -> int | None:
        get = getattr(self.agent, "knowledge_component", None)
        return None if get is None else get()
