"""A command measured over several orders: per-subtask and whole-command success.

``legion compose "clean the table" --policy RUN_DIR --order random --orders 10`` runs the
command ten times, repetition ``i`` with seed ``--seed + i`` (its scene layout and, with
``--order random``, its order: repetition ``i`` is exactly ``legion compose ... --seed
SEED+i``). :func:`summarise` tallies the records of one policy (:class:`OrdersSummary`);
``--with-expert`` measures Meta-World's scripted experts on the same seeds and orders, the
scene's upper bound. :func:`write_summaries` writes ``summary.json``, ``summary.csv`` and
``summary.md`` (the Markdown table of :func:`markdown_table`, ready for a results page).

A subtask counts as a success when it reached its task's success while it ran (as in the
record); a command succeeds when every subtask did and every end-state check passed
(:attr:`~legion.compose.executor.CommandRecord.success`). A success at a subtask's first
step means its state already met the success before the policy did anything (drawer-close
after a failed drawer-open: the drawer is still closed); :attr:`StepTally.at_first_step`
counts those, and the table shows them beside the successes. With ``--experts-for`` the
scripted experts do the named subtasks (:class:`~legion.compose.policies.WithExperts`): the
table marks them, and :attr:`OrdersSummary.own_subtask_success` is the mean over the rest.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from legion.compose.executor import MAX_SUBTASK_STEPS, CommandRecord, Executor, write_record

#: The row names of the two whole-command rows of the table and the CSV.
MEAN_ROW = "subtasks (mean)"
#: The row of the subtasks the policy did itself, where the experts did some (--experts-for).
OWN_ROW = "subtasks by the policy (mean)"
COMMAND_ROW = "whole command"


@dataclass
class StepTally:
    """One plan step over all repetitions."""

    id: str  #: the plan's step id, e.g. ``drawer-close``
    task: str  #: the scene task, e.g. ``table/drawer-close``
    runs: int = 0
    successes: int = 0
    end_ok: int = 0  #: repetitions whose end-state check did not fail (superseded included)
    at_first_step: int = 0  #: successes at the subtask's first step (already done before it)
    by_expert: int = 0  #: repetitions in which the scripted expert did it (``--experts-for``)

    @property
    def success_rate(self) -> float:
        return self.successes / self.runs if self.runs else 0.0

    @property
    def end_ok_rate(self) -> float:
        return self.end_ok / self.runs if self.runs else 0.0


@dataclass
class OrdersSummary:
    """One policy's records of one command over several repetitions."""

    policy: str
    command: str | None
    plan: str | None
    scene: str
    seeds: list[int]
    orders: list[list[str]]  #: the step ids of every repetition, in the order run
    steps: list[StepTally]
    command_successes: int = 0
    end_states_ok: int = 0
    env_steps: int = 0
    records: list[str] = field(default_factory=list)  #: record.json of every repetition

    @property
    def commands(self) -> int:
        return len(self.orders)

    @property
    def command_success_rate(self) -> float:
        return self.command_successes / self.commands if self.commands else 0.0

    @property
    def subtask_success(self) -> float:
        """The mean success over every subtask of every repetition."""
        runs = sum(s.runs for s in self.steps)
        return sum(s.successes for s in self.steps) / runs if runs else 0.0

    @property
    def experts_for(self) -> list[str]:
        """The plan steps the scripted experts did in every repetition (``--experts-for``)."""
        return [s.id for s in self.steps if s.runs and s.by_expert == s.runs]

    @property
    def own_subtask_success(self) -> float | None:
        """The mean success over the subtasks the policy did itself (None: it did none)."""
        own = [s for s in self.steps if s.id not in self.experts_for]
        runs = sum(s.runs for s in own)
        return sum(s.successes for s in own) / runs if runs else None

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for tally, raw in zip(self.steps, out["steps"]):
            raw["success_rate"] = tally.success_rate
            raw["end_ok_rate"] = tally.end_ok_rate
        out["commands"] = self.commands
        out["command_success_rate"] = self.command_success_rate
        out["subtask_success"] = self.subtask_success
        out["experts_for"] = self.experts_for
        out["own_subtask_success"] = self.own_subtask_success
        return out


