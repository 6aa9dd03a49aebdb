"""Policy sources for a deployment, all behind :class:`legion.deploy.interface.Agent`.

* :func:`load_frozen_agent` — a trained LEGION agent from a run folder.
* :class:`ExpertAgent` — Meta-World's scripted expert for a task (a reference policy that
  makes the whole runtime testable end to end without a trained agent).
* :class:`RandomAgent`, :class:`AdversarialAgent` — test policies: uniform random actions,
  and outputs chosen to break things (NaN, inf, huge values, wrong shapes, bang-bang
  reversals, pushing into walls).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from legion.errors import LegionError

if TYPE_CHECKING:
    from legion.deploy.frozen import FrozenAgent

AGENT_KINDS = ("expert", "random", "adversarial")


def load_frozen_agent(run_dir: str | Path, **options: Any) -> FrozenAgent:
    """The trained agent of a run folder, frozen, as an :class:`~legion.deploy.interface.Agent`
    (keywords ``device``, ``z_mode``, ``encoder``, ``deterministic``, ``seed``): see
    :func:`legion.deploy.frozen.load_frozen_agent`. Imported on first use, so this module
    stays light."""
    from legion.deploy.frozen import load_frozen_agent as load

    return load(run_dir, **options)


def resolve_task(instruction: str, catalogue=None, encoder: str | None = None) -> str:
    """The catalogue task an instruction asks for: an exact match of a task name or one of
    its descriptions (case and final punctuation ignored), else the task whose description
    embedding is nearest (cosine) to the instruction's."""
    from legion.tasks.catalogue import load_catalogue

    cat = catalogue or load_catalogue()

    def norm(s: str) -> str:
        return re.sub(r"[\s.!?]+$", "", " ".join(s.lower().split()))

    key = norm(instruction)
    for spec in cat:
        bare = spec.name.rsplit("/", 1)[-1]  # a scene's subtask: "table/drawer-close"
        names = (spec.name, bare, norm(bare.replace("-", " ")))
        if key in names or key in map(norm, spec.descriptions):
            return spec.name
    from legion.language import embed
    from legion.language.encoder import DEFAULT_ENCODER

    enc = encoder or DEFAULT_ENCODER
    names = [s.name for s in cat for _ in s.descriptions]
    vecs = embed([d for s in cat for d in s.descriptions], enc).astype(np.float64)
    q = embed([instruction], enc)[0].astype(np.float64)
    sims = vecs @ q / np.maximum(np.linalg.norm(vecs, axis=1) * np.linalg.norm(q), 1e-12)
    return names[int(np.argmax(sims))]


class ExpertAgent:
    """Meta-World's scripted expert. It reads the 39-d observation (``obs_layout =
    "full39"``); with ``task=None`` the task is resolved from each new instruction
    (:func:`resolve_task`, cached)."""

    obs_layout = "full39"

    def __init__(self, task: str | None = None, catalogue=None) -> None:
        from legion.tasks.catalogue import load_catalogue

        self.catalogue = catalogue or load_catalogue()
        self.task = self.catalogue.get(task).name if task else None
        self._policies: dict[str, Any] = {}
        self._resolved: dict[str, str] = {}

    def _policy(self, instruction: str):
        from legion.tasks.env import expert_policy

        task = self.task
        if task is None:
            if instruction not in self._resolved:
                self._resolved[instruction] = resolve_task(instruction, self.catalogue)
            task = self._resolved[instruction]
        if task not in self._policies:
            self._policies[task] = expert_policy(task, self.catalogue)
        return self._policies[task]

    def reset(self) -> None:
        pass

    def prepare(self, instruction: str) -> None:
        """Resolve the instruction's task and build its expert before the loop starts."""
        self._policy(instruction)

    def act(self, observation: np.ndarray, instruction: str) -> np.ndarray:
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape != (39,):
            raise LegionError(f"the expert needs the 39-d observation, got shape {obs.shape}")
        policy = self._policy(instruction)
        with warnings.catch_warnings():
            # Meta-World's experts warn that their gains exceed the action range (it is clipped).
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
            return np.asarray(policy.get_action(obs), dtype=np.float64)


class RandomAgent:
    """Uniform random actions in ``[-1, 1]⁴``."""

    def __init__(self, seed: int = 0, obs_layout: str = "paper12") -> None:
        self.obs_layout = obs_layout
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act(self, observation: np.ndarray, instruction: str) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 4)


class AdversarialAgent:
    """Outputs meant to break a runtime without a shield: NaN and inf, values far outside
    ``[-1, 1]``, wrong shapes and types, full-speed reversals every step (acceleration),
    and long full-speed pushes in one direction (into the workspace walls)."""

    MODES = ("push", "reverse", "huge", "nan", "inf", "shape", "random_big")

    def __init__(self, seed: int = 0, obs_layout: str = "paper12", modes=None) -> None:
        self.obs_layout = obs_layout
        self.rng = np.random.default_rng(seed)
        self.modes = tuple(modes or self.MODES)
        self.reset()

    def reset(self) -> None:
        self._t = 0
        self._dir = self.rng.choice([-1.0, 1.0], 3)

    def act(self, observation: np.ndarray, instruction: str) -> Any:
        t = self._t
        self._t += 1
        mode = self.modes[(t // 8) % len(self.modes)]
        if mode == "push":
            return np.append(self._dir * 1.0, 1.0)
        if mode == "reverse":
            return np.append(np.full(3, 1.0 if t % 2 else -1.0), -1.0 if t % 2 else 1.0)
        if mode == "huge":
            return np.append(self._dir * 1e6, 1e6)
        if mode == "nan":
            a = self.rng.uniform(-1, 1, 4)
            a[self.rng.integers(4)] = np.nan
            return a
        if mode == "inf":
            return np.array([np.inf, -np.inf, 0.0, np.inf])
        if mode == "shape":
            return [np.zeros(7), None, "left", np.ones((2, 4))][t % 4]
        return self.rng.normal(0.0, 50.0, 4)


def make_agent(kind: str, *, task: str | None = None, seed: int = 0, catalogue=None) -> Any:
    """An agent by kind (``expert``, ``random``, ``adversarial``)."""
    if kind == "expert":
        return ExpertAgent(task, catalogue)
    if kind == "random":
        return RandomAgent(seed)
    if kind == "adversarial":
        return AdversarialAgent(seed)
    raise LegionError(f"unknown agent {kind!r}; valid: {', '.join(AGENT_KINDS)}")
