"""The ``long-horizon`` recipe: trained agents run their scene's command over orders after
training (``legion.reproduce.commands``), the scripted experts beside them, and the tables
built from those files — the same tables when rebuilt from the same files."""

import copy
import json
import shutil
from pathlib import Path

import pytest

from legion.errors import LegionError
from legion.reproduce.build import build, cell_name, load_entries
from legion.reproduce.commands import COMMANDS, measure_command, measure_trials, scene_of
from legion.reproduce.experiments import SCENE_STREAMS, Entry, fresh_rate, get_experiment
from legion.train.config import resolve_config
from legion.train.lifelong import make_learner
from runtools import SMOKE_LEGION, SMOKE_STREAM

COFFEE = SCENE_STREAMS["coffee"]


def test_a_stream_names_its_scene_and_so_its_command():
    assert scene_of(SCENE_STREAMS["table"]) == "table" and scene_of(COFFEE) == "coffee"
    assert COMMANDS["coffee"] == ("make the coffee", "given")
    with pytest.raises(LegionError, match="not the subtasks of one scene"):
        scene_of("reach,drawer-close")
    with pytest.raises(LegionError, match="not the subtasks of one scene"):
        scene_of("table/push,coffee/coffee-push")


def test_fresh_rate_leaves_out_the_subtasks_done_before_the_agent_acted():
    steps = [
        {"runs": 10, "successes": 10, "at_first_step": 10},  # a closed drawer, never touched
        {"runs": 10, "successes": 3, "at_first_step": 1},
    ]
    assert fresh_rate(steps) == pytest.approx(2 / 9)
    assert fresh_rate(steps[:1]) != fresh_rate(steps[:1])  # nan: nothing left to do


def test_the_experts_make_the_coffee_in_its_strict_order(tmp_path):
    data = measure_command("expert", "coffee", tmp_path, orders=2)
    assert data["order"] == "given" and data["commands"] == 2
    assert [o for o in data["orders"]] == [["coffee-push", "coffee-button", "coffee-pull"]] * 2
    assert data["command_success_rate"] == 1.0 and data["subtask_success"] == 1.0
    assert (tmp_path / "01" / "record.json").is_file()


def _trained(tmp_path: Path, name: str, overrides: list[str]) -> Path:
    cfg = resolve_config("smoke", overrides + [f"stream={COFFEE}", "steps_per_task=60"])
    run = tmp_path / "sweep" / name
    make_learner(cfg, run).train()
    return run


def test_trained_agents_are_measured_once_and_their_tables_rebuild_the_same(tmp_path, monkeypatch):
    import legion.reproduce.commands as commands

    monkeypatch.setattr(commands, "ORDERS", 2)
    trials = [
        ("legion-0", _trained(tmp_path, "legion-0", SMOKE_LEGION)),
        ("finetune-0", _trained(tmp_path, "finetune-0", SMOKE_STREAM + ["agent=finetune"])),
    ]
    results = tmp_path / "sweep" / "results"
    results.mkdir()
    index = []
    for (name, run), variant in zip(trials, ["legion+clone", "finetune"]):  # the recipe's axis
        shutil.copyfile(run / "summary.json", results / f"{name}.json")
        settings = {"variant": variant, "stream": COFFEE, "seed": "0"}
        index.append({"trial": name, "settings": settings, "summary": f"{name}.json"})
    (results / "index.json").write_text(json.dumps({"trials": index}))
    written = measure_trials(trials, results, log=lambda _: None)
    assert sorted(p.name for p in written) == [
        "expert-coffee.compose.json",
        "finetune-0.compose.json",
        "legion-0.compose.json",
    ]
    assert measure_trials(trials, results, log=lambda _: None) == []  # measured once
    data = json.loads((results / "legion-0.compose.json").read_text())
    assert data["mode"] == "recall" and data["commands"] == 2
    assert data["upper_bound"]["command_success_rate"] == 1.0
    assert (trials[0][1] / "compose" / "01" / "record.json").is_file()

    entries = load_entries(results)
    assert {e.agent for e in entries} == {"legion", "finetune"}
    assert all(e.extras["compose"]["command"] == "make the coffee" for e in entries)
    exp = get_experiment("long-horizon")
    assert exp.tables(entries) == exp.tables(load_entries(results))  # the same, rebuilt
    a = build(exp, "cpu", results, tmp_path / "a", "legion reproduce long-horizon --build-only")
    text = Path(a["markdown"]).read_text()
    assert "Long-horizon commands with the trained agents" in text
    assert "scripted experts (upper bound)" in text and "coffee/coffee-pull" in text
    assert "| make the coffee | given | legion+clone | 1 |" in text  # by the variant's name
    rows = json.loads(Path(a["headline"]).read_text())["rows"]
    assert rows[0]["experiment"] == "long-horizon"
    assert rows[0]["quantity"] == "legion+clone 'make the coffee' (given order)"