def summarise(
    records: Sequence[CommandRecord],
    orders: Sequence[Sequence[str]],
    step_ids: Sequence[str],
    files: Sequence[str | Path] = (),
) -> OrdersSummary:
    """Tally ``records`` (one per repetition; ``orders[i]``: the step ids repetition ``i``
    ran, in order) per plan step, ``step_ids`` giving the rows' order."""
    if not records or len(records) != len(orders):
        raise ValueError("one list of step ids per record is needed")
    first = records[0]
    tallies: dict[str, StepTally] = {}
    for sid in step_ids:
        task = next(
            s.task for r, o in zip(records, orders) for s, i in zip(r.subtasks, o) if i == sid
        )
        tallies[sid] = StepTally(id=sid, task=task)
    summary = OrdersSummary(
        policy=first.policy,
        command=first.command,
        plan=first.plan,
        scene=first.scene,
        seeds=[r.seed for r in records],
        orders=[list(o) for o in orders],
        steps=list(tallies.values()),
        records=[str(f) for f in files],
    )
    for record, order in zip(records, orders):
        for sub, sid in zip(record.subtasks, order):
            tally = tallies[sid]
            tally.runs += 1
            tally.successes += int(sub.success)
            tally.at_first_step += int(sub.success and sub.success_step == 1)
            tally.end_ok += int(sub.end_state is not False)
            tally.by_expert += int(sub.by_expert)
        summary.command_successes += int(record.success)
        summary.end_states_ok += int(record.end_state_ok)
        summary.env_steps += record.env_steps
    return summary


def _fraction(hits: int, runs: int, at_first_step: int = 0) -> str:
    if not runs:
        return "NA"
    first = f", {at_first_step} at step 1" if at_first_step else ""
    return f"{hits / runs:.2f} ({hits}/{runs}{first})"


def _label(summary: OrdersSummary) -> str:
    return f"{summary.policy} (upper bound)" if summary.policy == "expert" else summary.policy


