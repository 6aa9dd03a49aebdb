"""Subtask environments inside a scene: Meta-World's own task envs on the scene's model.

Every Meta-World task whose object stands in a scene gets an environment there, named
``SCENE/TASK`` (``table/drawer-close``). Its class is a thin subclass of the Meta-World
task class (:class:`SceneTaskMixin` first in the MRO), so success, reward and observation
are Meta-World's own code; the subclass only

* loads the scene's model instead of the single-task one;
* places every scene object at its layout position in its start state before the task's
  own reset (the *layout* is the scene's, see :mod:`legion.compose.scenes`), and hands the
  task its own part of the layout in place of Meta-World's random draw;
* starts the hand at the scene's home pose;
* widens ``goal_space``, so goals are not clipped in the observation;
* writes the object's joint by name where Meta-World hard-codes ``qpos`` indices (e.g.
  drawer-close's ``qpos[9]``, which in a scene is another object's joint), and uses the
  scene's names where an object's elements were renamed (the plug's wall ``box``).

Each subtask also knows how to *activate* itself on the current physics state without
moving anything (:meth:`SceneTaskMixin.activate`): the long-horizon executor runs several
subtasks one after another in one shared simulation.

Observations equal the single-task env's for the same poses translated by the subtask's
documented offset, :func:`subtask_offset`: the scene position of the task's main object
minus Meta-World's nominal position of it (the centre of the task's own layout range).
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

from legion.compose.scenes import Scene, get_scene
from legion.errors import LegionError, closest

#: Goals are observed unclipped anywhere in this box (the table and the air above it).
GOAL_LOW = np.array([-1.0, 0.0, -0.5])
GOAL_HIGH = np.array([1.0, 1.5, 1.0])

Parts = dict[str, np.ndarray]

_SHARED: contextvars.ContextVar[tuple[Any, Any] | None] = contextvars.ContextVar(
    "legion_shared_physics", default=None
)


@contextlib.contextmanager
def shared_physics(model, data) -> Iterator[None]:
    """Scene task envs created inside this block simulate ``(model, data)`` instead of a
    fresh copy of the scene, so several subtasks can act on one physical state."""
    token = _SHARED.set((model, data))
    try:
        yield
    finally:
        _SHARED.reset(token)


@dataclass(frozen=True)
class SubtaskDef:
    """How one Meta-World task lives in a scene.

    ``layout`` maps the scene's layout parts to the task's own layout vector (what
    Meta-World would draw from its ``_random_reset_space``); ``anchor`` gives the position
    of its main object in the scene; ``reference`` is Meta-World's nominal value of the
    same point; ``joint`` is the joint that ``_set_obj_xyz`` writes (``None``: the task
    does not write joints by index); ``activate`` sets the task's goal and bookkeeping from
    the current state; ``reset`` replaces Meta-World's ``reset_model`` where that one uses
    names the scene had to rename; ``start`` names the state its objects start its own
    episodes in (Meta-World's reset leaves some joints where the model puts them: a
    drawer-open episode starts with the drawer closed whatever the scene's start state);
    ``put_down`` and ``retreat`` shape the executor's return-home after the subtask: the
    hand first lowers what it holds to the height ``put_down`` (when given), opens, then
    makes the move ``retreat`` (m; lift first, then sideways) before rising to a safe
    height — a plug jams between the open fingers and has to be stripped off on the table.
    """

    task: str
    env_id: str
    kinds: tuple[str, ...]
    reference: tuple[float, float, float]
    anchor: Callable[[Parts], np.ndarray]
    layout: Callable[[Parts], np.ndarray]
    activate: Callable[[Any, Parts], None]
    joint: str | None = None
    goal: bool = False
    reset_quat: bool = False
    reset: Callable[[Any], np.ndarray] | None = None
    start: dict[str, str] | None = None
    put_down: float | None = None
    retreat: tuple[float, float, float] = (0.0, 0.0, 0.04)


# --------------------------------------------------------------------------- activation
#
# Each function sets what the task's own ``reset_model`` would set, from the current state.


def _set_goal_site(env, name: str = "goal") -> None:
    env.model.site(name).pos = env._target_pos


def _activate_reach(env, parts: Parts) -> None:
    env.obj_init_pos = env._get_pos_objects().copy()
    env._target_pos = parts["goal:reach"].copy()
    env.maxReachDist = np.linalg.norm(env.init_tcp - env._target_pos)
    _set_goal_site(env)


def _activate_push(env, parts: Parts) -> None:
    env.obj_init_pos = env._get_pos_objects().copy()
    goal = parts["goal:push"]
    env._target_pos = np.array([goal[0], goal[1], env.obj_init_pos[2]])
    env.obj_init_angle = env.init_config["obj_init_angle"]
    env.objHeight = env.data.geom("objGeom").xpos[2]
    env.heightTarget = env.objHeight + 0.04
    env.maxPushDist = np.linalg.norm(env.obj_init_pos[:2] - env._target_pos[:2])
    env.maxPlacingDist = (
        np.linalg.norm(
            np.array([env.obj_init_pos[0], env.obj_init_pos[1], env.heightTarget]) - env._target_pos
        )
        + env.heightTarget
    )
    _set_goal_site(env)


def _activate_pick_place(env, parts: Parts) -> None:
    env.obj_init_pos = env._get_pos_objects().copy()
    env._target_pos = parts["goal:pick-place"].copy()
    env.obj_init_angle = env.init_config["obj_init_angle"]
    env.init_left_pad = env.get_body_com("leftpad").copy()
    env.init_right_pad = env.get_body_com("rightpad").copy()
    env.objHeight = env.data.geom("objGeom").xpos[2]
    env.heightTarget = env.objHeight + 0.04
    env.maxPlacingDist = (
        np.linalg.norm(
            np.array([env.obj_init_pos[0], env.obj_init_pos[1], env.heightTarget]) - env._target_pos
        )
        + env.heightTarget
    )
    env.maxPushDist = np.linalg.norm(env.obj_init_pos[:2] - env._target_pos[:2])
    _set_goal_site(env)


def _activate_drawer(open_: bool) -> Callable[[Any, Parts], None]:
    def activate(env, parts: Parts) -> None:
        base = env.model.body("drawer").pos.copy()
        if open_:
            env.obj_init_pos = base
            env._target_pos = base + np.array([0.0, -0.16 - env.maxDist, 0.09])
        else:
            env._target_pos = base + np.array([0.0, -0.16, 0.09])
            env.obj_init_pos = env._get_pos_objects().copy()
        _set_goal_site(env)

    return activate


def _activate_window(open_: bool) -> Callable[[Any, Parts], None]:
    def activate(env, parts: Parts) -> None:
        env.obj_init_pos = env.model.body("window").pos.copy()
        env._target_pos = env.obj_init_pos + (np.array([0.2, 0.0, 0.0]) if open_ else 0.0)
        env.window_handle_pos_init = env._get_pos_objects().copy()
        _set_goal_site(env)

    return activate


def _activate_button_topdown(env, parts: Parts) -> None:
    env.obj_init_pos = env.model.body("box").pos.copy()
    env._target_pos = env._get_site_pos("hole")
    env._obj_to_target_init = abs(env._target_pos[2] - env._get_site_pos("buttonStart")[2])
    env.maxDist = env._obj_to_target_init


def _activate_faucet(open_: bool) -> Callable[[Any, Parts], None]:
    def activate(env, parts: Parts) -> None:
        env.obj_init_pos = env.model.body("faucetBase").pos.copy()
        sign = 1.0 if open_ else -1.0
        env._target_pos = env.obj_init_pos + np.array([sign * env._handle_length, 0.0, 0.125])
        _set_goal_site(env, "goal_open" if open_ else "goal_close")
        env.maxPullDist = np.linalg.norm(env._target_pos - env.obj_init_pos)
        env.reachCompleted = False

    return activate


def _plug_positions(env) -> tuple[np.ndarray, np.ndarray]:
    pos_box = env.model.body("plug_box").pos.copy()
    return pos_box, pos_box + np.array([0.044, 0.0, 0.131])


def _activate_peg_unplug(env, parts: Parts) -> None:
    _, pos_plug = _plug_positions(env)
    env.obj_init_pos = env._get_site_pos("pegEnd")
    env._target_pos = pos_plug + np.array([0.15, 0.0, 0.0])
    env.maxPlacingDist = np.linalg.norm(env._target_pos - env.obj_init_pos)
    _set_goal_site(env)


def _reset_peg_unplug(env) -> np.ndarray:
    """Meta-World's peg-unplug-side reset, with the plug wall under its scene name."""
    env._reset_hand()
    env.model.body("plug_box").pos = env._get_state_rand_vec()
    _, pos_plug = _plug_positions(env)
    env._set_obj_xyz(pos_plug)
    _activate_peg_unplug(env, {})
    return env._get_obs()


MUG_UNDER_SPOUT = np.array([0.0, -0.22, 0.0])


def _activate_coffee_button(env, parts: Parts) -> None:
    env.obj_init_pos = env.model.body("coffee_machine").pos.copy()
    pos_button = env.obj_init_pos + np.array([0.0, -0.22, 0.3])
    env._target_pos = pos_button + np.array([0.0, env.max_dist, 0.0])
    env.maxDist = np.abs(env._get_site_pos("buttonStart")[1] - env._target_pos[1])


def _activate_coffee_push(env, parts: Parts) -> None:
    env.obj_init_pos = env._get_pos_objects().copy()
    env._target_pos = env.model.body("coffee_machine").pos + MUG_UNDER_SPOUT
    _set_goal_site(env, "mug_goal")
    env.maxPushDist = np.linalg.norm(env.obj_init_pos[:2] - env._target_pos[:2])


def _activate_coffee_pull(env, parts: Parts) -> None:
    env.obj_init_pos = env._get_pos_objects().copy()
    env._target_pos = parts["goal:coffee-pull"].copy()
    _set_goal_site(env, "mug_goal")
    env.maxPullDist = np.linalg.norm(env.obj_init_pos[:2] - env._target_pos[:2])


def _cat(*keys: str) -> Callable[[Parts], np.ndarray]:
    return lambda parts: np.concatenate([parts[k] for k in keys])


def _spout(parts: Parts) -> np.ndarray:
    return parts["coffee-machine"] + MUG_UNDER_SPOUT


def _puck_task(task: str, env_id: str, activate) -> SubtaskDef:
    return SubtaskDef(
        task=task,
        env_id=env_id,
        kinds=("puck",),
        reference=(0.0, 0.65, 0.02),
        anchor=lambda p: p["puck"],
        layout=_cat("puck", f"goal:{task}"),
        activate=activate,
        joint="objjoint",
        goal=True,
    )


def _one(kind: str, task: str, env_id: str, reference, activate, **kw) -> SubtaskDef:
    return SubtaskDef(
        task=task,
        env_id=env_id,
        kinds=(kind,),
        reference=reference,
        anchor=lambda p: p[kind],
        layout=_cat(kind),
        activate=activate,
        **kw,
    )


SUBTASKS: dict[str, SubtaskDef] = {
    s.task: s
    for s in (
        _puck_task("reach", "reach-v3", _activate_reach),
        _puck_task("push", "push-v3", _activate_push),
        _puck_task("pick-place", "pick-place-v3", _activate_pick_place),
        _one(
            "drawer",
            "drawer-open",
            "drawer-open-v3",
            (0.0, 0.9, 0.0),
            _activate_drawer(True),
            joint="goal_slidey",
            start={"drawer": "closed"},
        ),
        _one(
            "drawer",
            "drawer-close",
            "drawer-close-v3",
            (0.0, 0.9, 0.0),
            _activate_drawer(False),
            joint="goal_slidey",
            start={"drawer": "open"},
        ),
        _one(
            "window",
            "window-open",
            "window-open-v3",
            (0.0, 0.8, 0.16),
            _activate_window(True),
            start={"window": "closed"},
        ),
        _one(
            "window",
            "window-close",
            "window-close-v3",
            (0.0, 0.825, 0.2),
            _activate_window(False),
            start={"window": "open"},
        ),
        _one(
            "buttonbox",
            "button-press-topdown",
            "button-press-topdown-v3",
            (0.0, 0.85, 0.115),
            _activate_button_topdown,
            joint="btnbox_joint",
            start={"buttonbox": "up"},
        ),
        _one(
            "faucet",
            "faucet-open",
            "faucet-open-v3",
            (0.0, 0.825, 0.0),
            _activate_faucet(True),
            start={"faucet": "closed"},
        ),
        _one(
            "faucet",
            "faucet-close",
            "faucet-close-v3",
            (0.0, 0.825, 0.0),
            _activate_faucet(False),
            start={"faucet": "closed"},
        ),
        _one(
            "plug",
            "peg-unplug-side",
            "peg-unplug-side-v3",
            (-0.2, 0.7, 0.0),
            _activate_peg_unplug,
            joint="plug1_joint",
            reset_quat=True,
            reset=_reset_peg_unplug,
            start={"plug": "plugged"},
            put_down=0.05,
            retreat=(-0.08, 0.0, 0.0),
        ),
        SubtaskDef(
            task="coffee-button",
            env_id="coffee-button-v3",
            kinds=("coffee-machine", "mug"),
            reference=(0.0, 0.85, 0.0),
            anchor=lambda p: p["coffee-machine"],
            layout=_cat("coffee-machine"),
            activate=_activate_coffee_button,
            joint="mug_joint",
            start={"coffee-machine": "ready"},
        ),
        SubtaskDef(
            task="coffee-push",
            env_id="coffee-push-v3",
            kinds=("coffee-machine", "mug"),
            reference=(0.0, 0.725, 0.0),
            anchor=_spout,
            layout=lambda p: np.concatenate([p["mug"], _spout(p)]),
            activate=_activate_coffee_push,
            joint="mug_joint",
            start={"coffee-machine": "ready"},
            retreat=(0.0, -0.12, 0.04),
        ),
        SubtaskDef(
            task="coffee-pull",
            env_id="coffee-pull-v3",
            kinds=("coffee-machine", "mug"),
            reference=(0.0, 0.725, 0.0),
            anchor=_spout,
            layout=lambda p: np.concatenate([_spout(p), p["goal:coffee-pull"]]),
            activate=_activate_coffee_pull,
            joint="mug_joint",
            goal=True,
            start={"coffee-machine": "ready"},
        ),
    )
}


# --------------------------------------------------------------------------- the env class


class SceneTaskMixin:
    """Puts a Meta-World task class into a scene (see the module docstring). Subclasses are
    made by :func:`scene_task_class`; ``scene`` and ``subtask`` are class attributes."""

    scene: Scene
    subtask: SubtaskDef

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        from gymnasium.spaces import Box

        super().__init__(*args, **kwargs)
        low, high = self.scene.layout_bounds()
        self._random_reset_space = Box(low, high, dtype=np.float64)
        self.goal_space = Box(GOAL_LOW, GOAL_HIGH, dtype=np.float64)
        self.hand_init_pos = np.array(self.scene.home, dtype=np.float64)
        self.init_config = {**self.init_config, "hand_init_pos": self.hand_init_pos.copy()}
        self.scene_layout = self.scene.nominal_layout()
        self.scene_offset = subtask_offset(self.scene, self.subtask.task)
        self._task_vec: np.ndarray | None = None

    @property
    def model_name(self) -> str:
        return str(self.scene.model_path())

    def _initialize_simulation(self):
        shared = _SHARED.get()
        if shared is not None:
            return shared
        return super()._initialize_simulation()

    @property
    def scene_parts(self) -> Parts:
        """The current layout, split by object (and ``goal:TASK``)."""
        return self.scene.split_layout(self.scene_layout)

    def _get_state_rand_vec(self) -> np.ndarray:
        if self._task_vec is not None:
            return self._task_vec.copy()
        return super()._get_state_rand_vec()

    def reset_model(self) -> np.ndarray:
        import mujoco

        self._task_vec = None
        layout = super()._get_state_rand_vec()  # the whole scene's layout (seeded or frozen)
        self.scene_layout = np.array(layout, dtype=np.float64)
        self.scene.place(self.model, self.data, self.scene_layout, self.subtask.start)
        mujoco.mj_forward(self.model, self.data)
        self._task_vec = np.asarray(self.subtask.layout(self.scene_parts), dtype=np.float64)
        try:
            if self.subtask.reset is not None:
                return self.subtask.reset(self)
            return super().reset_model()
        finally:
            self._task_vec = None

    def _set_obj_xyz(self, pos: np.ndarray) -> None:
        joint = self.subtask.joint
        if joint is None:
            return super()._set_obj_xyz(pos)
        qpos = self.data.qpos.flat.copy()
        qvel = self.data.qvel.flat.copy()
        j = self.model.joint(joint)
        a, v = int(j.qposadr[0]), int(j.dofadr[0])
        if int(j.type[0]) == 0:  # free joint: position (and, for some tasks, orientation)
            qpos[a : a + 3] = np.asarray(pos)[:3]
            if self.subtask.reset_quat:
                qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
            qvel[v : v + 6] = 0.0
        else:
            qpos[a] = float(np.asarray(pos).ravel()[0])
            qvel[v] = 0.0
        self.set_state(qpos, qvel)

    def activate(self) -> np.ndarray:
        """Start this subtask on the current physics state (nothing moves): set its goal and
        bookkeeping from the state, as its reset would, and return the 39-d observation."""
        self.init_tcp = self.tcp_center
        self.subtask.activate(self, self.scene_parts)
        self.curr_path_length = 0
        self._prev_obs = self._get_curr_obs_combined_no_goal()
        return self._get_obs()


def subtask_offset(scene: Scene | str, task: str) -> np.ndarray:
    """Where the scene puts the task's main object relative to Meta-World's single-task
    env: scene-layout positions minus this offset are single-task positions."""
    scene = get_scene(scene)
    sub = get_subtask(task)
    nominal = scene.split_layout(scene.nominal_layout())
    return np.asarray(sub.anchor(nominal), dtype=np.float64) - np.asarray(sub.reference)


def get_subtask(task: str) -> SubtaskDef:
    if task in SUBTASKS:
        return SUBTASKS[task]
    hint = closest(task, SUBTASKS)
    raise LegionError(
        f"{task!r} is not a scene subtask"
        + (f"; closest: {', '.join(hint)}" if hint else "")
        + f" (subtasks: {', '.join(SUBTASKS)})"
    )


def scene_subtasks(scene: Scene | str) -> tuple[str, ...]:
    """The subtasks a scene supports: those whose objects (and goal) it has."""
    scene = get_scene(scene)
    return tuple(
        t
        for t, s in SUBTASKS.items()
        if all(scene.has(k) for k in s.kinds) and (not s.goal or scene.goal(t) is not None)
    )


def split_task_name(name: str) -> tuple[str, str]:
    """``"table/drawer-close"`` → ``("table", "drawer-close")``."""
    scene, sep, task = name.strip().lower().partition("/")
    if not sep or not scene or not task:
        raise LegionError(f"{name!r} is not a scene task name (SCENE/TASK, e.g. table/push)")
    if task.endswith("-v3"):
        task = task[:-3]
    return scene, task


def class_attr(scene: str, task: str) -> str:
    """The attribute of :mod:`legion.compose.envs` that holds the class of ``scene/task``."""
    return f"{scene.replace('-', '_')}__{task.replace('-', '_')}"


@cache
def scene_task_class(scene_name: str, task: str) -> type:
    """The env class of subtask ``task`` in scene ``scene_name`` (made once per process)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    scene = get_scene(scene_name)
    if task not in scene_subtasks(scene):
        sub = get_subtask(task)
        missing = [k for k in sub.kinds if not scene.has(k)]
        why = f"it has no {', '.join(missing)}" if missing else f"it places no goal for {task}"
        raise LegionError(
            f"scene {scene.name!r} has no subtask {task!r}: {why} "
            f"(its subtasks: {', '.join(scene_subtasks(scene))})"
        )
    sub = SUBTASKS[task]
    base = ALL_V3_ENVIRONMENTS[sub.env_id]
    name = class_attr(scene.name, task)
    return type(
        name,
        (SceneTaskMixin, base),
        {
            "scene": scene,
            "subtask": sub,
            "__module__": "legion.compose.envs",
            "__qualname__": name,
            "__doc__": f"Meta-World's {sub.env_id} in the {scene.name!r} scene.",
        },
    )
