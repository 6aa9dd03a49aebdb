"""Task streams: which tasks a lifelong run sees, in which order, for how long.

A stream is plain data (:class:`Stream`): an ordered tuple of task names, the env steps spent
on each, and how many times the whole ordering repeats. It prints, serialises to JSON for the
run folder, and is rebuilt from that JSON.

Named orderings (``STREAMS``):

* ``easy-to-hard`` — the paper's order of its ten tasks;
* ``reverse`` — the same, hard to easy;
* ``random`` — the ten tasks in a seeded random order;
* ``few-shot`` — reach → push → faucet-open → button-press-topdown → window-close, repeated
  (the paper's few-shot recall experiment runs it three times);
* any comma-separated list of task names, e.g. ``reach,drawer-close``;
* a TOML/YAML file with fields ``tasks``, ``steps_per_task``, ``loops``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from legion.errors import LegionError
from legion.tasks.catalogue import Catalogue, canonical_name, load_catalogue

FEW_SHOT_TASKS = ("reach", "push", "faucet-open", "button-press-topdown", "window-close")
#: Steps per task in the paper.
PAPER_STEPS_PER_TASK = 1_000_000

STREAMS = {
    "easy-to-hard": "the paper's ten tasks, easy to hard",
    "reverse": "the paper's ten tasks, hard to easy",
    "random": "the paper's ten tasks in a seeded random order",
    "few-shot": "reach, push, faucet-open, button-press-topdown, window-close, repeated",
}


@dataclass(frozen=True)
class Stream:
    """An ordered sequence of tasks, each trained for ``steps_per_task`` env steps, the whole
    ordering repeated ``loops`` times."""

    tasks: tuple[str, ...]
    steps_per_task: int = PAPER_STEPS_PER_TASK
    loops: int = 1
    name: str = "custom"
    seed: int | None = None

    def __post_init__(self) -> None:
        if not self.tasks:
            raise LegionError("a stream needs at least one task")
        if int(self.steps_per_task) < 1:
            raise LegionError(f"steps_per_task must be >= 1, got {self.steps_per_task}")
        if int(self.loops) < 1:
            raise LegionError(f"loops must be >= 1, got {self.loops}")

    @property
    def unique_tasks(self) -> tuple[str, ...]:
        """Each task once, in order of first appearance (the rows of a success matrix)."""
        return tuple(dict.fromkeys(self.tasks))

    @property
    def schedule(self) -> list[tuple[int, int, str]]:
        """``(loop, position, task)`` for every task visit, in training order."""
        return [(loop, i, t) for loop in range(self.loops) for i, t in enumerate(self.tasks)]

    @property
    def total_steps(self) -> int:
        return len(self.tasks) * self.loops * self.steps_per_task

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["tasks"] = list(self.tasks)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Stream:
        return cls(
            tasks=tuple(data["tasks"]),
            steps_per_task=int(data["steps_per_task"]),
            loops=int(data.get("loops", 1)),
            name=str(data.get("name", "custom")),
            seed=data.get("seed"),
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def describe(self) -> str:
        """One human-readable line."""
        loops = f" × {self.loops} loops" if self.loops > 1 else ""
        return (
            f"{self.name}: {' → '.join(self.tasks)}{loops}, {self.steps_per_task:,} steps per "
            f"task ({self.total_steps:,} in all)"
        )


def _ordering(name: str, paper: tuple[str, ...], seed: int) -> tuple[str, ...]:
    if name == "easy-to-hard":
        return paper
    if name == "reverse":
        return paper[::-1]
    if name == "random":
        perm = np.random.default_rng(seed).permutation(len(paper))
        return tuple(paper[i] for i in perm)
    if name == "few-shot":
        return FEW_SHOT_TASKS
    raise KeyError(name)


def _from_file(path: Path, catalogue: Catalogue) -> dict[str, Any]:
    from legion.tasks.catalogue import _parse_text

    try:
        text = path.read_text("utf-8")
    except OSError as err:
        raise LegionError(f"cannot read stream file {path}: {err.strerror}") from None
    data = _parse_text(text, str(path))
    valid = {"tasks", "steps_per_task", "loops", "name", "seed"}
    bad = set(data) - valid

    def line(key: str) -> int:
        for i, ln in enumerate(text.splitlines(), 1):
            if ln.lstrip().startswith(key):
                return i
        return 1

    if bad:
        key = sorted(bad)[0]
        raise LegionError(
            f"{path}:{line(key)}: unknown field {key!r}; valid fields: {', '.join(sorted(valid))}"
        )
    tasks = data.get("tasks")
    if not isinstance(tasks, list) or not tasks or not all(isinstance(t, str) for t in tasks):
        raise LegionError(f"{path}:{line('tasks')}: field 'tasks' must be a list of task names")
    for t in tasks:
        try:
            catalogue.get(t)
        except LegionError as err:
            raise LegionError(f"{path}:{line('tasks')}: field 'tasks': {err}") from None
    for key in ("steps_per_task", "loops", "seed"):
        if key in data and (not isinstance(data[key], int) or isinstance(data[key], bool)):
            raise LegionError(f"{path}:{line(key)}: field {key!r} must be an integer")
    return data


def parse_stream(
    spec: str,
    steps_per_task: int = PAPER_STEPS_PER_TASK,
    loops: int | None = None,
    seed: int = 0,
    catalogue: Catalogue | None = None,
) -> Stream:
    """Build a stream from a name, a comma-separated task list or a TOML/YAML file.

    ``loops`` defaults to 3 for ``few-shot`` (as in the paper) and 1 otherwise.
    """
    cat = catalogue or load_catalogue()
    spec = spec.strip()
    if not spec:
        raise LegionError("empty stream spec; use a name (" + ", ".join(STREAMS) + ") or a list")
    path = Path(spec)
    if spec.endswith((".toml", ".yaml", ".yml")):
        if not path.exists():
            raise LegionError(f"stream file {spec} does not exist")
        data = _from_file(path, cat)
        return Stream(
            tasks=tuple(cat.get(t).name for t in data["tasks"]),
            steps_per_task=int(data.get("steps_per_task", steps_per_task)),
            loops=int(data.get("loops", loops or 1)),
            name=str(data.get("name", path.stem)),
            seed=data.get("seed"),
        )
    key = spec.lower()
    if key in STREAMS:
        tasks = _ordering(key, cat.paper, seed)
        default_loops = 3 if key == "few-shot" else 1
        return Stream(
            tasks=tasks,
            steps_per_task=steps_per_task,
            loops=loops or default_loops,
            name=key,
            seed=seed if key == "random" else None,
        )
    items = [s.strip() for s in spec.split(",")]
    for i, item in enumerate(items, 1):
        if not item:
            raise LegionError(f"stream spec {spec!r}: item {i} is empty")
    if len(items) == 1 and canonical_name(items[0]) not in cat:
        try:
            cat.get(items[0])
        except LegionError as err:
            raise LegionError(
                f"stream {spec!r} is neither a named stream ({', '.join(STREAMS)}) nor a "
                f"task: {err}"
            ) from None
    tasks = []
    for i, item in enumerate(items, 1):
        try:
            tasks.append(cat.get(item).name)
        except LegionError as err:
            raise LegionError(f"stream spec {spec!r}, item {i}: {err}") from None
    return Stream(tasks=tuple(tasks), steps_per_task=steps_per_task, loops=loops or 1)
