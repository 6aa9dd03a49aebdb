"""Plans from language: the plan library and matching commands to plans.

A plan (``plans.yaml``, format in its header) names a scene, the phrases people use for
the command, and the subtasks with their ordering constraints: ``order: strict`` plans run
only as listed ("make the coffee"); ``order: any`` plans run in any order that respects each
step's ``after`` list ("clean the table").

A command is matched to the plan with the most similar phrase: the cosine similarity of
their sentence embeddings (``legion.language``, the packaged MiniLM by default), so
paraphrases ("tidy up the table") reach the same plan. A command that matches a phrase
exactly (ignoring case, spaces and final punctuation) needs no encoder; the embeddings of
the built-in phrases ship in ``plan_phrases_minilm.npz`` (rebuilt by
``legion compose --build-plan-cache``). Below :data:`MATCH_THRESHOLD` the command is
unknown and the error lists the closest plans.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from legion.compose.scenes import _NAME, load_named_entries
from legion.compose.scenes import _check_fields as _fields
from legion.errors import LegionError, closest

#: The least cosine similarity between a command and a phrase that counts as a match.
MATCH_THRESHOLD = 0.6
PHRASE_CACHE = "plan_phrases_minilm.npz"
ORDER_MODES = ("given", "random")


@dataclass(frozen=True)
class PlanStep:
    id: str
    task: str
    instruction: str | None = None
    after: tuple[str, ...] = ()


@dataclass(frozen=True)
class Plan:
    name: str
    scene: str
    phrases: tuple[str, ...]
    steps: tuple[PlanStep, ...]
    strict: bool = False
    description: str = ""

    def instruction(self, step: PlanStep) -> str:
        """What the agent is told for ``step``: its own instruction or the task's canonical
        description."""
        if step.instruction:
            return step.instruction
        from legion.tasks.catalogue import builtin_catalogue

        return builtin_catalogue().get(step.task).description

    def ordered(self, order: str | list[str] = "given", seed: int = 0) -> list[PlanStep]:
        """The steps in the ``given`` order, a ``random`` order that respects every
        ``after`` (strict plans refuse it), or an explicit list of step ids."""
        steps = {s.id: s for s in self.steps}
        if isinstance(order, str) and order == "given":
            return list(self.steps)
        if self.strict:
            if isinstance(order, list) and order == [s.id for s in self.steps]:
                return list(self.steps)
            raise LegionError(
                f"plan {self.name!r} is strictly ordered "
                f"({' -> '.join(s.id for s in self.steps)}) and cannot be reordered; "
                "use --order given"
            )
        if isinstance(order, str) and order == "random":
            rng = np.random.default_rng(seed)
            done: list[str] = []
            while len(done) < len(steps):
                ready = [i for i, s in steps.items() if i not in done and set(s.after) <= set(done)]
                done.append(ready[int(rng.integers(len(ready)))])
            return [steps[i] for i in done]
        if isinstance(order, str):
            raise LegionError(
                f"unknown order {order!r}: use {', '.join(ORDER_MODES)} or a comma-separated "
                "list of step ids"
            )
        unknown = [i for i in order if i not in steps]
        if unknown and len(order) == 1:
            hint = closest(order[0], [*ORDER_MODES, *steps])
            raise LegionError(
                f"unknown order {order[0]!r}"
                + (f" (closest: {', '.join(hint)})" if hint else "")
                + f": use {', '.join(ORDER_MODES)} or a comma-separated list of the step "
                f"ids of plan {self.name!r} ({', '.join(steps)})"
            )
        if unknown:
            hint = closest(unknown[0], steps)
            raise LegionError(
                f"plan {self.name!r} has no step {unknown[0]!r}"
                + (f"; closest: {', '.join(hint)}" if hint else "")
                + f" (steps: {', '.join(steps)})"
            )
        if sorted(order) != sorted(steps):
            missing = [i for i in steps if i not in order]
            raise LegionError(
                f"an order of plan {self.name!r} must name every step once"
                + (f"; missing: {', '.join(missing)}" if missing else "; some appear twice")
            )
        for pos, i in enumerate(order):
            late = [a for a in steps[i].after if a not in order[:pos]]
            if late:
                raise LegionError(
                    f"plan {self.name!r}: step {i!r} must come after {', '.join(late)}"
                )
        return [steps[i] for i in order]

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "scene": self.scene,
            "description": self.description,
            "order": "strict" if self.strict else "any",
            "phrases": list(self.phrases),
            "subtasks": [
                {"id": s.id, "task": s.task, "after": list(s.after), "instruction": s.instruction}
                for s in self.steps
            ],
        }


@dataclass(frozen=True)
class PlanMatch:
    plan: Plan
    phrase: str
    similarity: float
    exact: bool


def normalise(text: str) -> str:
    """Lower case, single spaces, no final punctuation."""
    return re.sub(r"[\s.!?,;:]+$", "", " ".join(text.lower().split()))


# --------------------------------------------------------------------------- parsing


def _step(item: Any, where: str) -> PlanStep:
    if isinstance(item, str):
        return PlanStep(id=item.strip(), task=item.strip())
    item = _fields(item, {"task", "id", "after", "instruction"}, where)
    task = item.get("task")
    if not isinstance(task, str) or not task.strip():
        raise LegionError(f"{where}: field 'task' must name a subtask")
    after = item.get("after", [])
    if isinstance(after, str):
        after = [after]
    if not isinstance(after, list) or not all(isinstance(a, str) for a in after):
        raise LegionError(f"{where}: field 'after' must be a list of step ids")
    instruction = item.get("instruction")
    if instruction is not None and (not isinstance(instruction, str) or not instruction.strip()):
        raise LegionError(f"{where}: field 'instruction' must be text")
    return PlanStep(
        id=str(item.get("id", task)).strip(),
        task=task.strip(),
        instruction=instruction.strip() if instruction else None,
        after=tuple(a.strip() for a in after),
    )


def parse_plans(text: str, source: str = "<plans>") -> dict[str, Plan]:
    """Plans from YAML text (format: the header of ``plans.yaml``), each checked against
    its scene's subtasks."""
    from legion.compose.scenes import get_scene
    from legion.compose.subtasks import scene_subtasks

    data = load_named_entries(text, source, "plan")
    plans: dict[str, Plan] = {}
    for name, entry in data.items():
        name = str(name)
        where = f"{source}: plan {name!r}"
        if not _NAME.fullmatch(name):
            raise LegionError(f"{where}: a plan name may use only a-z, 0-9 and '-'")
        entry = _fields(entry, {"scene", "description", "phrases", "order", "subtasks"}, where)
        scene_name = entry.get("scene")
        if not isinstance(scene_name, str):
            raise LegionError(f"{where}: field 'scene' must name a scene")
        try:
            scene = get_scene(scene_name)
        except LegionError as err:
            raise LegionError(f"{where}: {err}") from None
        phrases = entry.get("phrases")
        if (
            not isinstance(phrases, list)
            or not phrases
            or not all(isinstance(p, str) and p.strip() for p in phrases)
        ):
            raise LegionError(f"{where}: field 'phrases' must be a list of non-empty strings")
        order = entry.get("order", "any")
        if order not in ("any", "strict"):
            raise LegionError(f"{where}: field 'order' must be 'any' or 'strict', got {order!r}")
        raw_steps = entry.get("subtasks")
        if not isinstance(raw_steps, list) or not raw_steps:
            raise LegionError(f"{where}: field 'subtasks' must be a non-empty list")
        steps = [_step(item, f"{where}, subtask {i + 1}") for i, item in enumerate(raw_steps)]
        available = scene_subtasks(scene)
        ids: list[str] = []
        for i, s in enumerate(steps, 1):
            sw = f"{where}, subtask {i}"
            if s.task not in available:
                hint = closest(s.task, available)
                raise LegionError(
                    f"{sw}: {s.task!r} is not a subtask of scene {scene.name!r}"
                    + (f"; closest: {', '.join(hint)}" if hint else "")
                    + f" (its subtasks: {', '.join(available)})"
                )
            if s.id in ids:
                raise LegionError(f"{sw}: step id {s.id!r} appears twice; give one an 'id'")
            for a in s.after:
                if a not in [x.id for x in steps]:
                    raise LegionError(f"{sw}: 'after' names unknown step {a!r}")
                if a not in ids:
                    raise LegionError(
                        f"{sw}: step {s.id!r} must come after {a!r}, so list it after {a!r}"
                    )
            ids.append(s.id)
        plans[name] = Plan(
            name=name,
            scene=scene.name,
            phrases=tuple(p.strip() for p in phrases),
            steps=tuple(steps),
            strict=order == "strict",
            description=" ".join(str(entry.get("description", "")).split()),
        )
    return plans


