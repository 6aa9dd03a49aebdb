"""The evaluation protocol: held-out layouts, seeded evaluation noise, provenance of a run,
and the tasks as Gymnasium environments."""

import json
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from legion.errors import LegionError
from legion.tasks import Evaluator, TaskEnv, expert_policy, heldout_layouts, layout_table
from legion.tasks.catalogue import builtin_catalogue
from legion.train.config import resolve_config
from legion.train.lifelong import make_evaluators
from runtools import TINY, kill_after_checkpoint, legion

TASKS = ["reach", "push", "drawer-close"]


@pytest.mark.slow  # about 20 s of subprocesses
def test_heldout_layouts_are_the_same_for_every_seed_and_process_and_not_the_training_ones():
    here = layout_table(TASKS, 5)
    code = (
        "import json; from legion.tasks import layout_table; "
        f"print(json.dumps({{k: v.tolist() for k, v in layout_table({TASKS!r}, 5).items()}}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    there = json.loads(out.stdout)
    for task in TASKS:
        np.testing.assert_array_equal(here[task], np.array(there[task]))
        # five layouts, all different (a goal or object moved)
        assert len({tuple(v) for v in here[task]}) == 5
        # the first n of a larger set: more layouts extend the same protocol
        np.testing.assert_array_equal(heldout_layouts(task, 8)[:5], here[task])
    # independent of the training seed: two runs' evaluators hold the same layouts ...
    a, ev_a, train_a = make_evaluators(
        resolve_config("smoke", ["seed=0", "eval_layouts=5"]), tuple(TASKS), builtin_catalogue()
    )
    b, ev_b, _ = make_evaluators(
        resolve_config("smoke", ["seed=7", "eval_layouts=5"]), tuple(TASKS), builtin_catalogue()
    )
    for task in TASKS:
        np.testing.assert_array_equal(a[task], b[task])
        np.testing.assert_array_equal(a[task], here[task])
    # ... and none is a fixed-layout run's training layout
    for seed in range(5):
        for task in TASKS:
            env = TaskEnv(task, layout_mode="fixed", seed=seed)
            env.reset()
            assert not any(np.allclose(env.layout, v) for v in here[task])
    # another eval_seed is another set
    assert not np.allclose(heldout_layouts("reach", 5, eval_seed=1), here["reach"])
    assert train_a is not None and ev_a.episodes == 5
    for ev in (ev_a, ev_b, train_a):
        ev.close()


def test_an_episode_plays_the_layout_it_is_given():
    env = TaskEnv("push", layout_mode="fixed", seed=3)
    env.reset()
    fixed = env.layout
    given = heldout_layouts("push", 1)[0]
    obs, info = env.reset(options={"layout": given})
    np.testing.assert_array_equal(info["layout"], given)
    np.testing.assert_allclose(obs[-3:-1], given[-3:-1], atol=1e-6)  # the goal's x, y
    env.reset()  # the fixed layout is untouched
    np.testing.assert_array_equal(env.layout, fixed)
    with pytest.raises(LegionError, match="a layout is a finite vector of 6 numbers"):
        env.reset(options={"layout": [0.0, 1.0]})


def test_an_expert_scores_its_own_rate_on_the_heldout_layouts():
    """Meta-World's expert given 60 steps instead of 150: some held-out layouts succeed and
    some do not; the evaluator's rate is what the expert scores on those layouts one by one."""
    layouts = layout_table(["push"], 10)
    ev = Evaluator(["push"], layouts=layouts, obs_layout="full39", max_episode_steps=60)
    expert = expert_policy("push")
    res = ev.run(lambda o, t: np.stack([expert.get_action(x) for x in o]))
    one_by_one = []
    env = TaskEnv("push", obs_layout="full39", max_episode_steps=60)
    for layout in layouts["push"]:
        obs, _ = env.reset(options={"layout": layout})
        done = success = False
        while not done:
            obs, _, _, done, info = env.step(expert.get_action(obs))
            success |= info["success"]
        one_by_one.append(success)
    assert res.successes[0].tolist() == one_by_one
    assert 0.0 < res.mean_success < 1.0, "a rate, not 0/1"
    ev.close()


def test_evaluation_noise_is_seeded_per_task_and_layout():
    """A sampling policy draws the same noise for the same task and layout whichever other
    tasks are evaluated beside it and whichever round it is."""
    first = []
    for tasks in (["reach", "push"], ["push"]):
        ev = Evaluator(tasks, layouts=layout_table(tasks, 2), max_episode_steps=3, noise_seed=4)
        draws = {}

        def policy(obs, task_index, noise, ev=ev, draws=draws):
            for k, (row, t) in enumerate(zip(noise, task_index)):
                draws.setdefault((ev.tasks[t], k % 2), []).append(row.copy())
            return np.zeros((len(obs), 4), np.float32)

        ev.run(policy, noise_dim=3)
        first.append(draws)
        again = {}
        ev.run(lambda o, t, n, ev=ev, again=again: policy(o, t, n, draws=again), noise_dim=3)
        for key in draws:
            np.testing.assert_array_equal(np.array(draws[key]), np.array(again[key]))
        ev.close()
    for k in range(2):
        np.testing.assert_array_equal(
            np.array(first[0][("push", k)]), np.array(first[1][("push", k)])
        )
    assert not np.allclose(first[0][("push", 0)][0], first[0][("push", 1)][0])


@pytest.mark.slow  # about 30 s
def test_a_run_records_its_protocol_layouts_and_stretches(tmp_path):
    """A run killed after its checkpoint at step 600 and resumed on two threads: the summary
    names the protocol and the commit, the layouts file holds the vectors, and the two
    stretches say where each began and on how many threads."""
    out = tmp_path / "run"
    args = ["train", "--preset", "smoke", "--out", str(out), *TINY, "agent=finetune"]
    kill_after_checkpoint(args, out, "step-000000000600")
    legion("train", "--resume", str(out), "threads=2")
    summary = json.loads((out / "summary.json").read_text())
    protocol = summary["protocol"]
    assert protocol["protocol"] == "heldout" and protocol["eval_layouts"] == 2
    assert protocol["train_layout_success"] is True and protocol["z_mode"] is None
    record = json.loads((out / "eval_layouts.json").read_text())
    assert record["protocol"] == protocol
    for task, vectors in layout_table(["reach", "drawer-close"], 2).items():
        np.testing.assert_array_equal(np.array(record["layouts"][task]), vectors)
    first, second = summary["provenance"]["stretches"]
    assert (first["first_step"], first["last_step"], first["threads"]) == (0, 600, 1)
    assert (second["first_step"], second["last_step"], second["threads"]) == (600, 1200, 2)
    for stretch in (first, second):
        assert stretch["cpu_model"] and stretch["start"] <= stretch["end"]
        assert stretch["cpus"] >= 1 and stretch["load_samples"] >= 1
        assert 0.0 <= stretch["load_mean"] <= stretch["load_max"]
    commit = summary["provenance"]["commit"]
    assert commit is None or len(commit) == 40
    assert summary["provenance"]["train_clock_version"] == 2
    # the training layout's own success sits beside every held-out evaluation
    assert all(
        set(e["train_layout_success"]) == {"reach", "drawer-close"} for e in summary["evals"]
    )


def test_a_stretch_keeps_the_mean_and_maximum_of_its_load_samples():
    """The machine's load, sampled at each evaluation: running mean and maximum, and a
    platform without a load average leaves the stretch as it was."""
    from legion.train.provenance import machine_load, sample_load, start_stretch

    stretch = start_stretch(0, threads=1, device="cpu")
    assert "load_samples" not in stretch
    for load in (1.0, 3.0, 2.0):
        stretch = sample_load(stretch, load)
    assert (stretch["load_samples"], stretch["load_mean"], stretch["load_max"]) == (3, 2.0, 3.0)
    assert sample_load(stretch, None) == stretch and sample_load(stretch, float("nan")) == stretch
    # the running mean is not rounded on the way, so many samples keep the exact mean
    loads = [0.1234 + 0.0007 * i for i in range(400)]
    for load in loads:
        stretch = sample_load(stretch, load)
    assert stretch["load_mean"] == pytest.approx((6.0 + sum(loads)) / 403, abs=1e-9)
    # equal samples: the mean is the sample, never above the maximum
    steady = start_stretch(0, threads=1, device="cpu")
    for _ in range(30):
        steady = sample_load(steady, 0.05)
    assert steady["load_mean"] <= steady["load_max"] == 0.05
    assert steady["load_mean"] == pytest.approx(0.05)
    load = machine_load()
    assert load is None or load >= 0.0


@pytest.mark.slow  # all 50 tasks, about 25 s a mode
@pytest.mark.parametrize("mode", ["fixed", "random"])
def test_gymnasium_checker_passes_on_every_task(mode):
    """Gymnasium's own checker on all 50 tasks; the only warnings allowed are about the
    unbounded observation space (Meta-World's quaternion and padding entries)."""
    for name in builtin_catalogue().names:
        env = TaskEnv(name, layout_mode=mode, obs_layout="full39")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)
        others = [str(w.message) for w in caught if "infinity" not in str(w.message)]
        assert not others, (name, others)
        env.close()


