"""Plans from language: the plan library, orders, matching with the sentence encoder, and
the ``legion compose`` command."""

import json

import numpy as np
import pytest

from legion.cli import main
from legion.compose.plans import (
    MATCH_THRESHOLD,
    builtin_plans,
    load_plans,
    parse_plans,
    phrase_cache,
)
from legion.errors import LegionError

LIBRARY = load_plans()
CLEAN = LIBRARY.get("clean-the-table")
COFFEE = LIBRARY.get("make-the-coffee")


def test_builtin_plans():
    assert set(builtin_plans()) == {"clean-the-table", "make-the-coffee"}
    assert CLEAN.scene == "table" and not CLEAN.strict
    assert len(CLEAN.steps) == 7, "the paper's 'clean the table' has seven subtasks"
    assert {s.task for s in CLEAN.steps} == {
        "push",
        "drawer-open",
        "drawer-close",
        "window-close",
        "button-press-topdown",
        "faucet-open",
        "peg-unplug-side",
    }
    assert COFFEE.strict and [s.task for s in COFFEE.steps] == [
        "coffee-push",
        "coffee-button",
        "coffee-pull",
    ]
    # agents are told the canonical description they were trained with
    assert CLEAN.instruction(CLEAN.steps[0]).startswith("Push the puck to a goal")


def test_random_orders_respect_the_constraints_and_the_seed():
    orders = {tuple(s.id for s in CLEAN.ordered("random", seed=k)) for k in range(40)}
    assert len(orders) > 20
    for order in orders:
        assert order.index("drawer-open") < order.index("drawer-close")
        assert sorted(order) == sorted(s.id for s in CLEAN.steps)
    assert CLEAN.ordered("random", seed=5) == CLEAN.ordered("random", seed=5)
    assert CLEAN.ordered("given") == list(CLEAN.steps)


def test_explicit_orders_are_checked():
    ids = [s.id for s in CLEAN.steps]
    ok = ids[::-1]
    ok.remove("drawer-open")
    ok.insert(0, "drawer-open")
    assert [s.id for s in CLEAN.ordered(ok)] == ok
    bad = ["drawer-close", *[i for i in ids if i != "drawer-close"]]
    with pytest.raises(LegionError, match="must come after drawer-open"):
        CLEAN.ordered(bad)
    with pytest.raises(LegionError, match="missing: push"):
        CLEAN.ordered(ids[1:])
    with pytest.raises(LegionError, match="no step 'pushh'.*closest: push"):
        CLEAN.ordered(["pushh", *ids[1:]])
    with pytest.raises(LegionError, match="unknown order"):
        CLEAN.ordered("backwards")
    with pytest.raises(LegionError, match=r"unknown order 'randm' \(closest: random\)"):
        CLEAN.ordered(["randm"])  # the CLI's --order randm


def test_strict_plan_refuses_reordering():
    with pytest.raises(LegionError, match="strictly ordered"):
        COFFEE.ordered("random", seed=0)
    with pytest.raises(LegionError, match="strictly ordered"):
        COFFEE.ordered(["coffee-button", "coffee-push", "coffee-pull"])
    given = [s.id for s in COFFEE.steps]
    assert [s.id for s in COFFEE.ordered(given)] == given


@pytest.mark.parametrize(
    "body, message",
    [
        ("  scene: table\n  phrases: [x]\n  subtasks: [coffee-push]\n", "not a subtask of scene"),
        ("  scene: table\n  phrases: [x]\n  subtasks: [pushh]\n", "closest: push"),
        ("  scene: kitchen\n  phrases: [x]\n  subtasks: [push]\n", "unknown scene"),
        ("  scene: table\n  phrases: []\n  subtasks: [push]\n", "'phrases'"),
        ("  scene: table\n  phrases: [x]\n  subtasks: []\n", "'subtasks'"),
        ("  scene: table\n  phrases: [x]\n  order: sometimes\n  subtasks: [push]\n", "'order'"),
        ("  scene: table\n  phrases: [x]\n  subtasks: [push, push]\n", "appears twice"),
        (
            "  scene: table\n  phrases: [x]\n  subtasks:\n"
            "    - {task: drawer-close, after: [drawer-open]}\n    - drawer-open\n",
            "list it after",
        ),
        (
            "  scene: table\n  phrases: [x]\n  subtasks:\n    - {task: push, after: [lunch]}\n",
            "unknown step 'lunch'",
        ),
        ("  scene: table\n  phrases: [x]\n  subtasks: [push]\n  colour: red\n", "unknown field"),
    ],
)
def test_plan_file_errors_name_the_problem(body, message):
    with pytest.raises(LegionError, match=message):
        parse_plans("my-plan:\n" + body, "mine.yaml")