@cache
def builtin_plans() -> dict[str, Plan]:
    text = resources.files("legion.compose").joinpath("plans.yaml").read_text("utf-8")
    return parse_plans(text, "plans.yaml")


# --------------------------------------------------------------------------- matching


@cache
def phrase_cache():
    """The shipped embeddings of the built-in plan phrases (an ``EmbeddingCache``)."""
    from legion.language.embeddings import EmbeddingCache

    with resources.as_file(resources.files("legion.compose").joinpath(PHRASE_CACHE)) as p:
        if not p.exists():
            return EmbeddingCache(model="", vectors={})
        return EmbeddingCache.load(p)


def phrase_vectors(texts: list[str], encoder: str = "minilm") -> np.ndarray:
    """Unit-length embeddings of ``texts``: from the phrase cache when the default encoder
    is asked for, otherwise (and for texts not cached) from ``legion.language.embed``."""
    from legion.language.embeddings import embed

    vecs = embed(texts, encoder, caches=(phrase_cache(),)).astype(np.float64)
    return vecs / np.maximum(np.linalg.norm(vecs, axis=1, keepdims=True), 1e-12)


def build_phrase_cache(encoder: str = "minilm"):
    """Embed every built-in plan phrase with the live encoder."""
    from legion.language.embeddings import EmbeddingCache, _encoder

    enc = _encoder(encoder)
    texts = list(dict.fromkeys(p for plan in builtin_plans().values() for p in plan.phrases))
    return EmbeddingCache(model=enc.name, vectors=dict(zip(texts, enc.encode(texts))))


