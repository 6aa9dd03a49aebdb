"""The executor: whole commands in one shared simulation, the policy interface, records,
end-state checks, timeline and video."""

import json

import numpy as np
import pytest

from legion.compose.executor import Executor, plug_unplugged
from legion.compose.plans import load_plans
from legion.compose.policies import BasePolicy, ExpertPolicy, Subtask, load_policy
from legion.errors import LegionError

CLEAN = load_plans().get("clean-the-table")
COFFEE = load_plans().get("make-the-coffee")


def steps_of(plan, order="given", seed=0):
    return [(s.task, plan.instruction(s)) for s in plan.ordered(order, seed=seed)]


@pytest.fixture(scope="module")
def table_executor():
    return Executor("table", [s.task for s in CLEAN.steps], ExpertPolicy(), seed=0)


@pytest.mark.parametrize("seed", [1, 2])
def test_experts_clean_the_table_in_a_random_order_in_one_scene(table_executor, seed):
    table_executor.seed = seed
    steps = steps_of(CLEAN, "random", seed)
    record = table_executor.run(steps, command="clean the table", plan=CLEAN.name)
    assert record.order == [t for t, _ in steps]
    assert [s.task for s in record.subtasks] == [f"table/{t}" for t, _ in steps]
    failed = [(s.task, s.steps) for s in record.subtasks if not s.success]
    assert not failed, failed
    assert all(s.returned_home for s in record.subtasks)
    assert all(s.steps <= 150 for s in record.subtasks)
    assert record.end_state_ok and record.success
    checks = {s.task.split("/")[1]: s.end_check for s in record.subtasks}
    assert checks["drawer-open"] == "superseded"  # the drawer is closed again later
    assert checks["button-press-topdown"] == "latched"  # a button springs back
    assert checks["peg-unplug-side"] == "unplugged"
    assert checks["window-close"] == "state"
    starts = [s.start_step for s in record.subtasks]
    assert starts == sorted(starts) and starts[0] == 0
    assert record.env_steps == sum(s.steps + s.return_steps for s in record.subtasks)


def test_the_scene_is_shared_work_persists_across_subtasks(table_executor):
    """The drawer the first subtask opened is the drawer the next one closes."""
    table_executor.seed = 4
    record = table_executor.run([("drawer-open", "open"), ("drawer-close", "close")])
    assert [s.success for s in record.subtasks] == [True, True]
    session = table_executor.session
    drawer = session.model.joint("goal_slidey")
    assert abs(session.data.qpos[drawer.qposadr[0]]) < 0.03  # closed at the end
    # the close started from the opened drawer, not from a fresh reset
    assert record.subtasks[1].steps > 20


def test_same_seed_same_command_same_record(table_executor):
    runs = []
    for _ in range(2):
        table_executor.seed = 3
        rec = table_executor.run([("push", "p"), ("button-press-topdown", "b")])
        runs.append([(s.success, s.steps, s.return_steps) for s in rec.subtasks] + [rec.layout])
    assert runs[0] == runs[1]


def test_make_the_coffee_in_its_strict_order():
    executor = Executor("coffee", [s.task for s in COFFEE.steps], ExpertPolicy(), seed=0)
    record = executor.run(steps_of(COFFEE), plan=COFFEE.name)
    assert [s.task for s in record.subtasks] == [
        "coffee/coffee-push",
        "coffee/coffee-button",
        "coffee/coffee-pull",
    ]
    assert record.success, [(s.task, s.success, s.end_state) for s in record.subtasks]
    # the button was pressed by the policy, not knocked by the return from the push
    assert record.subtasks[1].steps > 5


class CountingPolicy(BasePolicy):
    """The expert behind the interface a trained agent implements, with a fake knowledge
    component per task and a log of the calls."""

    name = "counting"
    obs_layout = "full39"
    uses_language = True

    def __init__(self):
        self.expert = ExpertPolicy()
        self.begun = []
        self.batch_shapes = set()

    def begin(self, subtask, obs):
        assert obs.shape == (1, 39) and obs.dtype == np.float32
        assert subtask.embedding is not None and subtask.embedding.shape == (384,)
        self.begun.append(subtask.task)

    def act(self, obs, subtask):
        self.batch_shapes.add(obs.shape)
        return self.expert.act(obs, subtask)

    def knowledge_component(self, subtask):
        return len(subtask.task)


def test_policy_interface_begin_act_and_knowledge_component():
    from legion.language import embed
    from legion.tasks.catalogue import builtin_catalogue

    policy = CountingPolicy()
    executor = Executor("table", ["push", "faucet-open"], policy, seed=0)
    steps = [("push", "Push the puck."), ("faucet-open", "Turn the tap on.")]
    canonical = [builtin_catalogue().get(t).description for t, _ in steps]  # cached vectors
    record = executor.run(steps, embeddings=list(embed(canonical)))
    assert policy.begun == ["push", "faucet-open"]
    assert policy.batch_shapes == {(1, 39)}
    assert [s.knowledge_component for s in record.subtasks] == [4, 11]
    assert [s.instruction for s in record.subtasks] == ["Push the puck.", "Turn the tap on."]


