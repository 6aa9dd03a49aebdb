"""Scenes as data: Meta-World objects at chosen table positions around one Sawyer arm.

A scene file (YAML) names, for each scene, the objects it holds (by kind), where each one
stands, how much its position is jittered between episodes, the state it starts in, the
hand's home pose, and the goals of subtasks whose goal is not fixed by an object::

    table:
      description: Six objects around the arm.
      home: [0.0, 0.5, 0.2]
      objects:
        puck:   {pos: [0.0, 0.55, 0.02], jitter: [0.02, 0.02, 0.0]}
        drawer: {pos: [-0.38, 0.86, 0.0], state: open}
      goals:
        push: {pos: [0.0, 0.72, 0.02], jitter: [0.02, 0.01, 0.0]}

Object kinds (``puck``, ``drawer``, ``window``, ``buttonbox``, ``faucet``, ``plug``,
``coffee-machine``, ``mug``) are the objects of Meta-World's models, described by
:data:`OBJECT_KINDS`. A position is that of the object's Meta-World body (the same point
Meta-World's own layouts place), in world coordinates.

An episode's *layout* is one vector: every object's position, then every goal's, in the
order of the file, each drawn uniformly within ``pos ± jitter``.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from legion.errors import LegionError, closest

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ObjectKind:
    """One Meta-World object: where its MJCF comes from and how a scene places it.

    ``anchor`` is what the object's position moves: a fixed body (its model position is
    set) or a free joint (its position is set, its orientation reset). ``attached`` free
    joints (the plug in its wall) are set at the anchor plus an offset. ``states`` name
    joint positions; the first is the default.
    """

    name: str
    source: str
    bodies: tuple[str, ...]
    anchor: str
    sites: tuple[str, ...] = ()
    renames: Mapping[str, str] = field(default_factory=dict)
    free_joints: Mapping[str, str] = field(default_factory=dict)
    attached: Mapping[str, Vec3] = field(default_factory=dict)
    states: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    summary: str = ""

    def scene_name(self, name: str) -> str:
        """The name an element of this object's Meta-World model has in a scene."""
        return self.renames.get(name, name)

    @property
    def default_state(self) -> str | None:
        return next(iter(self.states), None)


OBJECT_KINDS: dict[str, ObjectKind] = {
    k.name: k
    for k in (
        ObjectKind(
            "puck",
            "sawyer_push_v3.xml",
            ("obj",),
            anchor="objjoint",
            summary="a wooden puck (reach, push, pick-place)",
        ),
        ObjectKind(
            "drawer",
            "sawyer_drawer.xml",
            ("drawer",),
            anchor="drawer",
            renames={"objGeom": "drawer_objGeom"},
            states={"closed": {"goal_slidey": 0.0}, "open": {"goal_slidey": -0.15}},
            summary="a drawer that slides towards the arm (drawer-open, drawer-close)",
        ),
        ObjectKind(
            "window",
            "sawyer_window_horizontal.xml",
            ("window",),
            anchor="window",
            states={"closed": {"window_slide": 0.0}, "open": {"window_slide": 0.2}},
            summary="a window whose pane slides sideways (window-open, window-close)",
        ),
        ObjectKind(
            "buttonbox",
            "sawyer_button_press_topdown.xml",
            ("box",),
            anchor="box",
            states={"up": {"btnbox_joint": 0.0}},
            summary="a box with a button pressed from above (button-press-topdown)",
        ),
        ObjectKind(
            "faucet",
            "sawyer_faucet.xml",
            ("faucetBase",),
            anchor="faucetBase",
            sites=("goal_open", "goal_close"),
            states={"closed": {"knob_Joint_1": 0.0}},
            summary="a faucet whose handle turns about its base (faucet-open, faucet-close)",
        ),
        ObjectKind(
            "plug",
            "sawyer_peg_unplug_side.xml",
            ("box", "plug1"),
            anchor="plug_box",
            renames={"box": "plug_box", "hole": "plug_hole"},
            free_joints={"plug1": "plug1_joint"},
            attached={"plug1_joint": (0.044, 0.0, 0.131)},
            states={"plugged": {}},
            summary="a plug in a wall socket (peg-unplug-side)",
        ),
        ObjectKind(
            "coffee-machine",
            "sawyer_coffee.xml",
            ("coffee_machine",),
            anchor="coffee_machine",
            states={"ready": {"goal_slidey": 0.0}},
            summary="a coffee machine with a button at the front (coffee-button)",
        ),
        ObjectKind(
            "mug",
            "sawyer_coffee.xml",
            ("obj",),
            anchor="mug_joint",
            sites=("mug_goal",),
            free_joints={"obj": "mug_joint"},
            summary="a mug (coffee-push, coffee-pull)",
        ),
    )
}


