"""Long-horizon commands: table scenes, subtasks in them, plans from language, an executor.

- :mod:`~legion.compose.scenes`: scenes as data (objects, positions, jitter, start states)
  and their generated MuJoCo models (:mod:`~legion.compose.mjcf`), with physics sanity
  checks (:mod:`~legion.compose.physics`);
- :mod:`~legion.compose.subtasks`: every Meta-World task whose object is in a scene, as an
  environment in that scene (``table/drawer-close``), registered as catalogue tasks by
  :mod:`~legion.compose.catalogue`;
- :mod:`~legion.compose.plans`: the plan library (command phrases → ordered subtasks) and
  plan matching with the sentence encoder;
- :mod:`~legion.compose.executor`: one shared simulation through a whole command, with
  per-subtask records and end-state checks; :mod:`~legion.compose.policies` defines what
  a policy must implement;
- :mod:`~legion.compose.measure`: a command over several orders, per-subtask and
  whole-command success (``legion compose --orders N``);
- :mod:`~legion.compose.render`: video and timeline of a command.

See ``docs/compose.md``. Names are imported on first use, so that ``legion --help`` stays
fast.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Scene": "scenes",
    "OBJECT_KINDS": "scenes",
    "get_scene": "scenes",
    "load_scenes": "scenes",
    "builtin_scenes": "scenes",
    "SUBTASKS": "subtasks",
    "scene_subtasks": "subtasks",
    "scene_task_class": "subtasks",
    "subtask_offset": "subtasks",
    "shared_physics": "subtasks",
    "scene_catalogue": "catalogue",
    "scene_task_spec": "catalogue",
    "catalogue_with_scenes": "catalogue",
    "check_scene": "physics",
    "Plan": "plans",
    "PlanLibrary": "plans",
    "load_plans": "plans",
    "Executor": "executor",
    "SceneSession": "executor",
    "CommandRecord": "executor",
    "SubtaskRecord": "executor",
    "ExpertPolicy": "policies",
    "Subtask": "policies",
    "SubtaskPolicy": "policies",
    "load_policy": "policies",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        module = importlib.import_module(f"legion.compose.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'legion.compose' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