def test_user_plans_extend_the_library(tmp_path):
    path = tmp_path / "plans.yaml"
    path.write_text(
        "shut-everything:\n  scene: table\n  phrases: [shut everything]\n  order: strict\n"
        "  subtasks: [window-close, {task: drawer-close, instruction: Close the drawer.}]\n"
    )
    library = load_plans(path)
    assert set(library.plans) == {*builtin_plans(), "shut-everything"}
    match = library.match("Shut everything!")
    assert match.exact and match.plan.name == "shut-everything"
    assert match.plan.instruction(match.plan.steps[1]) == "Close the drawer."


def test_exact_phrases_match_without_an_encoder(monkeypatch):
    import legion.compose.plans as plans

    def no_encoder(*args, **kwargs):
        raise AssertionError("the encoder must not be needed")

    monkeypatch.setattr(plans, "phrase_vectors", no_encoder)
    for command, plan in [
        ("clean the table", "clean-the-table"),
        ("  Tidy up the table. ", "clean-the-table"),
        ("Make the coffee!", "make-the-coffee"),
        ("make the coffee", "make-the-coffee"),
    ]:
        m = LIBRARY.match(command)
        assert m.exact and m.plan.name == plan and m.similarity == 1.0


# ------------------------------------------------------------------ with the sentence encoder


@pytest.mark.parametrize(
    "command, plan",
    [
        ("please clean up this table", "clean-the-table"),
        ("could you tidy the table up", "clean-the-table"),
        ("clear everything off the table", "clean-the-table"),
        ("brew me some coffee", "make-the-coffee"),
        ("I would like a cup of coffee", "make-the-coffee"),
        ("prepare an espresso for me", "make-the-coffee"),
    ],
)
def test_paraphrases_reach_the_right_plan(command, plan):
    m = LIBRARY.match(command)
    assert m.plan.name == plan and not m.exact
    assert m.similarity >= MATCH_THRESHOLD


@pytest.mark.parametrize(
    "command, first, absent",
    [
        ("run a bath", "turn-on-the-water", "shut-everything"),
        ("lock up the house", "shut-everything", "press-the-button"),
    ],
)
def test_unknown_commands_list_the_three_closest_plans_best_first(tmp_path, command, first, absent):
    path = tmp_path / "plans.yaml"
    path.write_text(
        "shut-everything:\n  scene: table\n"
        "  phrases: [shut everything, close the drawer and the window]\n"
        "  subtasks: [window-close, drawer-close]\n"
        "press-the-button:\n  scene: table\n  phrases: [press the button]\n"
        "  subtasks: [button-press-topdown]\n"
        "turn-on-the-water:\n  scene: table\n  phrases: [turn on the water, open the tap]\n"
        "  subtasks: [faucet-open]\n"
    )
    library = load_plans(path)
    assert len(library.plans) == 5
    with pytest.raises(LegionError, match="no plan matches") as err:
        library.match(command)
    listing = str(err.value).split("closest plans: ", 1)[1]
    assert listing.startswith(first) and listing.count("similarity") == 3
    assert absent not in listing


@pytest.mark.parametrize("command", ["open the door", "fly to the moon", "wash the dishes"])
def test_unknown_commands_list_the_closest_plans(command):
    with pytest.raises(LegionError) as err:
        LIBRARY.match(command)
    text = str(err.value)
    assert "no plan matches" in text and "closest plans:" in text
    assert "clean-the-table" in text and "make-the-coffee" in text


