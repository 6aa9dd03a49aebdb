"""After training: a trained agent's long-horizon commands, measured over several orders.

The ``long-horizon`` recipe trains on the subtasks of a scene (``table/...`` or
``coffee/...``) and then runs the scene's command with the trained agent, as ``legion compose
COMMAND --policy RUN --order ORDER --orders N`` would (:func:`legion.compose.measure.
measure_orders`): "clean the table" in random orders, "make the coffee" in its strict order.
Meta-World's scripted experts run the same seeds and orders once per scene, the upper bound.
A stream that trains only some of the command's subtasks (those its budget can learn) leaves
the others, the ones it does not train, to the scripted experts in the agent's commands
(:func:`untrained_subtasks`, ``legion compose --experts-for``), so the command still
measures the agent's own subtasks where the command puts them.

A measurement is one JSON file beside the trial's summary in the sweep's results
(``TRIAL.compose.json``; the experts: ``expert-SCENE.compose.json``), the tallies of
:class:`~legion.compose.measure.OrdersSummary`. A trial that already has its file is not
measured again (unless its experts did other subtasks than its stream now leaves them), so an
interrupted recipe picks up where it stopped.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from legion.atomic import atomic_write_json
from legion.errors import LegionError

#: Per scene: the command its agents are asked, and the order of its subtasks.
COMMANDS: dict[str, tuple[str, str]] = {
    "table": ("clean the table", "random"),
    "coffee": ("make the coffee", "given"),
}
#: Repetitions of a command per trained agent (repetition i: seed i, its layout and order).
ORDERS = 10
#: The z of a trained LEGION agent in the scene (``legion compose --mode``): recalled from
#: its knowledge space where it has one, else the posterior mean (other agents have no z).
MODE = "recall"
SUFFIX = "compose"


def scene_of(stream: str | list[str]) -> str:
    """The scene whose subtasks a stream trains (``table/push,...`` -> ``table``)."""
    tasks = stream.split(",") if isinstance(stream, str) else list(stream)
    scenes = {t.split("/", 1)[0] for t in tasks if "/" in t}
    if len(scenes) != 1 or len(scenes) * len(tasks) != sum("/" in t for t in tasks):
        raise LegionError(f"stream {stream!r} is not the subtasks of one scene")
    (scene,) = scenes
    if scene not in COMMANDS:
        raise LegionError(f"no long-horizon command for scene {scene!r}; known: {sorted(COMMANDS)}")
    return scene


def z_mode(config: dict[str, Any]) -> str:
    """:data:`MODE` for a LEGION run with a knowledge space, else ``mean``."""
    has_space = config.get("legion", {}).get("knowledge_space", True)
    return MODE if config.get("agent") == "legion" and has_space else "mean"


def measure_command(
    policy_spec: str,
    scene: str,
    out: Path,
    orders: int | None = None,
    mode: str = "mean",
    experts_for: tuple[str, ...] = (),
) -> dict[str, Any]:
    """The scene's command run ``orders`` times by ``policy_spec`` (a run folder, or
    ``expert``), the scripted experts doing the subtasks ``experts_for``; records under
    ``out``; returns the summary as JSON data."""
    from legion.compose.measure import measure_orders
    from legion.compose.plans import load_plans
    from legion.compose.policies import load_policy

    command, order = COMMANDS[scene]
    plan = load_plans(None).match(command).plan
    seeds = list(range(ORDERS if orders is None else orders))
    runs = [plan.ordered(order, seed=s) for s in seeds]
    policy = load_policy(policy_spec, mode=mode, experts_for=experts_for)
    summary = measure_orders(plan, policy, seeds, runs, out, command=command)
    head = {"policy_spec": policy_spec, "mode": mode, "order": order}
    return {**head, "expert_tasks": list(experts_for), **summary.to_dict()}


def measure_trials(
    trials: list[tuple[str, Path]], results: Path, log: Callable[[str], None] = print
) -> list[Path]:
    """For every finished trial (name, run folder) without its file in ``results``, measure
    its scene's command, with the scripted experts' tally on the same seeds and orders
    (measured once per scene, ``expert-SCENE.compose.json``) as its ``upper_bound``.
    Returns the files written."""
    written = []
    experts: dict[str, dict[str, Any]] = {}
    for name, run in trials:
        target = results / f"{name}.{SUFFIX}.json"
        config = json.loads((run / "config.json").read_text())["config"]
        scene = scene_of(config["stream"])
        untrained = untrained_subtasks(config["stream"], scene)
        if target.is_file():
            done = json.loads(target.read_text()).get("expert_tasks", [])
            if done == list(untrained):
                continue
            log(f"{name}: measured with the experts on {done or 'no subtask'}; measuring again")
        if scene not in experts:
            experts[scene] = _expert(scene, results, log, written)
        by = f", the experts doing {', '.join(untrained)}" if untrained else ""
        log(f"measuring {name}: {COMMANDS[scene][0]!r} x {ORDERS}{by}")
        data = measure_command(
            str(run), scene, run / SUFFIX, mode=z_mode(config), experts_for=untrained
        )
        atomic_write_json(target, {**data, "upper_bound": experts[scene]})
        written.append(target)
    return written


def untrained_subtasks(stream: str | list[str], scene: str) -> tuple[str, ...]:
    """The subtasks of the scene's command that ``stream`` does not train (the scripted
    experts do them when the trained agent runs the command), in the plan's order."""
    from legion.compose.plans import load_plans

    tasks = stream.split(",") if isinstance(stream, str) else list(stream)
    trained = {t.split("/", 1)[1] for t in tasks}
    plan = load_plans(None).match(COMMANDS[scene][0]).plan
    return tuple(s.task for s in plan.steps if s.task not in trained)


def _expert(scene: str, results: Path, log: Callable[[str], None], written: list[Path]):
    target = results / f"expert-{scene}.{SUFFIX}.json"
    if target.is_file():
        return json.loads(target.read_text())
    log(f"measuring the scripted experts on {COMMANDS[scene][0]!r} x {ORDERS}")
    data = measure_command("expert", scene, results.parent / "expert" / scene)
    atomic_write_json(target, data)
    written.append(target)
    return data