@dataclass(frozen=True)
class SceneObject:
    kind: str
    pos: Vec3
    jitter: Vec3 = (0.0, 0.0, 0.0)
    state: str | None = None

    @property
    def object_kind(self) -> ObjectKind:
        return OBJECT_KINDS[self.kind]

    @property
    def start_state(self) -> str | None:
        return self.state or self.object_kind.default_state


@dataclass(frozen=True)
class SceneGoal:
    task: str
    pos: Vec3
    jitter: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Scene:
    """A table scene: the arm's home pose, objects and subtask goals (see the module doc)."""

    name: str
    objects: tuple[SceneObject, ...]
    goals: tuple[SceneGoal, ...] = ()
    home: Vec3 = (0.0, 0.5, 0.2)
    description: str = ""

    def __post_init__(self) -> None:
        kinds = [o.kind for o in self.objects]
        if len(set(kinds)) != len(kinds):
            raise LegionError(f"scene {self.name!r}: an object kind may appear only once")

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(o.kind for o in self.objects)

    def object(self, kind: str) -> SceneObject:
        for o in self.objects:
            if o.kind == kind:
                return o
        raise LegionError(f"scene {self.name!r} has no {kind}")

    def has(self, kind: str) -> bool:
        return kind in self.kinds

    def goal(self, task: str) -> SceneGoal | None:
        return next((g for g in self.goals if g.task == task), None)

    # ------------------------------------------------------------------ layouts

    @property
    def layout_keys(self) -> tuple[str, ...]:
        """What each 3-block of the layout vector positions: object kinds, then
        ``goal:TASK`` entries."""
        return self.kinds + tuple(f"goal:{g.task}" for g in self.goals)

    def layout_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Low and high corners of the layout vector's box."""
        items = [*self.objects, *self.goals]
        centre = np.array([i.pos for i in items], dtype=np.float64).ravel()
        half = np.array([i.jitter for i in items], dtype=np.float64).ravel()
        return centre - half, centre + half

    def nominal_layout(self) -> np.ndarray:
        low, high = self.layout_bounds()
        return (low + high) / 2

    def split_layout(self, layout: np.ndarray) -> dict[str, np.ndarray]:
        """``{"puck": xyz, ..., "goal:push": xyz}`` from a layout vector."""
        layout = np.asarray(layout, dtype=np.float64)
        keys = self.layout_keys
        if layout.shape != (3 * len(keys),):
            raise LegionError(
                f"scene {self.name!r}: a layout has {3 * len(keys)} numbers, got {layout.shape}"
            )
        return {k: layout[3 * i : 3 * i + 3].copy() for i, k in enumerate(keys)}

    def to_dict(self) -> dict[str, Any]:
        def obj(o: SceneObject) -> dict[str, Any]:
            out: dict[str, Any] = {"pos": list(o.pos), "jitter": list(o.jitter)}
            if o.start_state:
                out["state"] = o.start_state
            return out

        return {
            "description": self.description,
            "home": list(self.home),
            "objects": {o.kind: obj(o) for o in self.objects},
            "goals": {g.task: {"pos": list(g.pos), "jitter": list(g.jitter)} for g in self.goals},
        }

    # ------------------------------------------------------------------ model

    def model_xml(self) -> str:
        """The scene's MJCF text (self-contained: absolute asset paths)."""
        return _model_xml(self)

    def model_path(self, checked: bool = True) -> Path:
        """The scene's MJCF file in the cache folder (written on first use). Unless
        ``checked`` is false, a scene used for the first time must pass its physics checks
        (:mod:`legion.compose.physics`) first."""
        from legion.compose.mjcf import write_cached

        path = write_cached(self.model_xml(), f"scene-{self.name}")
        if checked:
            from legion.compose.physics import ensure_checked

            ensure_checked(self, path)
        return path

    def compile(self, checked: bool = True):
        """A fresh ``(mujoco.MjModel, mujoco.MjData)`` of this scene."""
        import mujoco

        try:
            model = mujoco.MjModel.from_xml_path(str(self.model_path(checked)))
        except ValueError as err:
            hint = ""
            if "repeated name" in str(err):
                hint = " (two objects share a name: declare a rename in their ObjectKind)"
            raise LegionError(f"scene {self.name!r} does not compile: {err}{hint}") from None
        return model, mujoco.MjData(model)

    # ------------------------------------------------------------------ state

    def place(self, model, data, layout: np.ndarray, states: Mapping[str, str] | None = None):
        """Put every object at its layout position in its start state (or ``states[kind]``),
        at rest. Call ``mujoco.mj_forward`` afterwards."""
        parts = self.split_layout(layout)
        for o in self.objects:
            kind = o.object_kind
            pos = parts[o.kind]
            _set_anchor(model, data, kind.anchor, pos)
            for joint, offset in kind.attached.items():
                _set_free(model, data, joint, pos + np.asarray(offset))
            state = (states or {}).get(o.kind, o.start_state)
            if state is not None:
                if state not in kind.states:
                    raise LegionError(
                        f"{o.kind}: unknown state {state!r}; valid: {', '.join(kind.states)}"
                    )
                for joint, value in kind.states[state].items():
                    j = model.joint(joint)
                    data.qpos[j.qposadr[0]] = value
                    data.qvel[j.dofadr[0]] = 0.0


