"""Training on a stream of scene subtasks, then measuring a command over random orders."""

import csv
import json

import numpy as np
import pytest
import torch

from legion.cli import main
from legion.compose.plans import load_plans
from legion.errors import LegionError

CLEAN = load_plans().get("clean-the-table")
STREAM = ["table/drawer-close", "table/push"]
#: The table-stream preset shrunk to the smoke preset's sizes: two subtasks x 300 steps,
#: a knowledge-space fit and a checkpoint in each (about 10 s on one thread).
TINY = [
    f"stream={','.join(STREAM)}",
    "steps_per_task=300",
    "warmup_steps=100",
    "eval_every=300",
    "eval_layouts=1",
    "checkpoint_every=300",
    "log_every=100",
    "sac.hidden=64",
    "sac.batch_size=64",
    "legion.encoder_hidden=64",
    "legion.decoder_hidden=64",
    "legion.first_fit_step=150",
    "legion.refit_every=150",
    "legion.refit_samples=300",
    "legion.compare_z_modes=false",
    "threads=1",
    "progress=false",
    "tensorboard=false",
]


@pytest.fixture(scope="module")
def table_run(tmp_path_factory):
    """`legion train --preset table-stream` on two table subtasks, tiny, in this process."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("table-stream") / "run"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["train", "--preset", "table-stream", "--out", str(out), *TINY])
    assert code == 0
    return out, printed.getvalue()


def test_a_scene_subtask_stream_trains_into_an_ordinary_run_folder(table_run):
    run, printed = table_run
    for name in ("config.json", "success_matrix.csv", "eval.csv", "metrics.json", "report.md"):
        assert (run / name).is_file(), name
    config = json.loads((run / "config.json").read_text())
    assert config["tasks"] == STREAM
    with open(run / "success_matrix.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["task", *STREAM]
    assert [r[0] for r in rows[1:]] == STREAM
    assert all(0.0 <= float(v) <= 1.0 for r in rows[1:] for v in r[1:])
    assert (run / "checkpoints" / "LATEST").read_text().strip() == "step-000000000600"
    expected = f"next: legion compose 'clean the table' --policy {run} --order random --orders 10"
    assert expected in printed


def test_the_frozen_agent_of_a_scene_stream_acts_on_its_subtasks(table_run):
    from legion.deploy.agents import load_frozen_agent
    from legion.tasks import TaskEnv

    run, _ = table_run
    agent = load_frozen_agent(run, z_mode="mean")
    assert agent.run.tasks == tuple(STREAM)
    side = agent.method.model.side  # the task vectors it trained with, from its checkpoint
    steps = {s.task: s for s in CLEAN.steps}
    for i, task in enumerate(STREAM):
        instruction = CLEAN.instruction(steps[task.split("/")[1]])  # what compose tells it
        assert torch.allclose(agent.condition(instruction).side[0], side[i], atol=1e-5)
    obs, _ = TaskEnv(STREAM[1], obs_layout=agent.obs_layout, seed=0).reset()
    action = agent.act(obs, CLEAN.instruction(steps["push"]))
    assert action.shape == (4,) and np.all(np.abs(action) <= 1.0)


def test_clean_the_table_over_random_orders_is_summarised_beside_the_experts(
    table_run, tmp_path, capsys
):
    run, _ = table_run
    out = tmp_path / "measure"
    args = ["compose", "clean the table", "--policy", str(run), "--order", "random"]
    args += ["--orders", "2", "--with-expert", "--max-steps", "20", "--no-timeline"]
    code = main([*args, "--out", str(out), "--format", "json"])
    captured = capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads(captured.out) == summary
    agent, expert = summary["policies"]
    assert agent["policy"].startswith(f"{run} (legion at step 600")
    assert expert["policy"] == "expert"
    ids = [s.id for s in CLEAN.steps]
    orders = [[s.id for s in CLEAN.ordered("random", seed=seed)] for seed in (0, 1)]
    for policy, folder in ((agent, "orders"), (expert, "expert-orders")):
        assert policy["seeds"] == [0, 1] and policy["orders"] == orders
        records = [
            json.loads((out / folder / f"{i:02d}" / "record.json").read_text()) for i in (1, 2)
        ]
        assert [r["seed"] for r in records] == [0, 1]
        assert [[s["task"] for s in r["subtasks"]] for r in records] == [
            [f"table/{CLEAN.steps[ids.index(i)].task}" for i in order] for order in orders
        ]
        by_task = {s["task"]: s for s in policy["steps"]}
        for task, tally in by_task.items():
            runs = [s for r in records for s in r["subtasks"] if s["task"] == task]
            assert tally["runs"] == 2 and tally["successes"] == sum(s["success"] for s in runs)
        assert [s["id"] for s in policy["steps"]] == ids
        assert policy["command_successes"] == sum(r["success"] for r in records)
        assert policy["commands"] == 2
    assert code == (0 if agent["command_successes"] == 2 else 1)
    table = (out / "summary.md").read_text().splitlines()
    assert table[2] == f"| subtask | {agent['policy']} | expert (upper bound) |"
    assert [line.split(" | ")[0] for line in table[4:]] == [
        f"| table/{s.task}" for s in CLEAN.steps
    ] + ["| subtasks (mean)", "| whole command"]
    whole = (
        f"| whole command | {agent['command_successes'] / 2:.2f} ({agent['command_successes']}/2)"
    )
    assert table[-1].startswith(whole)
    with open(out / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * (len(ids) + 2)


def test_the_experts_do_the_subtasks_the_agent_did_not_learn(table_run, tmp_path, capsys):
    """--experts-for: the trained agent acts on its own subtasks (drawer-close, push), the
    scripted experts on the others; the records and the summary say which did what."""
    run, _ = table_run
    own = {t.split("/")[1] for t in STREAM}
    others = [s.task for s in CLEAN.steps if s.task not in own]
    out = tmp_path / "mixed"
    args = ["compose", "clean the table", "--policy", str(run), "--order", "random"]
    args += ["--orders", "2", "--with-expert", "--max-steps", "20", "--no-timeline"]
    main([*args, "--experts-for", ",".join(others), "--out", str(out), "--format", "json"])
    capsys.readouterr()
    agent, expert = json.loads((out / "summary.json").read_text())["policies"]
    assert agent["policy"].endswith(f"+ experts on {', '.join(sorted(others))}")
    ids = {s.task: s.id for s in CLEAN.steps}
    assert sorted(agent["experts_for"]) == sorted(ids[t] for t in others)
    assert (
        expert["experts_for"] == [] and expert["own_subtask_success"] == expert["subtask_success"]
    )
    mine = [s for s in agent["steps"] if s["id"] not in agent["experts_for"]]
    assert agent["own_subtask_success"] == pytest.approx(
        sum(s["successes"] for s in mine) / sum(s["runs"] for s in mine)
    )
    for i in (1, 2):
        mixed = json.loads((out / "orders" / f"{i:02d}" / "record.json").read_text())
        alone = json.loads((out / "expert-orders" / f"{i:02d}" / "record.json").read_text())
        assert [s["by_expert"] for s in mixed["subtasks"]] == [
            s["task"].split("/")[1] not in own for s in mixed["subtasks"]
        ]
        assert not any(s["by_expert"] for s in alone["subtasks"])
        first, solo = mixed["subtasks"][0], alone["subtasks"][0]
        if first["by_expert"]:  # the same layout and start state: the expert's own outcome
            assert (first["success"], first["steps"]) == (solo["success"], solo["steps"])
        assert all(s["knowledge_component"] is None for s in mixed["subtasks"] if s["by_expert"])
    table = (out / "summary.md").read_text()
    assert "| subtasks by the policy (mean) |" in table
    assert table.count(", expert |") == len(others)
    with pytest.raises(LegionError, match="unknown subtask"):
        from legion.compose.policies import load_policy

        load_policy(str(run), mode="mean", experts_for=["psh"])


def test_orders_option_errors(capsys):
    assert main(["compose", "clean the table", "--orders", "0"]) == 2
    assert "--orders must be at least 1, got 0" in capsys.readouterr().err
    assert main(["compose", "clean the table", "--orders", "2", "--video"]) == 2
    assert "--video records one command" in capsys.readouterr().err


def test_an_unknown_subtask_is_an_error_listing_the_closest(tmp_path, capsys):
    from legion.tasks import parse_stream

    with pytest.raises(LegionError, match=r"unknown task 'table/drawer-clse'; closest: table/dr"):
        parse_stream("table/push,table/drawer-clse")
    with pytest.raises(LegionError, match=r"'kitchen/push'; closest: table/push"):
        parse_stream("kitchen/push")
    out = tmp_path / "run"
    code = main(["train", "--preset", "table-stream", "--out", str(out), "stream=table/psh"])
    assert code == 2 and "closest: table/push" in capsys.readouterr().err
    assert not out.exists()


def test_the_table_stream_preset_resolves_to_the_commands_subtasks():
    from legion.tasks import parse_stream
    from legion.train.config import PRESET_HELP, PRESETS, resolve_config

    cfg = resolve_config("table-stream")
    stream = parse_stream(cfg.stream, steps_per_task=cfg.steps_per_task)
    assert sorted(stream.tasks) == sorted(f"table/{s.task}" for s in CLEAN.steps)
    assert stream.tasks.index("table/drawer-open") < stream.tasks.index("table/drawer-close")
    assert cfg.agent == "legion" and cfg.layout_mode == "fixed"
    quick = resolve_config("quick")
    assert cfg.sac == quick.sac and cfg.legion == quick.legion
    assert cfg.replay.capacity >= stream.total_steps
    assert "table-stream" in PRESET_HELP and "table-stream" in PRESETS


def test_a_repetition_is_the_single_command_at_its_seed(tmp_path, capsys):
    """Repetition i of `--orders N --seed S` is exactly `legion compose ... --seed S+i-1`:
    the same order, layout, per-subtask outcome and step counts (scripted experts)."""
    base = ["compose", "clean the table", "--policy", "expert", "--order", "random"]
    base += ["--max-steps", "60", "--no-timeline", "--format", "json"]
    main([*base, "--orders", "2", "--seed", "3", "--out", str(tmp_path / "many")])
    main([*base, "--seed", "4", "--out", str(tmp_path / "one")])
    capsys.readouterr()
    many = json.loads((tmp_path / "many" / "orders" / "02" / "record.json").read_text())
    one = json.loads((tmp_path / "one" / "record.json").read_text())
    keep = ("seed", "order", "layout", "success")
    assert {k: many[k] for k in keep} == {k: one[k] for k in keep}
    assert [(s["task"], s["success"], s["steps"]) for s in many["subtasks"]] == [
        (s["task"], s["success"], s["steps"]) for s in one["subtasks"]
    ]


def test_a_fine_tuned_sac_of_the_same_stream_executes_the_command(tmp_path, capsys):
    """The measurement's baseline: fine-tuning trained on the scene stream, then composed
    (no language input, no knowledge space: the record says so)."""
    run = tmp_path / "finetune"
    tiny = [a for a in TINY if not a.startswith("legion.")]
    assert (
        main(["train", "--preset", "table-stream", "--agent", "finetune", "--out", str(run), *tiny])
        == 0
    )
    out = tmp_path / "compose"
    args = ["compose", "clean the table", "--policy", str(run), "--order", "random"]
    main([*args, "--max-steps", "20", "--no-timeline", "--out", str(out), "--format", "json"])
    capsys.readouterr()
    record = json.loads((out / "record.json").read_text())
    assert record["policy"].startswith(f"{run} (finetune at step 600")
    assert [s["task"] for s in record["subtasks"]] == [
        f"table/{s.task}" for s in CLEAN.ordered("random", seed=0)
    ]
    assert all(s["knowledge_component"] is None and s["steps"] <= 20 for s in record["subtasks"])
