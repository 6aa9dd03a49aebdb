"""Physics sanity checks of a generated scene: no initial interpenetration, stable at rest.

:func:`check_scene` places the scene at several layouts (the nominal one, the corners of
the jitter box and seeded draws) in every state an episode starts in (the command's start
state and each subtask's own start state, e.g. the drawer open for drawer-close), with the
hand at its home pose, and reports

* contacts that penetrate more than :data:`PENETRATION` between different objects (or an
  object and the arm), or more than :data:`TABLE_PENETRATION` between an object and the
  table;
* overlapping collision boxes of two *fixed* objects (MuJoCo never reports contacts
  between bodies that cannot move, so a drawer half inside a window would go unnoticed);
* motion after :data:`SETTLE_SECONDS` of simulation at rest: free objects that moved more
  than :data:`DRIFT` or joints that moved more than :data:`JOINT_DRIFT`, non-finite
  state, or MuJoCo warnings (instability, contact buffer overflow).

Every generated scene is checked once (:func:`ensure_checked`, called by
:meth:`~legion.compose.scenes.Scene.model_path`); a passing check leaves a marker next to
the cached model, so other processes skip it. The marker's name carries a digest of the
whole scene spec (positions, jitter, states, goals) and of the checks' limits
(:func:`check_key`): a scene edited only in its jitter, or checks made stricter, are
checked again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from legion.errors import LegionError

PENETRATION = 0.002
TABLE_PENETRATION = 0.005
BOX_OVERLAP = 0.001
SETTLE_SECONDS = 2.0
DRIFT = 0.005
JOINT_DRIFT = 0.01
#: Seeded layouts checked besides the nominal one and the jitter box's corners.
CHECK_SEEDS = (0, 1, 2)
#: Raised whenever what :func:`check_scene` checks changes (old markers then do not count).
CHECKS_VERSION = 2


@dataclass
class PhysicsReport:
    scene: str
    layouts: int = 0
    """Layouts checked (each in every start state)."""
    states: list[str] = field(default_factory=list)
    """Labels of the start states checked (:func:`start_states`)."""
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _top_body(model, body: int) -> int:
    while model.body_parentid[body] != 0:
        body = model.body_parentid[body]
    return body


def _owners(scene, model) -> dict[int, str]:
    """Top-level body id → what it is: an object kind, ``arm`` or ``table``."""
    owner = {0: "table"}
    for o in scene.objects:
        kind = o.object_kind
        for name in kind.bodies:
            owner[model.body(kind.scene_name(name)).id] = o.kind
    for b in range(1, model.nbody):
        top = _top_body(model, b)
        owner.setdefault(top, "arm")
    return owner


def home_hand(model, data, home, steps: int = 50, frame_skip: int = 5) -> None:
    """Bring the hand to ``home`` as Meta-World's hand reset does (mocap, open gripper)."""
    import mujoco
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    SawyerMocapBase.reset_mocap_welds(SimpleNamespace(model=model, data=data))
    for _ in range(steps):
        data.mocap_pos[0] = home
        data.mocap_quat[0] = (1.0, 0.0, 1.0, 0.0)
        data.ctrl[:] = (-1.0, 1.0)
        mujoco.mj_step(model, data, nstep=frame_skip)


def _world_boxes(model, data, geoms) -> np.ndarray:
    boxes = []
    for g in geoms:
        rot = data.geom_xmat[g].reshape(3, 3)
        centre = data.geom_xpos[g] + rot @ model.geom_aabb[g][:3]
        half = np.abs(rot) @ model.geom_aabb[g][3:]
        boxes.append(np.concatenate([centre - half, centre + half]))
    return np.array(boxes).reshape(-1, 6)


def _layouts(scene) -> list[tuple[str, np.ndarray]]:
    from legion.tasks.env import task_seed

    low, high = scene.layout_bounds()
    out = [("nominal", (low + high) / 2), ("low corner", low), ("high corner", high)]
    for s in CHECK_SEEDS:
        rng = np.random.default_rng(task_seed(s, f"check:{scene.name}"))
        out.append((f"seed {s}", rng.uniform(low, high)))
    return out


def start_states(scene) -> list[tuple[str, dict[str, str]]]:
    """Every state an episode in ``scene`` starts in, labelled: the command's start state
    (``"start"``), then each distinct state a subtask starts its own episodes in, as
    ``{kind: state}`` over every object (e.g. ``"drawer open"`` for drawer-close)."""
    from legion.compose.subtasks import get_subtask, scene_subtasks

    base = {o.kind: o.start_state for o in scene.objects if o.start_state is not None}
    out = [("start", base)]
    for task in scene_subtasks(scene):
        changed = {k: v for k, v in (get_subtask(task).start or {}).items() if base.get(k) != v}
        states = {**base, **changed}
        if changed and all(states != s for _, s in out):
            out.append((", ".join(f"{k} {v}" for k, v in changed.items()), states))
    return out


def check_key(scene) -> str:
    """Digest of what a passing check vouches for: the scene spec and the checks' limits."""
    limits = [PENETRATION, TABLE_PENETRATION, BOX_OVERLAP, SETTLE_SECONDS, DRIFT, JOINT_DRIFT]
    what = {
        "scene": scene.to_dict(),
        "limits": limits,
        "seeds": list(CHECK_SEEDS),
        "version": CHECKS_VERSION,
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:12]