class PaperPolicy(BasePolicy):
    """Reads the 12-d state and does nothing useful."""

    obs_layout = "paper12"
    uses_language = False

    def act(self, obs, subtask):
        assert obs.shape == (1, 12)
        return np.zeros((len(obs), 4), dtype=np.float32)


def test_failed_subtasks_are_recorded_and_the_command_fails():
    executor = Executor("table", ["push", "window-close"], PaperPolicy(), seed=0, max_steps=20)
    record = executor.run([("push", "p"), ("window-close", "w")])
    assert [s.steps for s in record.subtasks] == [20, 20]
    assert not any(s.success for s in record.subtasks)
    assert [s.end_state for s in record.subtasks] == [False, False]
    assert not record.success and record.subtask_success == 0.0
    json.dumps(record.to_dict())


def test_a_subtask_already_done_counts_at_its_first_step_in_the_summary():
    from legion.compose.measure import csv_rows, markdown_table, summarise

    steps = [("drawer-open", "o"), ("drawer-close", "c")]
    still = Executor("table", [t for t, _ in steps], PaperPolicy(), seed=0, max_steps=20)
    idle = still.run(steps)  # the drawer never opens, so it is closed when drawer-close starts
    assert [(s.success, s.success_step) for s in idle.subtasks] == [(False, None), (True, 1)]
    expert = Executor("table", [t for t, _ in steps], ExpertPolicy(), seed=0).run(steps)
    assert all(s.success and s.success_step > 1 for s in expert.subtasks)
    ids = [t for t, _ in steps]
    summary = summarise([idle, expert], [ids, ids], ids)
    assert [(t.successes, t.at_first_step) for t in summary.steps] == [(1, 0), (2, 1)]
    table = markdown_table([summary]).splitlines()
    assert table[4:6] == [
        "| table/drawer-open | 0.50 (1/2) |",
        "| table/drawer-close | 1.00 (2/2, 1 at step 1) |",
    ]
    rows = csv_rows([summary])
    assert rows[0][-2:] == ["at_first_step", "by_expert"]
    assert [r[-2] for r in rows[1:]] == [0, 1, 1, ""]
    assert [r[-1] for r in rows[1:]] == [0, 0, "", ""]  # no subtask was left to the experts


def test_plug_check_and_latched_button():
    executor = Executor("table", ["peg-unplug-side", "button-press-topdown"], ExpertPolicy())
    session = executor.session
    session.reset(0)
    assert not plug_unplugged(session.model, session.data)
    record = executor.run([("peg-unplug-side", "u"), ("button-press-topdown", "b")])
    assert plug_unplugged(session.model, session.data)
    assert [s.end_check for s in record.subtasks] == ["unplugged", "latched"]
    assert [s.end_state for s in record.subtasks] == [True, True]


def test_load_policy():
    assert isinstance(load_policy("expert"), ExpertPolicy)
    policy = load_policy("test_compose_executor:make_policy", mode="recall")
    assert policy.mode == "recall"
    with pytest.raises(LegionError, match="unknown policy mode"):
        load_policy("expert", mode="guess")
    with pytest.raises(LegionError, match="cannot import policy"):
        load_policy("no.such.module:factory")
    with pytest.raises(LegionError, match="unknown policy"):
        load_policy("nonsense")


def make_policy(mode):
    policy = PaperPolicy()
    policy.mode = mode
    return policy


def test_run_folder_policy_goes_through_the_deployment_loader(tmp_path):
    with pytest.raises(LegionError, match="run folder"):
        load_policy(str(tmp_path))


def test_a_smoke_trained_agent_runs_a_whole_command_and_writes_its_record(
    smoke_agent_run, tmp_path, capsys
):
    """`legion compose "clean the table" --policy RUN_DIR`: the frozen smoke-trained agent
    acts on every subtask in one shared scene and the knowledge component it used is
    recorded per subtask (success is not expected from a smoke-trained agent)."""
    from legion.cli import main
    from legion.deploy.agents import load_frozen_agent

    out = tmp_path / "compose"
    args = ["compose", "clean the table", "--policy", str(smoke_agent_run), "--mode", "recall"]
    args += ["--max-steps", "20", "--format", "json", "--no-timeline", "--out", str(out)]
    code = main(args)
    assert code in (0, 1)
    record = json.loads((out / "record.json").read_text())
    assert json.loads(capsys.readouterr().out) == record
    assert record["plan"] == "clean-the-table" and record["scene"] == "table"
    assert record["policy"] == f"{smoke_agent_run} (legion at step 800, z recall)"
    subtasks = record["subtasks"]
    assert [s["task"] for s in subtasks] == [f"table/{s.task}" for s in CLEAN.steps]
    assert [s["instruction"] for s in subtasks] == [CLEAN.instruction(s) for s in CLEAN.steps]
    assert all(1 <= s["steps"] <= 20 and s["note"] == "" for s in subtasks)
    ids = {int(i) for i in load_frozen_agent(smoke_agent_run).component_ids()}
    assert all(s["knowledge_component"] in ids for s in subtasks)
    assert record["env_steps"] == sum(s["steps"] + s["return_steps"] for s in subtasks)
    assert record["success"] == (code == 0)