def test_the_subtasks_a_stream_does_not_train_are_left_to_the_experts():
    from legion.reproduce.commands import untrained_subtasks

    assert untrained_subtasks(SCENE_STREAMS["table"], "table") == ()
    assert untrained_subtasks("table/window-close,table/faucet-open", "table") == (
        "push",
        "drawer-open",
        "drawer-close",
        "button-press-topdown",
        "peg-unplug-side",
    )  # the plan's order
    assert untrained_subtasks("coffee/coffee-button", "coffee") == ("coffee-push", "coffee-pull")


def test_the_tables_rate_the_agents_own_subtasks_and_mark_the_experts_ones():
    def step(sid, successes, first=0):
        return {
            "id": sid,
            "task": f"table/{sid}",
            "runs": 10,
            "successes": successes,
            "at_first_step": first,
        }

    def compose(seed, own):
        steps = [step("push", 10), step("faucet-open", own), step("drawer-close", 10, 10)]
        return {
            "command": "clean the table",
            "order": "random",
            "commands": 10,
            "steps": steps,
            "command_success_rate": own / 10,
            "subtask_success": (20 + own) / 30,
            "experts_for": ["push"],
            "upper_bound": {
                "command_success_rate": 1.0,
                "subtask_success": 1.0,
                "steps": [step("push", 10), step("faucet-open", 10), step("drawer-close", 10)],
            },
        }

    summary = {"config": {"config": {"agent": "legion", "seed": 0}}, "metrics": {}}
    entries = [
        Entry({"variant": "legion+clone", "seed": str(s)}, summary, {"compose": compose(s, own)})
        for s, own in ((0, 4), (1, 6))
    ]
    commands, per_step = get_experiment("long-horizon").tables(entries)
    (row, experts) = commands.rows
    assert row[2:4] == ["legion+clone", "2"] and row[4].startswith("0.50 [")  # whole command
    # the agent's own subtasks: faucet-open 0.4 and 0.6, drawer-close always 1.0 -> 0.75;
    # not yet done leaves out drawer-close (done at its first step): faucet-open alone, 0.50
    assert row[5].startswith("0.75 [") and row[6].startswith("0.50 [")
    assert experts[4:] == ["1.00", "1.00", "1.00"]  # over the same two subtasks
    assert "the scripted experts did push" in commands.note
    assert [r[1:] for r in per_step.rows][0] == ["table/push", "expert", "1.00"]
    assert "expert: done by the scripted expert" in per_step.note
    # a seed whose agent did push itself counts for push; the other seed does not
    mixed = copy.deepcopy(entries)
    mixed[1].extras["compose"]["experts_for"] = []
    mixed[1].extras["compose"]["steps"][0]["successes"] = 3
    _, per_step = get_experiment("long-horizon").tables(mixed)
    assert per_step.rows[0][2] == "0.30"
    (headline,) = get_experiment("long-horizon").headline(entries, "cpu")
    assert headline.quantity == (
        "legion+clone 'clean the table' (random order, the experts doing 1 untrained subtasks)"
    )


def test_a_report_names_a_scene_stream_by_its_grid_name():
    """The long-horizon grid names its streams (``table``, ``coffee``): the report's sections
    and figure files say ``legion+clone/table``, not the seven subtasks joined."""
    spec = get_experiment("long-horizon").spec("cpu")
    settings = {"variant": "legion+clone", "stream": SCENE_STREAMS["table"], "seed": "0"}
    entry = Entry(settings=settings, summary={})
    assert cell_name(entry, spec) == "legion+clone/table"
    assert cell_name(entry) == f"legion+clone/{SCENE_STREAMS['table']}"