def default_phrase_cache_path() -> Path:
    return Path(__file__).with_name(PHRASE_CACHE)


class PlanLibrary:
    """Plans by name, and matching of commands to them."""

    def __init__(self, plans: dict[str, Plan], encoder: str = "minilm") -> None:
        if not plans:
            raise LegionError("the plan library is empty")
        self.plans = dict(plans)
        self.encoder = encoder

    def __contains__(self, name: object) -> bool:
        return name in self.plans

    def get(self, name: str) -> Plan:
        if name in self.plans:
            return self.plans[name]
        hint = closest(name, self.plans)
        raise LegionError(
            f"unknown plan {name!r}"
            + (f"; closest: {', '.join(hint)}" if hint else "")
            + f" (plans: {', '.join(self.plans)})"
        )

    def _phrases(self) -> list[tuple[Plan, str]]:
        return [(plan, p) for plan in self.plans.values() for p in plan.phrases]

    def ranked(self, command: str) -> list[PlanMatch]:
        """Every plan with its best phrase and similarity to ``command``, best first."""
        pairs = self._phrases()
        key = normalise(command)
        exact = [
            (plan, p)
            for plan, p in pairs
            if key in (normalise(p), normalise(plan.name.replace("-", " ")))
        ]
        if exact:
            plan, phrase = exact[0]
            rest = [p for p in self.plans.values() if p.name != plan.name]
            return [PlanMatch(plan, phrase, 1.0, True)] + [
                PlanMatch(p, p.phrases[0], float("nan"), False) for p in rest
            ]
        vecs = phrase_vectors([p for _, p in pairs], self.encoder)
        query = phrase_vectors([command], self.encoder)[0]
        sims = vecs @ query
        best: dict[str, PlanMatch] = {}
        for (plan, phrase), sim in zip(pairs, sims):
            if plan.name not in best or sim > best[plan.name].similarity:
                best[plan.name] = PlanMatch(plan, phrase, float(sim), False)
        return sorted(best.values(), key=lambda m: -m.similarity)

    def match(self, command: str) -> PlanMatch:
        """The plan ``command`` asks for; an unknown command raises an error listing the
        closest plans."""
        if not command.strip():
            raise LegionError("empty command; say what to do, e.g. 'clean the table'")
        ranked = self.ranked(command)
        if ranked[0].exact or ranked[0].similarity >= MATCH_THRESHOLD:
            return ranked[0]
        listing = "; ".join(
            f"{m.plan.name} ({m.phrase!r}, similarity {m.similarity:.2f})" for m in ranked[:3]
        )
        raise LegionError(
            f"no plan matches {command!r} (best similarity {ranked[0].similarity:.2f} < "
            f"{MATCH_THRESHOLD}); closest plans: {listing} (`legion compose --list` shows all)"
        )


def load_plans(path: str | Path | None = None, encoder: str = "minilm") -> PlanLibrary:
    """The built-in plans, extended (or overridden, by name) by the plans in ``path``."""
    plans = dict(builtin_plans())
    if path is not None:
        path = Path(path)
        try:
            text = path.read_text("utf-8")
        except OSError as err:
            raise LegionError(f"cannot read plan file {path}: {err.strerror}") from None
        plans.update(parse_plans(text, str(path)))
    return PlanLibrary(plans, encoder=encoder)
