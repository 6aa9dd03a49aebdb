"""A sweep specification: a preset, a grid of ``key=value`` settings and the resources of one
trial, read from YAML.

.. code-block:: yaml

    name: quick-main            # the sweep's name (its folder's default name)
    preset: quick               # the preset every trial starts from
    grid:                       # every combination is one trial
      agent: [legion, finetune, packnet]
      seed: [0, 1, 2]
    overrides: [eval_every=5000]  # applied to every trial (before the grid's values)
    variants:                   # optional: one more axis of the grid, of named override sets
      full: []
      hard-assignment: [legion.assignment=hard]
    resources: {threads: 1, gpus: 0}

A grid key is any key ``legion train`` takes (``agent``, ``seed``, ``stream``, ``recipe``,
``legion.detach_z``, ...). Each trial is an ordinary run folder named from its cell,
``agent-legion_seed-0``, under the sweep folder's ``trials/``; a variant adds
``variant-NAME`` (first) to the name and its overrides to the trial's. A key's values may
also be named, a mapping instead of a list, when a value is too long for a folder name::

    grid:
      stream: {table: "table/push,table/faucet-open,...", coffee: "coffee/coffee-push,..."}

names its trials ``stream-table_...``; ``--only stream=table`` selects by the name.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from legion.errors import LegionError
from legion.train.recipes import override_text

KEYS = {"name", "preset", "grid", "overrides", "variants", "resources"}
RESOURCES = {"threads", "gpus"}


@dataclass(frozen=True)
class Trial:
    """One cell of the grid: its name, its ``key=value`` settings and its run folder."""

    name: str
    settings: tuple[tuple[str, str], ...]
    out: Path
    extra: tuple[str, ...] = ()
    """The overrides of the trial's variant (its ``variant`` setting names it)."""
    labels: tuple[tuple[str, str], ...] = ()
    """The names of its named grid values (``key -> name``)."""

    def overrides(self) -> list[str]:
        keys = [f"{k}={v}" for k, v in self.settings if k != "variant"]
        return [*self.extra, *keys]


@dataclass
class SweepSpec:
    name: str
    preset: str
    grid: dict[str, list[Any] | dict[str, Any]]
    """Each key's values: a list, or a mapping of names to values (named values)."""
    overrides: list[str] = field(default_factory=list)
    threads: int = 1
    gpus: float = 0.0
    variants: dict[str, list[str]] = field(default_factory=dict)

    def axis(self, key: str) -> list[tuple[str | None, Any]]:
        """The (name or None, value) pairs of one grid key (a list, or named values)."""
        values = self.grid[key]
        if isinstance(values, dict):
            return [(str(n), v) for n, v in values.items()]
        return [(None, v) for v in values]

    def trials(self, root: Path) -> list[Trial]:
        """Every cell, in grid order (the variant varies slowest, the last key fastest)."""
        keys = list(self.grid)
        variants = list(self.variants.items()) or [(None, [])]
        out = []
        for variant, extra in variants:
            for cell in itertools.product(*(self.axis(k) for k in keys)):
                settings = tuple((k, override_text(v)) for k, (_, v) in zip(keys, cell))
                labels = tuple((k, n) for k, (n, _) in zip(keys, cell) if n is not None)
                shown = [(k, dict(labels).get(k, v)) for k, v in settings]
                if variant is not None:
                    settings = (("variant", str(variant)), *settings)
                    shown = [("variant", str(variant)), *shown]
                name = "_".join(f"{_slug(k)}-{_slug(v)}" for k, v in shown) or "trial"
                trial = Trial(name, settings, Path(root) / "trials" / name, tuple(extra), labels)
                out.append(trial)
        names = [t.name for t in out]
        if len(set(names)) != len(names):
            raise LegionError("two cells of the grid have the same name; make the values distinct")
        return out

    def extends(self, old: SweepSpec) -> bool:
        """Whether this spec holds every cell of ``old`` with the same settings, under the same
        preset, overrides and resources: ``old``'s grid grown by new values (more seeds,
        another variant), so that ``old``'s trial folders mean the same under this one."""
        same = (self.preset, self.overrides, self.threads, self.gpus)
        if same != (old.preset, old.overrides, old.threads, old.gpus):
            return False
        mine = {t.name: t.overrides() for t in self.trials(Path("."))}
        return all(mine.get(t.name) == t.overrides() for t in old.trials(Path(".")))

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "preset": self.preset,
            "grid": self.grid,
            "overrides": self.overrides,
            **({"variants": self.variants} if self.variants else {}),
            "resources": {"threads": self.threads, "gpus": self.gpus},
        }


