"""Scene subtasks as catalogue tasks, so they are made and streamed like ordinary tasks.

``table/drawer-close`` is a :class:`~legion.tasks.catalogue.TaskSpec` whose
``entry_point`` is its scene env class and whose ``env_id`` and descriptions are those of
Meta-World's ``drawer-close`` (its language embedding is the ordinary task's, already in
the shipped cache)::

    from legion.compose import catalogue_with_scenes
    from legion.tasks import TaskEnv, parse_stream

    cat = catalogue_with_scenes()
    env = TaskEnv("table/drawer-close", catalogue=cat, seed=0)
    stream = parse_stream("table/push,table/drawer-close", catalogue=cat)

Every catalogue also resolves these names without ``catalogue=``: :func:`scene_catalogue`
is the provider of the ``SCENE/TASK`` namespace of :mod:`legion.tasks.catalogue`
(:data:`~legion.tasks.catalogue.NAMESPACES`). :func:`catalogue_with_scenes` is the one to
iterate (list) them from.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

from legion.compose.scenes import load_scenes
from legion.compose.subtasks import SUBTASKS, class_attr, scene_subtasks
from legion.tasks.catalogue import Catalogue, TaskSpec, builtin_catalogue


@cache
def scene_task_spec(scene: str, task: str) -> TaskSpec:
    """The catalogue entry of subtask ``task`` in ``scene``."""
    base = builtin_catalogue().get(task)
    return TaskSpec(
        name=f"{scene}/{task}",
        env_id=SUBTASKS[task].env_id,
        entry_point=f"legion.compose.envs:{class_attr(scene, task)}",
        descriptions=base.descriptions,
    )


def scene_catalogue(scenes_file: str | Path | None = None) -> Catalogue:
    """Every subtask of every known scene (the built-in ones and those of ``scenes_file``)."""
    tasks = {}
    for name, scene in load_scenes(scenes_file).items():
        for task in scene_subtasks(scene):
            spec = scene_task_spec(name, task)
            tasks[spec.name] = spec
    return Catalogue(tasks=tasks)


def catalogue_with_scenes(
    catalogue_file: str | Path | None = None, scenes_file: str | Path | None = None
) -> Catalogue:
    """The task catalogue (built-in, extended by ``catalogue_file``) plus all scene tasks."""
    from legion.tasks.catalogue import load_catalogue

    return load_catalogue(catalogue_file).merged(scene_catalogue(scenes_file))
