"""The environment wrapper on real MuJoCo: experts, slicing, episodes, seeding."""

import json
import subprocess
import sys

import numpy as np
import pytest

from legion.errors import LegionError
from legion.tasks import (
    PAPER12_INDEX,
    TaskEnv,
    expand_paper12,
    expert_policy,
    paper_tasks,
)

#: Meta-World's own expert misses about one layout in ten on this task within 150 steps.
MIN_EXPERT_WINS = {"peg-unplug-side": 8}
#: Experts that read more than the paper's 12-d state (pick-place reads the gripper opening).
NEEDS_FULL_OBS = {"pick-place"}


def run_expert(env, policy, episodes, to_full=lambda obs, env: obs):
    wins, lengths = [], []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, n, info = False, 0, {}
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.get_action(to_full(obs, env)))
            assert not terminated, "episodes must end by truncation only"
            n += 1
            done = truncated or info["success"]
        wins.append(info["episode_success"])
        lengths.append(n)
    return wins, lengths


@pytest.mark.parametrize("task", paper_tasks())
def test_scripted_expert_solves_task_through_wrapper(task):
    env = TaskEnv(task, obs_layout="full39", layout_mode="random", seed=0)
    wins, lengths = run_expert(env, expert_policy(task), episodes=10)
    assert sum(wins) >= MIN_EXPERT_WINS.get(task, 9), (task, wins)
    assert max(lengths) <= 150


@pytest.mark.parametrize("task", sorted(set(paper_tasks()) - NEEDS_FULL_OBS))
def test_expert_solves_task_from_paper12_state_alone(task):
    """The 12-d state carries everything these experts need: driving them from
    ``expand_paper12(obs)`` proves the slice picks the right fields."""
    env = TaskEnv(task, obs_layout="paper12", layout_mode="random", seed=1)
    wins, _ = run_expert(env, expert_policy(task), 10, to_full=lambda o, e: expand_paper12(o))
    assert sum(wins) >= MIN_EXPERT_WINS.get(task, 9), (task, wins)


def test_paper12_is_the_documented_slice_of_full39_on_real_steps():
    a = TaskEnv("pick-place", obs_layout="paper12", seed=3)
    b = TaskEnv("pick-place", obs_layout="full39", seed=3)
    oa, _ = a.reset()
    ob, _ = b.reset()
    rng = np.random.default_rng(0)
    policy = expert_policy("pick-place")
    for _ in range(60):
        np.testing.assert_array_equal(oa, ob[PAPER12_INDEX])
        assert oa.shape == (12,) and ob.shape == (39,) and oa.dtype == np.float32
        act = policy.get_action(b.full_obs) + 0.1 * rng.standard_normal(4)
        oa, *_ = a.step(act)
        ob, *_ = b.step(act)
    # hand, object, second object (padding), goal
    np.testing.assert_array_equal(oa[0:3], ob[0:3])
    np.testing.assert_array_equal(oa[3:6], ob[4:7])
    np.testing.assert_array_equal(oa[6:9], ob[11:14])
    np.testing.assert_array_equal(oa[9:12], ob[36:39])
    assert np.any(oa[9:12] != 0), "the goal must be observable"


def test_episode_is_150_steps_and_truncates():
    env = TaskEnv("reach", seed=0)
    env.reset()
    zero = np.zeros(4, dtype=np.float32)
    for t in range(1, 151):
        _, _, terminated, truncated, info = env.step(zero)
        assert not terminated
        assert truncated == (t == 150)
        assert isinstance(info["success"], bool)
    env.reset()  # a new episode starts cleanly after truncation
    _, _, _, truncated, _ = env.step(zero)
    assert not truncated


def test_episode_success_is_success_at_any_step():
    env = TaskEnv("button-press-topdown", obs_layout="full39", seed=0)
    policy = expert_policy("button-press-topdown")
    obs, _ = env.reset()
    seen = False
    for _ in range(150):
        obs, _, _, trunc, info = env.step(policy.get_action(obs))
        seen |= info["success"]
        assert info["episode_success"] == seen
        if seen:
            break
    assert seen
    # after success, move away: the step flag may drop, the episode flag stays
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([0, 0, 1, 0], dtype=np.float32))
    assert info["episode_success"]