def parse_only(items: list[str] | None) -> dict[str, set[str]]:
    """``--only KEY=V1,V2`` options as ``{key: {values}}`` (repeated keys add values)."""
    out: dict[str, set[str]] = {}
    for item in items or []:
        key, sep, values = item.partition("=")
        if not sep or not key.strip() or not values.strip():
            raise LegionError(f"--only {item!r}: expected KEY=VALUE[,VALUE...], e.g. seed=0,1")
        out.setdefault(key.strip(), set()).update(v.strip() for v in values.split(",") if v.strip())
    return out


def select(trials: list[Trial], only: dict[str, set[str]]) -> list[Trial]:
    """The trials whose settings match every ``only`` key (one of its values); a key or
    value that no trial has is an error naming the ones that exist."""
    if not only:
        return list(trials)
    present: dict[str, set[str]] = {}
    for t in trials:
        for k, v in (*t.settings, *t.labels):
            present.setdefault(k, set()).add(v)
    for key, values in only.items():
        if key not in present:
            raise LegionError(
                f"--only {key}: not a setting of this sweep; settings: {sorted(present)}"
            )
        missing = values - present[key]
        if missing:
            raise LegionError(
                f"--only {key}={','.join(sorted(missing))}: no trial has it; "
                f"{key} takes {', '.join(sorted(present[key]))}"
            )

    def matches(t: Trial, key: str, values: set[str]) -> bool:
        return dict(t.settings).get(key) in values or dict(t.labels).get(key) in values

    return [t for t in trials if all(matches(t, k, v) for k, v in only.items())]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "-", str(text)).strip("-") or "x"


def load_spec(path: str | Path) -> SweepSpec:
    """The spec in ``path``; a :class:`LegionError` naming the file and the problem."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise LegionError(f"{path}: sweep spec not found") from None
    except yaml.YAMLError as err:
        raise LegionError(f"{path}: not valid YAML ({err})") from None
    return parse_spec(data, str(path))


def parse_spec(data: Any, source: str = "spec") -> SweepSpec:
    def bad(problem: str) -> LegionError:
        return LegionError(f"{source}: {problem}")

    if not isinstance(data, dict):
        raise bad("a sweep spec is a mapping with keys name, preset, grid, overrides, resources")
    unknown = set(data) - KEYS
    if unknown:
        raise bad(f"unknown keys {sorted(unknown)}; valid: {sorted(KEYS)}")
    grid = data.get("grid") or {}
    if not isinstance(grid, dict):
        raise bad("grid must map each key to a list of values (or to named values)")
    grid = {
        str(k): {str(n): x for n, x in v.items()} if isinstance(v, dict) else v
        for k, v in grid.items()
    }
    grid = {k: v if isinstance(v, (list, dict)) else [v] for k, v in grid.items()}
    for k, v in grid.items():
        if not v:
            raise bad(f"grid key {k!r} has no values")
    overrides = data.get("overrides") or []
    if not isinstance(overrides, list) or not all(
        isinstance(o, str) and "=" in o for o in overrides
    ):
        raise bad("overrides must be a list of key=value strings")
    variants = data.get("variants") or {}
    if not isinstance(variants, dict) or not all(
        isinstance(v, list) and all(isinstance(o, str) and "=" in o for o in v)
        for v in variants.values()
    ):
        raise bad("variants must map each name to a list of key=value strings")
    if "variant" in grid:
        raise bad("'variant' is the variants' axis; it cannot also be a grid key")
    resources = data.get("resources") or {}
    if not isinstance(resources, dict) or set(resources) - RESOURCES:
        raise bad(f"resources takes {sorted(RESOURCES)}")
    threads = resources.get("threads", 1)
    if not isinstance(threads, int) or threads < 1:
        raise bad(f"resources.threads must be an integer >= 1, got {threads!r}")
    spec = SweepSpec(
        name=str(data.get("name") or Path(source).stem),
        preset=str(data.get("preset") or "quick"),
        grid=grid,
        overrides=list(overrides),
        threads=threads,
        gpus=float(resources.get("gpus", 0)),
        variants={str(k): list(v) for k, v in variants.items()},
    )
    _check_settings(spec, bad)
    return spec


def _check_settings(spec: SweepSpec, bad) -> None:
    """Every cell resolves to a valid training configuration (caught before anything runs)."""
    from legion.agents.method import make_method
    from legion.train.config import resolve_config

    for trial in spec.trials(Path(".")):
        try:
            cfg = resolve_config(spec.preset, spec.overrides + trial.overrides())
            method = make_method(cfg.agent, **cfg.method.options_for(cfg.agent))
            if cfg.mode not in method.modes:
                raise LegionError(f"agent {cfg.agent!r} does not run in {cfg.mode} mode")
        except LegionError as err:
            raise bad(f"cell {trial.name}: {err}") from None
