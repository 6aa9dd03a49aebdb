"""The task catalogue: every Meta-World v3 task by name, with language descriptions.

The built-in catalogue lives in ``builtin.toml`` next to this file; users extend it with a
file of the same format (TOML or YAML) without touching code::

    [tasks.wipe-table]
    env_id = "sweep-v3"
    descriptions = ["Wipe the puck off the table.", "Clear the table.", "Sweep it away."]

Names are accepted with or without Meta-World's ``-v3`` suffix.

Names of the form ``PREFIX/NAME`` (a scene's subtasks, ``table/drawer-close``) belong to a
*task namespace* (:data:`NAMESPACES`): another package provides them, imported on the first
lookup of such a name, so every catalogue resolves them (streams, environments, evaluation,
language vectors, deployment) while this module imports nothing of that package.
"""

from __future__ import annotations

import importlib
import re
import tomllib
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

from legion.errors import LegionError, closest

#: Meta-World's version suffix, accepted and stripped in task names.
SUFFIX = "-v3"
#: Each task must carry at least this many descriptions.
MIN_DESCRIPTIONS = 3


@dataclass(frozen=True)
class TaskSpec:
    """One task: its name, where its environment comes from, and how people describe it.

    ``descriptions[0]`` is the canonical one (for built-in tasks, the paper-faithful
    Meta-World description); the rest are paraphrases.
    """

    name: str
    env_id: str | None = None
    entry_point: str | None = None
    descriptions: tuple[str, ...] = ()

    @property
    def description(self) -> str:
        """The canonical description, the one a run embeds by default."""
        return self.descriptions[0]

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name}
        if self.env_id:
            out["env_id"] = self.env_id
        if self.entry_point:
            out["entry_point"] = self.entry_point
        out["descriptions"] = list(self.descriptions)
        return out


def canonical_name(name: str) -> str:
    """``"Reach-v3"`` → ``"reach"``: lower case, no Meta-World suffix, no surrounding spaces."""
    name = name.strip().lower()
    return name[: -len(SUFFIX)] if name.endswith(SUFFIX) else name


@dataclass
class Catalogue:
    """An ordered mapping from task name to :class:`TaskSpec`."""

    tasks: dict[str, TaskSpec] = field(default_factory=dict)
    paper: tuple[str, ...] = ()

    def __contains__(self, name: object) -> bool:
        if not isinstance(name, str):
            return False
        key = canonical_name(name)
        return key in self.tasks or (NAMESPACE_SEP in key and key in namespaced_tasks().tasks)

    def __iter__(self):
        return iter(self.tasks.values())

    def __len__(self) -> int:
        return len(self.tasks)

    @property
    def names(self) -> list[str]:
        return list(self.tasks)

    def get(self, name: str) -> TaskSpec:
        """The task called ``name``; an unknown name raises an error listing the closest ones."""
        key = canonical_name(name)
        if key in self.tasks:
            return self.tasks[key]
        if NAMESPACE_SEP in key:
            return namespaced_task(key, name)
        hint = closest(key, self.tasks)
        msg = f"unknown task {name!r}"
        if hint:
            msg += f"; closest: {', '.join(hint)}"
        msg += " (`legion tasks` lists all)"
        raise LegionError(msg)

    def merged(self, other: Catalogue) -> Catalogue:
        """This catalogue extended by ``other``: new tasks are added; for a task both define,
        ``other``'s env fields win where given and its descriptions are appended."""
        tasks = dict(self.tasks)
        for name, spec in other.tasks.items():
            if name in tasks:
                old = tasks[name]
                extra = tuple(d for d in spec.descriptions if d not in old.descriptions)
                tasks[name] = TaskSpec(
                    name=name,
                    env_id=spec.env_id or old.env_id,
                    entry_point=spec.entry_point or old.entry_point,
                    descriptions=old.descriptions + extra,
                )
            else:
                tasks[name] = spec
        return Catalogue(tasks=tasks, paper=self.paper or other.paper)


# --------------------------------------------------------------------------- namespaces

#: Separates a namespace (a scene) from the task in a namespaced task name.
NAMESPACE_SEP = "/"


@dataclass(frozen=True)
class TaskNamespace:
    """A provider of namespaced tasks: ``provider`` is ``package.module:function``, the
    function returns a :class:`Catalogue` of ``PREFIX/NAME`` tasks; ``listing`` tells people
    how to list them (for error messages)."""

    provider: str
    listing: str