def test_shipped_phrase_embeddings_equal_the_live_encoder():
    from legion.language.embeddings import _encoder
    from legion.language.encoder import packaged_model_id

    cache = phrase_cache()
    phrases = [p for plan in builtin_plans().values() for p in plan.phrases]
    assert set(phrases) <= set(cache.vectors), "rebuild: legion compose --build-plan-cache"
    assert cache.model == packaged_model_id()
    live = _encoder("minilm").encode(phrases)
    np.testing.assert_allclose(np.stack([cache.vectors[p] for p in phrases]), live, atol=1e-4)


# ------------------------------------------------------------------ the command line


def run_cli(capsys, *argv):
    code = main(["compose", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_plan_only_json(capsys):
    code, out, _ = run_cli(capsys, "clean the table", "--plan-only", "--format", "json")
    assert code == 0
    plan = json.loads(out)
    assert plan["plan"] == "clean-the-table" and plan["scene"] == "table"
    assert [s["task"] for s in plan["subtasks"]] == [f"table/{s.task}" for s in CLEAN.steps]
    assert all(s["instruction"] for s in plan["subtasks"])


def test_cli_random_order_and_strict_refusal(capsys):
    code, out, _ = run_cli(
        capsys,
        "tidy up the table",
        "--plan-only",
        "--order",
        "random",
        "--seed",
        "3",
        "--format",
        "json",
    )
    assert code == 0
    order = [s["id"] for s in json.loads(out)["subtasks"]]
    assert order == [s.id for s in CLEAN.ordered("random", seed=3)]
    code, _, err = run_cli(capsys, "make the coffee", "--plan-only", "--order", "random")
    assert code == 2 and "strictly ordered" in err


def test_cli_unknown_command(capsys):
    code, _, err = run_cli(capsys, "fly to the moon", "--plan-only")
    assert code == 2 and "closest plans:" in err and err.count("\n") == 1


def test_cli_lists(capsys):
    code, out, _ = run_cli(capsys, "--list")
    assert code == 0 and "clean-the-table" in out and "(after drawer-open)" in out
    code, out, _ = run_cli(capsys, "--list-scenes", "--format", "json")
    scenes = json.loads(out)
    assert "table/push" not in scenes and "push" in scenes["table"]["subtasks"]
    code, out, _ = run_cli(capsys, "--list-scenes")
    assert "table/peg-unplug-side" in out


def test_cli_executes_make_the_coffee_with_experts(capsys, tmp_path):
    code, out, _ = run_cli(
        capsys, "make me a coffee", "--format", "json", "--out", str(tmp_path), "--seed", "1"
    )
    assert code == 0, out
    record = json.loads(out)
    assert record["success"] and record["plan"] == "make-the-coffee"
    assert [s["task"] for s in record["subtasks"]] == [
        "coffee/coffee-push",
        "coffee/coffee-button",
        "coffee/coffee-pull",
    ]
    for s in record["subtasks"]:
        assert {"success", "steps", "knowledge_component", "end_state", "return_steps"} <= set(s)
    saved = json.loads((tmp_path / "record.json").read_text())
    assert saved["subtasks"] == record["subtasks"]
    assert (tmp_path / "timeline.png").exists()


def test_cli_table_output(capsys, tmp_path):
    code, out, _ = run_cli(capsys, "make the coffee", "--out", str(tmp_path), "--no-timeline")
    assert code == 0
    assert "SUCCESS: 3/3 subtasks" in out and "coffee/coffee-button" in out
    assert not (tmp_path / "timeline.png").exists()


def test_cli_needs_a_command(capsys):
    code, _, err = run_cli(capsys)
    assert code == 2 and "clean the table" in err


def test_compose_is_a_legion_command(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "compose" in capsys.readouterr().out


def test_cli_module_and_package_load_light():
    """``legion --help`` stays fast: importing the command or the package loads no NumPy."""
    import subprocess
    import sys

    code = (
        "import sys, legion.compose.cli, legion.compose\n"
        "assert 'numpy' not in sys.modules and 'mujoco' not in sys.modules\n"
        "assert all(hasattr(legion.compose, n) for n in legion.compose.__all__)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