def markdown_table(summaries: Sequence[OrdersSummary]) -> str:
    """One row per plan step (its success over the repetitions, and how many of those came
    at the subtask's first step), then the mean subtask success and the whole-command
    success; one column per policy."""
    head = summaries[0]
    seeds = head.seeds
    span = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}-{seeds[-1]}"
    lines = [
        f"{head.plan or head.command} on scene {head.scene}, {head.commands} order(s), {span}",
        "",
        "| subtask | " + " | ".join(_label(s) for s in summaries) + " |",
        "|---|" + "---|" * len(summaries),
    ]
    for i, step in enumerate(head.steps):
        tallies = [s.steps[i] for s in summaries]
        cells = [
            _fraction(t.successes, t.runs, t.at_first_step)
            + (", expert" if t.runs and t.by_expert == t.runs else "")
            for t in tallies
        ]
        lines.append(f"| {step.task} | " + " | ".join(cells) + " |")
    lines.append(f"| {MEAN_ROW} | " + " | ".join(f"{s.subtask_success:.2f}" for s in summaries))
    lines[-1] += " |"
    if any(s.experts_for for s in summaries):
        own = [s.own_subtask_success for s in summaries]
        cells = ["NA" if v is None else f"{v:.2f}" for v in own]
        lines.append(f"| {OWN_ROW} | " + " | ".join(cells) + " |")
    cells = [_fraction(s.command_successes, s.commands) for s in summaries]
    lines.append(f"| {COMMAND_ROW} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def csv_rows(summaries: Sequence[OrdersSummary]) -> list[list[Any]]:
    """``summary.csv``: one row per policy and plan step, then its whole-command rows (the
    mean over the policy's own subtasks too where the experts did some)."""
    rows: list[list[Any]] = [
        ["policy", "row", "task", "runs", "successes", "rate", "end_ok", "at_first_step"]
        + ["by_expert"]
    ]
    for s in summaries:
        for t in s.steps:
            rows.append([s.policy, t.id, t.task, t.runs, t.successes, f"{t.success_rate:.4f}"])
            rows[-1] += [t.end_ok, t.at_first_step, t.by_expert]
        runs = sum(t.runs for t in s.steps)
        hits = sum(t.successes for t in s.steps)
        first = sum(t.at_first_step for t in s.steps)
        rows.append([s.policy, MEAN_ROW, "", runs, hits, f"{s.subtask_success:.4f}", "", first, ""])
        if s.experts_for:
            own = [t for t in s.steps if t.id not in s.experts_for]
            rate = s.own_subtask_success
            rows.append(
                [s.policy, OWN_ROW, "", sum(t.runs for t in own), sum(t.successes for t in own)]
                + ["" if rate is None else f"{rate:.4f}", "", sum(t.at_first_step for t in own), ""]
            )
        rows.append(
            [s.policy, COMMAND_ROW, "", s.commands, s.command_successes]
            + [f"{s.command_success_rate:.4f}", s.end_states_ok, "", ""]
        )
    return rows


def write_summaries(summaries: Sequence[OrdersSummary], folder: Path) -> dict[str, Path]:
    """``summary.json`` (every policy's tallies, orders, seeds and record files),
    ``summary.csv`` and ``summary.md`` in ``folder``; returns their paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {name: folder / f"summary.{name}" for name in ("json", "csv", "md")}
    data = {"policies": [s.to_dict() for s in summaries]}
    paths["json"].write_text(json.dumps(data, indent=2) + "\n", "utf-8")
    with open(paths["csv"], "w", newline="", encoding="utf-8") as f:
        csv.writer(f).writerows(csv_rows(summaries))
    paths["md"].write_text(markdown_table(summaries), "utf-8")
    return paths


def instruction_embeddings(policy: Any, pairs: Sequence[tuple[str, str]], encoder: str):
    """The instructions' embeddings (``pairs``: task, instruction) for a policy that reads
    them (``policy.uses_language``), else None."""
    if not getattr(policy, "uses_language", False):
        return None
    from legion.language.embeddings import embed

    return list(embed([i for _, i in pairs], encoder))


def measure_orders(
    plan: Any,
    policy: Any,
    seeds: Sequence[int],
    runs: Sequence[Sequence[Any]],
    out: Path,
    *,
    command: str | None,
    max_steps: int = MAX_SUBTASK_STEPS,
    encoder: str = "minilm",
    on_record: Callable[[int, CommandRecord, Path, list[str]], None] | None = None,
) -> OrdersSummary:
    """Run ``plan`` once per repetition ``i`` (seed ``seeds[i]``, its steps ``runs[i]``, as
    ``plan.ordered`` gives them) with ``policy``, writing ``out/NN/record.json`` each, and
    tally them (:func:`summarise`). ``on_record(i, record, folder, ids)`` is called after
    every repetition (the command line prints a line and plots the timeline there)."""
    executor = Executor(plan.scene, [s.task for s in plan.steps], policy, max_steps=max_steps)
    pairs = [(s.task, plan.instruction(s)) for s in plan.steps]
    vectors = instruction_embeddings(policy, pairs, encoder)
    by_id = None if vectors is None else dict(zip([s.id for s in plan.steps], vectors))
    records, files = [], []
    for i, (seed, steps) in enumerate(zip(seeds, runs), 1):
        executor.seed = seed
        embeddings = None if by_id is None else [by_id[s.id] for s in steps]
        record = executor.run(
            [(s.task, plan.instruction(s)) for s in steps],
            command=command,
            plan=plan.name,
            embeddings=embeddings,
        )
        folder = Path(out) / f"{i:02d}"
        if on_record is not None:
            on_record(i, record, folder, [s.id for s in steps])
        files.append(write_record(record, folder))
        records.append(record)
    return summarise(
        records, [[s.id for s in steps] for steps in runs], [s.id for s in plan.steps], files
    )