#: The task namespaces every catalogue resolves; :func:`register_namespace` adds one.
NAMESPACES: list[TaskNamespace] = [
    TaskNamespace(
        "legion.compose.catalogue:scene_catalogue",
        "`legion compose --list-scenes` lists the scenes' subtasks",
    )
]


def register_namespace(provider: str, listing: str) -> None:
    """Add a provider of namespaced tasks (``package.module:function``, see
    :class:`TaskNamespace`); it is imported on the next lookup of a namespaced name."""
    if ":" not in provider:
        raise LegionError(
            f"namespace provider {provider!r} must look like 'package.module:function'"
        )
    NAMESPACES.append(TaskNamespace(provider, listing))
    namespaced_tasks.cache_clear()


@cache
def namespaced_tasks() -> Catalogue:
    """Every namespaced task of every registered provider (imported on first use)."""
    out = Catalogue()
    for ns in NAMESPACES:
        module, _, attr = ns.provider.partition(":")
        try:
            provide = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as err:
            raise LegionError(f"cannot load the tasks of {ns.provider!r}: {err}") from None
        out = out.merged(provide())
    return out


def namespaced_task(key: str, name: str | None = None) -> TaskSpec:
    """The namespaced task ``key`` (canonical); an unknown one raises an error listing the
    closest namespaced names."""
    tasks = namespaced_tasks().tasks
    if key in tasks:
        return tasks[key]
    hint = closest(key, tasks)
    msg = f"unknown task {name or key!r}"
    if hint:
        msg += f"; closest: {', '.join(hint)}"
    listing = "; ".join(ns.listing for ns in NAMESPACES)
    raise LegionError(msg + (f" ({listing})" if listing else ""))


# --------------------------------------------------------------------------- file parsing


def _line_of(text: str, task: str, key: str | None = None) -> int:
    """Best-effort line number (1-based) of a task's table, or of ``key`` inside it."""
    lines = text.splitlines()
    header = re.compile(
        rf"^\s*(\[\s*tasks\s*\.\s*[\"']?{re.escape(task)}[\"']?\s*\]|[\"']?{re.escape(task)}[\"']?\s*:)"
    )
    start = next((i for i, line in enumerate(lines) if header.match(line)), None)
    if start is None:
        return 1
    if key:
        keyre = re.compile(rf"^\s*{re.escape(key)}\s*[=:]")
        for j in range(start + 1, len(lines)):
            if keyre.match(lines[j]):
                return j + 1
            if lines[j].lstrip().startswith("[tasks") or re.match(r"^\S.*:\s*$", lines[j]):
                break
    return start + 1