def _set_anchor(model, data, anchor: str, pos: np.ndarray) -> None:
    import mujoco

    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, anchor) >= 0:
        _set_free(model, data, anchor, pos)
    else:
        model.body(anchor).pos = pos


def _set_free(model, data, joint: str, pos: np.ndarray) -> None:
    j = model.joint(joint)
    a, v = int(j.qposadr[0]), int(j.dofadr[0])
    data.qpos[a : a + 3] = pos
    data.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
    data.qvel[v : v + 6] = 0.0


@cache
def _model_xml(scene: Scene) -> str:
    from legion.compose import mjcf

    root = ET.Element("mujoco", model=f"legion-{scene.name}")
    shared, arm = mjcf.shared_parts()
    dep_groups = [shared]
    world = ET.Element("worldbody")
    for o in scene.objects:
        kind = o.object_kind
        deps, elems = mjcf.object_parts(kind.source, kind.bodies, kind.sites)
        for elem in elems:
            for body in elem.iter("body"):
                joint_name = kind.free_joints.get(body.attrib.get("name", ""))
                if joint_name:
                    for j in body.findall("joint"):
                        if j.attrib.get("type") == "free" and "name" not in j.attrib:
                            j.set("name", joint_name)
                    for j in body.findall("freejoint"):
                        j.set("name", joint_name)
        mjcf.rename(elems, dict(kind.renames))
        dep_groups.append(deps)
        for elem in elems:
            world.append(elem)
    for e in mjcf.merge_dependencies(dep_groups):
        root.append(e)
    root.append(arm)
    root.append(world)
    ET.SubElement(
        world, "site", name="goal", pos=mjcf.fmt(scene.home), size="0.02", rgba="0 0.8 0 1"
    )
    for e in mjcf.arm_controls():
        root.append(e)
    # Model defaults: every object at its nominal position.
    nominal = scene.split_layout(scene.nominal_layout())
    for o in scene.objects:
        kind = o.object_kind
        targets = {kind.anchor: nominal[o.kind]}
        for joint, offset in kind.attached.items():
            targets[joint] = nominal[o.kind] + np.asarray(offset)
        for body in world.iter("body"):
            joints = [j.attrib.get("name") for j in body if j.tag in ("joint", "freejoint")]
            for name in [body.attrib.get("name"), *joints]:
                if name in targets:
                    body.set("pos", mjcf.fmt(targets[name]))
    return mjcf.to_text(root)


# --------------------------------------------------------------------------- files

_NAME = re.compile(r"[a-z0-9][a-z0-9-]*")


