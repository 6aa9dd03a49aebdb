"""Subtask envs inside a scene: made like ordinary tasks, solved by Meta-World's experts,
observed exactly as the single-task envs."""

import mujoco
import numpy as np
import pytest

from legion.compose.catalogue import catalogue_with_scenes, scene_catalogue
from legion.compose.scenes import get_scene
from legion.compose.subtasks import SUBTASKS, scene_subtasks, subtask_offset
from legion.errors import LegionError
from legion.tasks import TaskEnv, expert_policy, parse_stream

CATALOGUE = catalogue_with_scenes()
TABLE_TASKS = scene_subtasks("table")
COFFEE_TASKS = scene_subtasks("coffee")
#: Position fields of Meta-World's 39-d observation: hand, object, previous hand and
#: object, goal (the second object's slot is padding in every scene task).
POSITIONS = (slice(0, 3), slice(4, 7), slice(18, 21), slice(22, 25), slice(36, 39))


def test_scene_subtasks():
    assert set(TABLE_TASKS) == {
        "reach",
        "push",
        "pick-place",
        "drawer-open",
        "drawer-close",
        "window-open",
        "window-close",
        "button-press-topdown",
        "faucet-open",
        "faucet-close",
        "peg-unplug-side",
    }
    assert set(COFFEE_TASKS) == {"coffee-button", "coffee-push", "coffee-pull"}


def test_scene_tasks_are_catalogue_tasks_with_the_ordinary_descriptions():
    cat = scene_catalogue()
    spec = cat.get("table/drawer-close")
    assert spec.entry_point == "legion.compose.envs:table__drawer_close"
    assert spec.env_id == "drawer-close-v3"
    assert spec.descriptions == CATALOGUE.get("drawer-close").descriptions
    assert "reach" in CATALOGUE and "coffee/coffee-pull" in CATALOGUE
    stream = parse_stream("table/push,table/drawer-close", catalogue=CATALOGUE)
    assert stream.tasks == ("table/push", "table/drawer-close")
    with pytest.raises(LegionError, match="closest"):
        CATALOGUE.get("table/drawer-clse")


def test_task_env_builds_scene_tasks_and_seeds_their_layouts():
    def layouts(seed, mode="random", n=3):
        env = TaskEnv("table/push", catalogue=CATALOGUE, seed=seed, layout_mode=mode)
        return [env.reset()[1]["layout"] for _ in range(n)]

    a, b, c = layouts(0), layouts(0), layouts(1)
    np.testing.assert_array_equal(np.array(a), np.array(b))
    assert not np.allclose(a[0], c[0])
    assert not np.allclose(a[0], a[1]), "random mode: a new layout every episode"
    fixed = layouts(0, "fixed")
    np.testing.assert_array_equal(fixed[0], fixed[2])
    low, high = get_scene("table").layout_bounds()
    assert all(np.all((low <= x) & (x <= high)) for x in a)
    env = TaskEnv("table/push", catalogue=CATALOGUE, obs_layout="paper12", seed=0)
    obs, _ = env.reset()
    assert obs.shape == (12,) and obs.dtype == np.float32


@pytest.mark.parametrize(
    "name", [f"table/{t}" for t in TABLE_TASKS] + [f"coffee/{t}" for t in COFFEE_TASKS]
)
def test_expert_solves_scene_subtask_from_its_own_reset(name):
    """Meta-World's scripted expert, unmodified, on 10 seeded layouts of the scene."""
    env = TaskEnv(name, catalogue=CATALOGUE, obs_layout="full39", seed=0)
    policy = expert_policy(name.split("/")[1])
    wins = []
    for _ in range(10):
        obs, _ = env.reset()
        info, truncated = {}, False
        while not (truncated or info.get("success")):
            obs, _, _, truncated, info = env.step(policy.get_action(obs))
        wins.append(info["episode_success"])
    assert sum(wins) >= 8, (name, wins)


#: Where the hand starts, relative to the task's main object, in the observation test.
HAND_START = {
    "peg-unplug-side": np.array([0.15, 0.0, 0.25]),  # above the plug, off its wall
    "coffee-button": np.array([0.0, -0.35, 0.2]),  # in front of the machine
}


def _object_bodies(model, kinds):
    """Names of the bodies (with joints) of the scene objects ``kinds``, with the name each
    has in Meta-World's single-task model."""
    from legion.compose.scenes import OBJECT_KINDS

    out = {}
    for kind_name in kinds:
        kind = OBJECT_KINDS[kind_name]
        back = {v: k for k, v in kind.renames.items()}
        roots = {model.body(kind.scene_name(b)).id for b in kind.bodies}
        for b in range(model.nbody):
            top = b
            while model.body_parentid[top] != 0:
                top = model.body_parentid[top]
            if top in roots and model.body_jntnum[b] > 0:
                name = model.body(b).name
                out[name] = back.get(name, name)
    return out