def rollout(env, actions):
    obs, info = env.reset()
    traj = [obs]
    for a in actions:
        obs, r, *_ = env.step(a)
        traj.append(obs)
    return info["layout"], np.array(traj)


def test_same_seed_same_layouts_and_trajectories():
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 4)).astype(np.float32)
    a, b = TaskEnv("push", seed=11), TaskEnv("push", seed=11)
    for _ in range(3):
        la, ta = rollout(a, actions)
        lb, tb = rollout(b, actions)
        np.testing.assert_array_equal(la, lb)
        np.testing.assert_array_equal(ta, tb)


def test_different_seeds_and_tasks_differ():
    la = TaskEnv("push", seed=1).reset()[1]["layout"]
    lb = TaskEnv("push", seed=2).reset()[1]["layout"]
    lc = TaskEnv("pick-place", seed=1).reset()[1]["layout"]
    assert not np.allclose(la, lb)
    assert not np.allclose(la, lc)


def test_fixed_mode_keeps_one_layout_random_mode_changes_it():
    fixed = TaskEnv("push", layout_mode="fixed", seed=5)
    layouts = [fixed.reset()[1]["layout"] for _ in range(4)]
    assert all(np.array_equal(layouts[0], x) for x in layouts)
    rand = TaskEnv("push", layout_mode="random", seed=5)
    layouts = [rand.reset()[1]["layout"] for _ in range(4)]
    assert len({tuple(x) for x in layouts}) == 4
    # the first random layout equals the fixed one: both come from the same seed
    np.testing.assert_array_equal(layouts[0], fixed.layout)


def test_reset_with_seed_restarts_the_layout_sequence():
    env = TaskEnv("reach", seed=0)
    first = [env.reset(seed=42)[1]["layout"], env.reset()[1]["layout"]]
    again = [env.reset(seed=42)[1]["layout"], env.reset()[1]["layout"]]
    np.testing.assert_array_equal(np.array(first), np.array(again))
    assert not np.array_equal(first[0], first[1])


def test_layouts_are_identical_across_processes():
    code = (
        "import json; from legion.tasks import TaskEnv;"
        "e = TaskEnv('window-open', seed=9);"
        "print(json.dumps([e.reset()[1]['layout'].tolist() for _ in range(3)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    theirs = np.array(json.loads(out.stdout.strip().splitlines()[-1]))
    env = TaskEnv("window-open", seed=9)
    ours = np.array([env.reset()[1]["layout"] for _ in range(3)])
    np.testing.assert_array_equal(ours, theirs)


def test_global_numpy_rng_does_not_affect_layouts():
    np.random.seed(0)  # noqa: NPY002 - the legacy global RNG is what Meta-World uses
    a = TaskEnv("push", seed=3).reset()[1]["layout"]
    np.random.seed(12345)  # noqa: NPY002
    b = TaskEnv("push", seed=3).reset()[1]["layout"]
    np.testing.assert_array_equal(a, b)


def test_unknown_observation_layout_lists_valid_ones():
    with pytest.raises(LegionError, match=r"unknown observation layout 'paper13'.*paper12, full39"):
        TaskEnv("reach", obs_layout="paper13")


def test_unknown_layout_mode():
    with pytest.raises(LegionError, match=r"unknown layout mode 'sometimes'.*fixed, random"):
        TaskEnv("reach", layout_mode="sometimes")


def test_non_finite_observation_is_reported(monkeypatch):
    env = TaskEnv("reach", seed=0)
    env.reset()
    monkeypatch.setattr(env.mw, "_get_obs", lambda: np.full(39, np.nan))
    real_step = env.mw.step

    def nan_step(action):
        obs, *rest = real_step(action)
        return (np.full(39, np.nan), *rest)

    monkeypatch.setattr(env.mw, "step", nan_step)
    with pytest.raises(
        LegionError, match=r"task 'reach': non-finite observation at episode step 1"
    ):
        env.step(np.zeros(4, dtype=np.float32))