@pytest.mark.parametrize("mode", ["fixed", "random"])
def test_registered_ids_make_the_same_environment(mode):
    made = gymnasium.make("legion/reach", layout_mode=mode, seed=3)
    ours = TaskEnv("reach", layout_mode=mode, seed=3)
    for _ in range(2):  # two episodes: the layout sequence agrees too
        a, _ = made.reset()
        b, _ = ours.reset()
        np.testing.assert_array_equal(a, b)
        rng = np.random.default_rng(0)
        for _ in range(20):
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            a, ra, *_ = made.step(action)
            b, rb, *_ = ours.step(action)
            np.testing.assert_array_equal(a, b)
            assert ra == rb
    assert gymnasium.make("legion.tasks:legion/window-close").unwrapped.task == "window-close"


def test_a_run_is_dirty_only_when_the_code_it_executes_differs_from_its_commit(tmp_path):
    from legion.train.provenance import git_state

    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    (tmp_path / "src" / "legion").mkdir(parents=True)
    (tmp_path / "src" / "legion" / "a.py").write_text("x = 1\n")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "results.md").write_text("results\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")

    def dirty():
        git_state.cache_clear()
        return git_state(tmp_path)["dirty"]

    (tmp_path / "docs" / "results.md").write_text("a report written by a sweep\n")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "new.json").write_text("{}")
    assert dirty() is False  # reports and results are not code
    (tmp_path / "src" / "legion" / "b.py").write_text("y = 2\n")
    assert dirty() is True  # a new source file is
    (tmp_path / "src" / "legion" / "b.py").unlink()
    (tmp_path / "src" / "legion" / "a.py").write_text("x = 2\n")
    assert dirty() is True
    git_state.cache_clear()
