"""Scene task env classes by attribute, for catalogue ``entry_point``s.

``legion.compose.envs:table__drawer_close`` is the class of ``table/drawer-close``: scene
and task names with ``-`` written as ``_``, joined by ``__``. Classes are made on first use.
"""

from __future__ import annotations


def __getattr__(name: str) -> type:
    from legion.compose.subtasks import scene_task_class

    scene, sep, task = name.partition("__")
    if not sep or name.startswith("_"):
        raise AttributeError(name)
    return scene_task_class(scene.replace("_", "-"), task.replace("_", "-"))