def check_scene(scene) -> PhysicsReport:
    """Run every check on ``scene`` (see the module docstring)."""
    import mujoco

    from legion.compose.scenes import get_scene

    scene = get_scene(scene)
    model, data = scene.compile(checked=False)
    report = PhysicsReport(scene=scene.name)
    owner = _owners(scene, model)
    geom_owner = [owner[_top_body(model, int(model.geom_bodyid[g]))] for g in range(model.ngeom)]
    collides = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    fixed_geoms = [
        g
        for g in collides
        if model.body_weldid[model.geom_bodyid[g]] == 0 and geom_owner[g] not in ("table", "arm")
    ]
    free_joints = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    object_joints = [
        j
        for j in range(model.njnt)
        if owner.get(_top_body(model, int(model.jnt_bodyid[j]))) not in ("arm",)
    ]
    steps = int(round(SETTLE_SECONDS / model.opt.timestep))
    layouts = _layouts(scene)
    report.layouts = len(layouts)
    cases = []
    for state, states in start_states(scene):
        report.states.append(state)
        for label, layout in layouts:
            cases.append(
                (f"{label} layout" + ("" if state == "start" else f", {state}"), layout, states)
            )
    for label, layout, states in cases:
        where = f"scene {scene.name!r} ({label})"
        mujoco.mj_resetData(model, data)
        home_hand(model, data, np.asarray(scene.home))
        scene.place(model, data, layout, states)
        mujoco.mj_forward(model, data)
        worst: dict[tuple[str, str, str], float] = {}
        for i in range(data.ncon):
            c = data.contact[i]
            a, b = sorted((geom_owner[c.geom1], geom_owner[c.geom2]))
            limit = TABLE_PENETRATION if "table" in (a, b) else PENETRATION
            if a != b and -c.dist > limit:
                key = ("interpenetrate by", a, b)
                worst[key] = max(worst.get(key, 0.0), -float(c.dist))
        boxes = _world_boxes(model, data, fixed_geoms)
        for i, gi in enumerate(fixed_geoms):
            for j in range(i + 1, len(fixed_geoms)):
                gj = fixed_geoms[j]
                a, b = sorted((geom_owner[gi], geom_owner[gj]))
                if a == b:
                    continue
                overlap = np.minimum(boxes[i, 3:], boxes[j, 3:]) - np.maximum(
                    boxes[i, :3], boxes[j, :3]
                )
                if (overlap > BOX_OVERLAP).all():
                    key = ("overlap by", a, b)
                    worst[key] = max(worst.get(key, 0.0), float(overlap.min()))
        for (what, a, b), depth in worst.items():
            report.problems.append(f"{where}: {a} and {b} {what} {depth * 1000:.1f} mm")
        start = data.qpos.copy()
        for _ in range(steps // 5):
            data.mocap_pos[0] = scene.home
            data.ctrl[:] = (-1.0, 1.0)
            mujoco.mj_step(model, data, nstep=5)
        if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
            report.problems.append(f"{where}: the simulation became non-finite at rest")
            continue
        warned = [
            mujoco.mjtWarning(w).name
            for w in range(len(data.warning))
            if data.warning[w].number > 0
        ]
        if warned:
            report.problems.append(f"{where}: MuJoCo warnings at rest: {', '.join(warned)}")
        for j in object_joints:
            a = int(model.jnt_qposadr[j])
            name = model.joint(j).name or f"joint {j}"
            what = owner[_top_body(model, int(model.jnt_bodyid[j]))]
            if j in free_joints:
                moved = float(np.linalg.norm(data.qpos[a : a + 3] - start[a : a + 3]))
                if moved > DRIFT:
                    report.problems.append(
                        f"{where}: {what} moved {moved * 1000:.0f} mm in "
                        f"{SETTLE_SECONDS:g} s at rest"
                    )
            else:
                moved = abs(float(data.qpos[a] - start[a]))
                if moved > JOINT_DRIFT:
                    report.problems.append(
                        f"{where}: {what}'s joint {name} moved {moved:.3f} in "
                        f"{SETTLE_SECONDS:g} s at rest"
                    )
    # Each problem once: the same pair at several layouts is reported at the first.
    seen: dict[str, str] = {}
    for p in report.problems:
        key = p.split(": ", 1)[1].rsplit(" ", 2)[0]
        seen.setdefault(key, p)
    report.problems = list(seen.values())
    return report


def ensure_checked(scene, model_path) -> None:
    """Check ``scene`` unless the same spec of it already passed with this model file
    (a marker named by :func:`check_key`); raise on problems."""
    marker = model_path.with_suffix(f".{check_key(scene)}.checked")
    if marker.exists():
        return
    report = check_scene(scene)
    if not report.ok:
        raise LegionError(
            f"scene {scene.name!r} fails its physics checks: " + "; ".join(report.problems)
        )
    with contextlib.suppress(OSError):
        marker.write_text(
            f"{report.layouts} layouts in {len(report.states)} start states passed\n", "utf-8"
        )