def _copy_object_state(scene_env, single_env, offset):
    """Give the single-task env the scene env's object poses (translated by ``offset``)."""
    sm, sd = scene_env.model, scene_env.data
    tm, td = single_env.model, single_env.data
    mujoco.mj_forward(sm, sd)  # after mj_step, positions lag qpos by one integration step
    for scene_body, single_body in _object_bodies(sm, scene_env.subtask.kinds).items():
        bs, bt = sm.body(scene_body), tm.body(single_body)
        assert bs.jntnum[0] == bt.jntnum[0], scene_body
        for k in range(int(bs.jntnum[0])):
            js, jt = int(bs.jntadr[0]) + k, int(bt.jntadr[0]) + k
            qs, qt = sm.jnt_qposadr[js], tm.jnt_qposadr[jt]
            vs, vt = sm.jnt_dofadr[js], tm.jnt_dofadr[jt]
            if sm.jnt_type[js] == mujoco.mjtJoint.mjJNT_FREE:
                td.qpos[qt : qt + 3] = sd.qpos[qs : qs + 3] - offset
                td.qpos[qt + 3 : qt + 7] = sd.qpos[qs + 3 : qs + 7]
                td.qvel[vt : vt + 6] = sd.qvel[vs : vs + 6]
            else:
                td.qpos[qt] = sd.qpos[qs]
                td.qvel[vt] = sd.qvel[vs]
    mujoco.mj_forward(tm, td)


def _untranslate(obs, offset):
    out = np.asarray(obs, dtype=np.float64).copy()
    for s in POSITIONS:
        if np.any(out[s]):
            out[s] -= offset
    return out


@pytest.mark.parametrize(
    "scene, task", [("table", t) for t in TABLE_TASKS] + [("coffee", t) for t in COFFEE_TASKS]
)
def test_observation_equals_single_task_env_for_the_same_poses(scene, task):
    """Same object poses (the scene's translated by the documented offset) and the hand at
    the same place relative to them: Meta-World's single-task env observes the same.

    The hand's workspace box is in world coordinates in both envs, so it is opened wide here
    (otherwise it would cut off different motions)."""
    offset = subtask_offset(scene, task)
    sub = SUBTASKS[task]
    ours = TaskEnv(f"{scene}/{task}", catalogue=CATALOGUE, obs_layout="full39", seed=3)
    anchor = sub.anchor(ours.mw.scene.split_layout(ours.mw.scene.nominal_layout()))
    hand = HAND_START.get(task, np.array([0.0, -0.12, 0.2]))  # clear of every object
    ours.mw.hand_init_pos = anchor + hand
    theirs = TaskEnv(task, obs_layout="full39", seed=0)
    for env in (ours.mw, theirs.mw):
        env.mocap_low, env.mocap_high = np.array([-1.0, 0.0, -0.2]), np.array([1.0, 1.5, 1.0])
    ours.reset()
    own_layout = sub.layout(ours.mw.scene_parts)
    theirs.mw._last_rand_vec = own_layout - np.tile(offset, len(own_layout) // 3)
    theirs.mw._freeze_rand_vec = True
    theirs.mw.hand_init_pos = np.asarray(sub.reference) + hand
    theirs.mw.reset()
    for env in (ours.mw, theirs.mw):  # let both hands settle at their (far apart) poses
        env._reset_hand(steps=150)
    _copy_object_state(ours.mw, theirs.mw, offset)
    a = _untranslate(ours.mw._get_obs(), offset)
    b = theirs.mw._get_obs()
    np.testing.assert_allclose(a[4:18], b[4:18], atol=1e-6, err_msg="object")
    np.testing.assert_allclose(a[36:39], b[36:39], atol=1e-5, err_msg="goal")
    # the hand hangs on a soft weld that sags a little differently in other arm poses
    np.testing.assert_allclose(a[0:3], b[0:3], atol=5e-3, err_msg="hand")
    assert a[3] == pytest.approx(b[3], abs=1e-3), "gripper opening"
    policy = expert_policy(task)
    for _ in range(10):  # and they stay together under the same actions (the arms differ in
        action = policy.get_action(b)  # configuration, so only nearly)
        a = _untranslate(ours.step(action)[0], offset)
        b, _, _, _, info = theirs.step(action)
    np.testing.assert_allclose(a[4:7], b[4:7], atol=2e-2)
    np.testing.assert_allclose(a[36:39], b[36:39], atol=1e-5)


def test_offsets_are_translations_in_the_table_plane_except_window_open():
    for task in TABLE_TASKS:
        offset = subtask_offset("table", task)
        expected_dz = 0.04 if task == "window-open" else 0.0  # Meta-World sinks that window
        assert offset[2] == pytest.approx(expected_dz), task


@pytest.mark.parametrize("task", TABLE_TASKS + COFFEE_TASKS)
def test_activation_in_place_reproduces_the_reset(task):
    scene = "table" if task in TABLE_TASKS else "coffee"
    env = TaskEnv(f"{scene}/{task}", catalogue=CATALOGUE, obs_layout="full39", seed=5)
    env.reset()
    mw = env.mw
    target, start = np.array(mw._target_pos), np.array(mw.obj_init_pos)
    qpos = mw.data.qpos.copy()
    obs = mw.activate()
    assert obs.shape == (39,)
    np.testing.assert_allclose(mw._target_pos, target, atol=1e-9)
    np.testing.assert_allclose(mw.obj_init_pos, start, atol=2e-2)
    np.testing.assert_array_equal(mw.data.qpos, qpos)  # nothing moved


def test_unknown_scene_subtask_says_why():
    from legion.compose.subtasks import scene_task_class

    with pytest.raises(LegionError, match="no coffee-machine"):
        scene_task_class("table", "coffee-push")
    with pytest.raises(LegionError, match="not a scene subtask"):
        scene_task_class("table", "door-open")