def test_unknown_subtask_for_the_scene():
    with pytest.raises(LegionError, match="has no subtask 'coffee-push'"):
        Executor("table", ["coffee-push"], ExpertPolicy())


def test_timeline_plot(tmp_path, table_executor):
    from legion.compose.render import plot_timeline

    table_executor.seed = 0
    record = table_executor.run([("push", "p")], command="push it")
    path = plot_timeline(record, tmp_path / "timeline.png")
    assert path.stat().st_size > 5000
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_video_of_a_short_command(tmp_path):
    from legion.compose.render import RenderUnavailable, VideoRecorder

    recorder = VideoRecorder(tmp_path / "v.gif", width=96, height=72, every=10)
    executor = Executor(
        "table", ["reach"], ExpertPolicy(), seed=0, max_steps=30, max_return_steps=20
    )
    executor.recorder = recorder
    try:
        recorder.open(executor.session.model)
    except RenderUnavailable as err:
        pytest.skip(f"no offscreen rendering here: {err}")
    executor.run([("reach", "r")])
    path = recorder.close()
    import imageio.v2 as imageio

    frames = imageio.mimread(path)
    assert len(frames) >= 3 and frames[0].shape[:2] == (72, 96)
    assert np.std(frames[0]) > 5, "a picture, not a blank frame"


def test_subtask_dataclass_is_what_policies_see():
    s = Subtask(index=0, name="table/push", task="push", env_id="push-v3", instruction="x")
    assert s.embedding is None


def test_with_experts_hands_the_policy_only_its_own_subtasks_in_its_own_layout():
    """WithExperts: the wrapped policy is begun and asked only on its subtasks, with its
    12-d observation, whatever the experts did in between; after an abort the subtasks not
    run still say who would have done them."""
    from legion.compose.policies import WithExperts

    class Logger(BasePolicy):
        obs_layout = "paper12"
        uses_language = False

        def __init__(self) -> None:
            self.calls: list[tuple[str, str, tuple[int, ...]]] = []

        def begin(self, subtask, obs):
            self.calls.append(("begin", subtask.task, obs.shape))

        def act(self, obs, subtask):
            self.calls.append(("act", subtask.task, obs.shape))
            if subtask.task == "window-close":
                raise LegionError("the policy gave up")
            return np.zeros((obs.shape[0], 4), np.float32)

        def knowledge_component(self, subtask):
            return 7

    tasks = ["push", "drawer-close", "faucet-open", "window-close", "button-press-topdown"]
    inner = Logger()
    policy = WithExperts(inner, ["table/push", "faucet-open", "button-press-topdown"])
    assert policy.obs_layout == "full39" and not policy.uses_language
    record = Executor("table", tasks, policy, max_steps=3).run([(t, t) for t in tasks])
    assert {(kind, task) for kind, task, _ in inner.calls} == {
        ("begin", "drawer-close"),
        ("act", "drawer-close"),
        ("begin", "window-close"),
        ("act", "window-close"),
    }
    assert {shape for *_, shape in inner.calls} == {(1, 12)}
    assert [s.by_expert for s in record.subtasks] == [True, False, True, False, True]
    assert [s.knowledge_component for s in record.subtasks[:3]] == [None, 7, None]
    assert record.subtasks[3].note == "the policy gave up"
    assert record.subtasks[4].note.startswith("not run") and record.subtasks[4].by_expert
    # the experts' first subtask is the experts' own: the same steps as the experts alone
    alone = Executor("table", tasks, ExpertPolicy(), max_steps=3).run([(t, t) for t in tasks])
    assert record.subtasks[0].steps == alone.subtasks[0].steps


def test_experts_for_names_subtasks_of_the_plan_and_a_trained_policy(capsys):
    from legion.cli import main

    base = ["compose", "clean the table", "--plan-only"]
    assert main([*base[:2], "--experts-for", "push"]) == 2
    assert "with --policy expert they already do every subtask" in capsys.readouterr().err
    assert main([*base[:2], "--policy", "x:y", "--experts-for", "coffee-push"]) == 2
    err = capsys.readouterr().err
    assert "coffee-push not a subtask of plan clean-the-table" in err and "drawer-open" in err