def _vec3(value: Any, where: str) -> Vec3:
    if (
        not isinstance(value, list | tuple)
        or len(value) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        raise LegionError(f"{where} must be a list of three numbers, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _check_fields(entry: Any, valid: set[str], where: str) -> dict[str, Any]:
    if not isinstance(entry, dict):
        raise LegionError(f"{where} must be a mapping")
    bad = set(entry) - valid
    if bad:
        raise LegionError(
            f"{where} has unknown field(s) {sorted(bad)}; valid: {', '.join(sorted(valid))}"
        )
    return entry


def load_named_entries(text: str, source: str, kind: str) -> dict[Any, Any]:
    """A YAML library (scenes, plans) whose top level maps ``kind`` names to entries."""
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise LegionError(f"{source}: not valid YAML: {err}") from None
    if not isinstance(data, dict) or not data:
        raise LegionError(f"{source}: the top level must map {kind} names to {kind}s")
    return data


def parse_scenes(text: str, source: str = "<scenes>") -> dict[str, Scene]:
    """Scenes from YAML text (see the module docstring for the format)."""
    data = load_named_entries(text, source, "scene")
    scenes: dict[str, Scene] = {}
    for name, entry in data.items():
        name = str(name)
        where = f"{source}: scene {name!r}"
        if not _NAME.fullmatch(name):
            raise LegionError(f"{where}: a scene name may use only a-z, 0-9 and '-'")
        entry = _check_fields(entry, {"description", "home", "objects", "goals"}, where)
        objects_raw = entry.get("objects")
        if not isinstance(objects_raw, dict) or not objects_raw:
            raise LegionError(f"{where}: field 'objects' must map object kinds to positions")
        objects = []
        for kind, spec in objects_raw.items():
            ow = f"{where}, object {kind!r}"
            if kind not in OBJECT_KINDS:
                hint = closest(str(kind), OBJECT_KINDS)
                raise LegionError(
                    f"{ow}: unknown object kind"
                    + (f"; closest: {', '.join(hint)}" if hint else "")
                    + f" (kinds: {', '.join(OBJECT_KINDS)})"
                )
            spec = _check_fields(spec, {"pos", "jitter", "state"}, ow)
            if "pos" not in spec:
                raise LegionError(f"{ow}: field 'pos' is required")
            state = spec.get("state")
            states = OBJECT_KINDS[kind].states
            if state is not None and state not in states:
                raise LegionError(
                    f"{ow}: unknown state {state!r}; valid: {', '.join(states) or 'none'}"
                )
            objects.append(
                SceneObject(
                    kind=kind,
                    pos=_vec3(spec["pos"], f"{ow}: field 'pos'"),
                    jitter=_vec3(spec.get("jitter", [0, 0, 0]), f"{ow}: field 'jitter'"),
                    state=state,
                )
            )
        goals = []
        for task, spec in (entry.get("goals") or {}).items():
            gw = f"{where}, goal {task!r}"
            spec = _check_fields(spec, {"pos", "jitter"}, gw)
            if "pos" not in spec:
                raise LegionError(f"{gw}: field 'pos' is required")
            goals.append(
                SceneGoal(
                    task=str(task),
                    pos=_vec3(spec["pos"], f"{gw}: field 'pos'"),
                    jitter=_vec3(spec.get("jitter", [0, 0, 0]), f"{gw}: field 'jitter'"),
                )
            )
        for o in objects:
            if any(j < 0 for j in o.jitter):
                raise LegionError(f"{where}, object {o.kind!r}: jitter must not be negative")
        scenes[name] = Scene(
            name=name,
            objects=tuple(objects),
            goals=tuple(goals),
            home=_vec3(entry.get("home", [0.0, 0.5, 0.2]), f"{where}: field 'home'"),
            description=str(entry.get("description", "")).strip(),
        )
    return scenes


@cache
def builtin_scenes() -> dict[str, Scene]:
    """The scenes shipped with LEGION (``scenes.yaml`` next to this module)."""
    text = resources.files("legion.compose").joinpath("scenes.yaml").read_text("utf-8")
    return parse_scenes(text, "scenes.yaml")


#: Scenes loaded from user files in this process, by name (they shadow built-in ones).
_USER_SCENES: dict[str, Scene] = {}


def load_scenes(path: str | Path | None = None) -> dict[str, Scene]:
    """The built-in scenes, extended (or overridden) by the scenes in the file ``path``.
    Scenes from a file stay known to this process (so that scene tasks resolve by name)."""
    if path is not None:
        path = Path(path)
        try:
            text = path.read_text("utf-8")
        except OSError as err:
            raise LegionError(f"cannot read scene file {path}: {err.strerror}") from None
        _USER_SCENES.update(parse_scenes(text, str(path)))
    return {**builtin_scenes(), **_USER_SCENES}


def get_scene(name: str | Scene) -> Scene:
    """The scene called ``name``; an unknown name lists the closest ones."""
    if isinstance(name, Scene):
        return name
    scenes = load_scenes()
    if name in scenes:
        return scenes[name]
    hint = closest(name, scenes)
    raise LegionError(
        f"unknown scene {name!r}"
        + (f"; closest: {', '.join(hint)}" if hint else "")
        + f" (scenes: {', '.join(scenes)})"
    )