def _parse_text(text: str, source: str) -> dict[str, Any]:
    if source.endswith((".yaml", ".yml")):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            line = mark.line + 1 if mark else 1
            raise LegionError(f"{source}:{line}: not valid YAML: {err}") from None
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise LegionError(f"{source}: not valid TOML: {err}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise LegionError(f"{source}:1: the top level must be a table with a 'tasks' field")
    return data


def parse_catalogue(text: str, source: str = "<catalogue>") -> Catalogue:
    """Parse catalogue text (TOML, or YAML when ``source`` ends in .yaml/.yml).

    Every problem is reported as ``FILE:LINE: field ...``.
    """
    data = _parse_text(text, source)
    unknown = set(data) - {"tasks", "paper"}
    if unknown:
        raise LegionError(
            f"{source}:1: unknown top-level field(s) {sorted(unknown)}; valid: 'tasks', 'paper'"
        )
    raw_tasks = data.get("tasks")
    if not isinstance(raw_tasks, dict) or not raw_tasks:
        raise LegionError(f"{source}:1: field 'tasks' must be a non-empty table of tasks")
    tasks: dict[str, TaskSpec] = {}
    for raw_name, entry in raw_tasks.items():
        name = canonical_name(str(raw_name))
        where = f"{source}:{_line_of(text, str(raw_name))}"
        if not re.fullmatch(r"[a-z0-9][a-z0-9._-]*", name):
            raise LegionError(f"{where}: task name {raw_name!r} may use only a-z, 0-9, '.', '-'")
        if not isinstance(entry, dict):
            raise LegionError(f"{where}: task {name!r} must be a table with 'descriptions'")
        bad = set(entry) - {"env_id", "entry_point", "descriptions"}
        if bad:
            raise LegionError(
                f"{where}: task {name!r} has unknown field(s) {sorted(bad)}; "
                "valid: 'env_id', 'entry_point', 'descriptions'"
            )
        descs = entry.get("descriptions", [])
        if not isinstance(descs, list) or not all(isinstance(d, str) and d.strip() for d in descs):
            line = _line_of(text, str(raw_name), "descriptions")
            raise LegionError(
                f"{source}:{line}: field 'descriptions' of task {name!r} must be a list of "
                "non-empty strings"
            )
        for fld in ("env_id", "entry_point"):
            val = entry.get(fld)
            if val is not None and (not isinstance(val, str) or not val.strip()):
                line = _line_of(text, str(raw_name), fld)
                raise LegionError(f"{source}:{line}: field {fld!r} of task {name!r} must be text")
        entry_point = entry.get("entry_point")
        if entry_point is not None and ":" not in entry_point:
            line = _line_of(text, str(raw_name), "entry_point")
            raise LegionError(
                f"{source}:{line}: field 'entry_point' of task {name!r} must look like "
                "'package.module:ClassName'"
            )
        tasks[name] = TaskSpec(
            name=name,
            env_id=entry.get("env_id"),
            entry_point=entry_point,
            descriptions=tuple(d.strip() for d in descs),
        )
    paper = data.get("paper", [])
    if not isinstance(paper, list) or not all(isinstance(p, str) for p in paper):
        raise LegionError(f"{source}:1: field 'paper' must be a list of task names")
    return Catalogue(tasks=tasks, paper=tuple(canonical_name(p) for p in paper))


def _validate_complete(cat: Catalogue, source: str, text: str = "") -> None:
    """Every task must say where its env comes from and carry enough descriptions."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS as ALL_ENV_IDS

    for spec in cat:
        where = f"{source}:{_line_of(text, spec.name) if text else 1}"
        if not spec.env_id and not spec.entry_point:
            raise LegionError(
                f"{where}: task {spec.name!r} is not a Meta-World task; give it an 'env_id' "
                "(a Meta-World v3 id) or an 'entry_point'"
            )
        if spec.env_id and spec.env_id not in ALL_ENV_IDS:
            hint = closest(spec.env_id, ALL_ENV_IDS, n=3)
            raise LegionError(
                f"{where}: field 'env_id' of task {spec.name!r}: {spec.env_id!r} is not a "
                f"Meta-World v3 environment" + (f"; closest: {', '.join(hint)}" if hint else "")
            )
        if len(spec.descriptions) < MIN_DESCRIPTIONS:
            raise LegionError(
                f"{where}: task {spec.name!r} has {len(spec.descriptions)} description(s); "
                f"at least {MIN_DESCRIPTIONS} are required"
            )
    for name in cat.paper:
        if name not in cat.tasks:
            raise LegionError(f"{source}: field 'paper' names unknown task {name!r}")


@cache
def builtin_catalogue() -> Catalogue:
    """The catalogue shipped with LEGION: all 50 Meta-World v3 tasks."""
    text = resources.files("legion.tasks").joinpath("builtin.toml").read_text("utf-8")
    cat = parse_catalogue(text, "builtin.toml")
    _validate_complete(cat, "builtin.toml", text)
    return cat


def load_catalogue(path: str | Path | None = None) -> Catalogue:
    """The built-in catalogue, extended by the user file at ``path`` when given."""
    base = builtin_catalogue()
    if path is None:
        return base
    path = Path(path)
    try:
        text = path.read_text("utf-8")
    except OSError as err:
        raise LegionError(f"cannot read catalogue file {path}: {err.strerror}") from None
    extra = parse_catalogue(text, str(path))
    merged = base.merged(extra)
    # Only the user's entries can be wrong now; check them with the user's file for lines.
    _validate_complete(
        Catalogue(tasks={n: merged.tasks[n] for n in extra.tasks}, paper=extra.paper),
        str(path),
        text,
    )
    return merged


def paper_tasks() -> tuple[str, ...]:
    """The paper's ten tasks, in its easy-to-hard order."""
    return builtin_catalogue().paper
