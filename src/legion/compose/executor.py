"""The executor: one physical scene, several subtasks in a row.

A :class:`SceneSession` holds one MuJoCo simulation of a scene and one Meta-World task env
per subtask, all simulating that same state (:func:`~legion.compose.subtasks.shared_physics`).
The :class:`Executor` runs a plan on it:

1. the scene's layout is drawn from the seed, every object placed in its start state and
   the hand brought to its home pose;
2. for each subtask: the subtask is *activated* on the current state (its goal set, nothing
   moved), the policy is told the subtask (``begin``: a LEGION agent infers ``z`` from the
   instruction embedding and the first observation) and acts until the subtask's success
   or ``max_steps``; then a scripted return-home puts down what the hand holds where the
   subtask needs it (an unplugged plug), opens the gripper, lifts the hand a little, backs
   away where the subtask needs it (from under the coffee machine's button), rises to a
   safe height, moves above the home pose and lowers the hand there;
3. at the end every subtask's end state is checked (:data:`END_CHECKS`): persistent
   successes are re-evaluated on the final state (unless a later subtask acted on the same
   object), momentary ones (a button springs back) count as recorded, and the plug is
   tested for being out of its socket.

Everything is recorded per subtask (:class:`SubtaskRecord`); an optional video and a
timeline plot go into the run folder.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from legion.compose.policies import Subtask, SubtaskPolicy, by_expert
from legion.compose.scenes import Scene, get_scene
from legion.compose.subtasks import SUBTASKS, scene_subtasks, shared_physics
from legion.errors import LegionError

#: Default step budget of one subtask (the paper's episode length).
MAX_SUBTASK_STEPS = 150
#: Default step budget of one return-home.
MAX_RETURN_STEPS = 200
#: The hand travels between objects at least this high (m) on its way home.
SAFE_HEIGHT = 0.35
#: The hand is home when it is this close (m) to the home pose.
HOME_TOLERANCE = 0.015
#: Return-home opens the gripper in place until its opening (the observation's index 3)
#: reaches ``GRIPPER_OPEN``, for at most ``MAX_RELEASE_STEPS`` steps.
GRIPPER_OPEN = 0.95
MAX_RELEASE_STEPS = 25
#: Each leg of the return-home ends after this many steps, or when the hand has moved less
#: than 2 mm in ``STUCK_STEPS`` steps (blocked); the mocap leads the hand by at most
#: ``MOCAP_LEAD`` (m) per axis.
MAX_WAYPOINT_STEPS = 60
STUCK_STEPS = 5
MOCAP_LEAD = 0.05

#: How each subtask's end state is checked: ``state`` re-evaluates the task's own success on
#: the final state, ``latched`` keeps the success recorded while it ran (the state does not
#: persist: a button springs back, a hand moves on), ``unplugged`` tests that the plug is out
#: of its socket (a released plug drops, so peg-unplug's own success does not persist).
END_CHECKS: dict[str, str] = {
    "reach": "latched",
    "push": "state",
    "pick-place": "latched",
    "drawer-open": "state",
    "drawer-close": "state",
    "window-open": "state",
    "window-close": "state",
    "button-press-topdown": "latched",
    "faucet-open": "state",
    "faucet-close": "state",
    "peg-unplug-side": "unplugged",
    "coffee-button": "latched",
    "coffee-push": "state",
    "coffee-pull": "state",
}
#: The plug counts as unplugged this far (m) from its plugged-in position.
UNPLUGGED_DISTANCE = 0.05


@dataclass
class SubtaskRecord:
    index: int
    task: str
    instruction: str
    success: bool = False
    steps: int = 0
    success_step: int | None = None
    return_steps: int = 0
    returned_home: bool = False
    knowledge_component: int | None = None
    end_check: str = ""
    end_state: bool | None = None
    start_step: int = 0  #: the command's env step at which this subtask started
    note: str = ""
    by_expert: bool = False  #: done by the scripted expert (``legion compose --experts-for``)


@dataclass
class CommandRecord:
    scene: str
    policy: str
    seed: int
    order: list[str]
    subtasks: list[SubtaskRecord]
    command: str | None = None
    plan: str | None = None
    env_steps: int = 0
    seconds: float = 0.0
    layout: list[float] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)

    @property
    def subtask_success(self) -> float:
        return float(np.mean([s.success for s in self.subtasks])) if self.subtasks else 0.0

    @property
    def end_state_ok(self) -> bool:
        return all(s.end_state is not False for s in self.subtasks)

    @property
    def success(self) -> bool:
        """Every subtask succeeded and every end-state check passed."""
        return all(s.success for s in self.subtasks) and self.end_state_ok

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["success"] = self.success
        out["subtask_success"] = self.subtask_success
        out["end_state_ok"] = self.end_state_ok
        return out


class SceneSession:
    """One simulation of ``scene`` with a Meta-World env per subtask, all sharing it."""

    def __init__(
        self,
        scene: Scene | str,
        tasks: Sequence[str],
        *,
        seed: int = 0,
        obs_layout: str = "full39",
        render_mode: str | None = None,
    ) -> None:
        from legion.compose.catalogue import scene_task_spec
        from legion.tasks.env import TaskEnv

        self.scene = get_scene(scene)
        available = scene_subtasks(self.scene)
        for t in tasks:
            if t not in available:
                raise LegionError(
                    f"scene {self.scene.name!r} has no subtask {t!r} "
                    f"(its subtasks: {', '.join(available)})"
                )
        self.model, self.data = self.scene.compile()
        self.obs_layout = obs_layout
        self.seed = int(seed)
        self.envs: dict[str, Any] = {}
        with shared_physics(self.model, self.data), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for t in dict.fromkeys(tasks):
                wrapper = TaskEnv(
                    scene_task_spec(self.scene.name, t),
                    obs_layout=obs_layout,
                    seed=seed,
                    max_episode_steps=10**9,
                    render_mode=render_mode,
                )
                self.envs[t] = wrapper.mw
        self.layout = self.scene.nominal_layout()

    def draw_layout(self, seed: int) -> np.ndarray:
        """The scene layout of ``seed`` (the same in every process)."""
        from legion.tasks.env import task_seed

        low, high = self.scene.layout_bounds()
        rng = np.random.default_rng(task_seed(seed, f"scene:{self.scene.name}"))
        return rng.uniform(low, high)

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Hand home, every object at the layout of ``seed`` in its start state, at rest."""
        import mujoco

        seed = self.seed if seed is None else int(seed)
        self.layout = self.draw_layout(seed)
        first = next(iter(self.envs.values()))
        mujoco.mj_resetData(self.model, self.data)
        first._reset_hand()
        self.scene.place(self.model, self.data, self.layout)
        mujoco.mj_forward(self.model, self.data)
        first._reset_hand(steps=20)
        for env in self.envs.values():
            env.scene_layout = self.layout.copy()
        return self.layout

    @property
    def hand(self) -> np.ndarray:
        env = next(iter(self.envs.values()))
        return env.tcp_center.copy()


class Executor:
    """Runs subtasks one after another on one :class:`SceneSession`."""

    def __init__(
        self,
        scene: Scene | str,
        tasks: Sequence[str],
        policy: SubtaskPolicy,
        *,
        seed: int = 0,
        max_steps: int = MAX_SUBTASK_STEPS,
        max_return_steps: int = MAX_RETURN_STEPS,
        recorder: Any | None = None,
    ) -> None:
        if max_steps < 1 or max_return_steps < 0:
            raise LegionError("max_steps must be >= 1 and max_return_steps >= 0")
        self.policy = policy
        self.session = SceneSession(scene, tasks, seed=seed, obs_layout=policy.obs_layout)
        self.max_steps = int(max_steps)
        self.max_return_steps = int(max_return_steps)
        self.recorder = recorder
        self.seed = int(seed)

    # ------------------------------------------------------------------ helpers

    def _observe(self, full: np.ndarray) -> np.ndarray:
        from legion.tasks.env import NonFiniteObservation, select_obs

        obs = select_obs(np.asarray(full), self.session.obs_layout).astype(np.float32)
        if not np.isfinite(obs).all():
            raise NonFiniteObservation("the simulation returned a non-finite observation")
        return obs

    def _frame(self) -> None:
        if self.recorder is not None:
            self.recorder.capture(self.session.model, self.session.data)

    def _step(self, env, action: np.ndarray):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(4), -1.0, 1.0)
        out = env.step(action)
        self._frame()
        return out

    def return_home(self, env, grip: float = -1.0) -> tuple[int, bool]:
        """Bring the hand home after a subtask: lower what it holds to the subtask's
        ``put_down`` height (gripping with ``grip``, the policy's last gripper action), open
        the gripper, make the subtask's ``retreat`` (lift, then sideways), rise to a safe
        height, move above home and lower the hand there. Returns the steps taken and
        whether the hand got home."""
        sub = env.subtask
        home = np.array(self.session.scene.home, dtype=np.float64)
        budget = self.max_return_steps
        steps = 0

        def hand() -> np.ndarray:  # the point Meta-World's home pose and observation use
            return env.data.body("hand").xpos.copy()

        def go(target: np.ndarray, effort: float) -> None:
            """Move the hand towards ``target`` (at most 1 cm a step, the mocap never more
            than ``MOCAP_LEAD`` ahead of the hand, so a blocked hand does not wind the mocap
            up) until it is there, is blocked, or the leg or the budget is used up."""
            nonlocal steps
            recent: list[np.ndarray] = []
            for _ in range(MAX_WAYPOINT_STEPS):
                now = hand()
                error = target - now
                if steps >= budget or np.linalg.norm(error) < HOME_TOLERANCE:
                    return
                mocap = env.data.mocap_pos[0].copy()
                wanted = mocap + np.clip(25.0 * error, -1.0, 1.0) * env.action_scale
                wanted = np.clip(wanted, now - MOCAP_LEAD, now + MOCAP_LEAD)
                self._step(env, np.append((wanted - mocap) / env.action_scale, effort))
                steps += 1
                recent = [*recent[-(STUCK_STEPS - 1) :], hand()]
                if len(recent) == STUCK_STEPS and np.linalg.norm(recent[-1] - recent[0]) < 2e-3:
                    return

        # The controller's set-point starts where the hand is (the policy may have pushed the
        # mocap into an object it could not move).
        env.data.mocap_pos[0] = hand()
        start = hand()
        if sub.put_down is not None and start[2] > sub.put_down:
            go(np.array([start[0], start[1], sub.put_down]), grip)
        while steps < min(MAX_RELEASE_STEPS, budget):  # let go of what the gripper holds
            full, *_ = self._step(env, np.array([0.0, 0.0, 0.0, -1.0]))
            steps += 1
            if full[3] >= GRIPPER_OPEN:
                break
        dx, dy, dz = sub.retreat
        go(hand() + np.array([0.0, 0.0, dz]), -1.0)
        go(hand() + np.array([dx, dy, 0.0]), -1.0)
        now = hand()
        safe = max(SAFE_HEIGHT, now[2], home[2])
        go(np.array([now[0], now[1], safe]), -1.0)
        go(np.array([home[0], home[1], safe]), -1.0)
        go(home, -1.0)
        return steps, bool(np.linalg.norm(hand() - home) < 2 * HOME_TOLERANCE)

    # ------------------------------------------------------------------ running

    def run(
        self,
        steps: Sequence[tuple[str, str]],
        *,
        command: str | None = None,
        plan: str | None = None,
        embeddings: Sequence[np.ndarray] | None = None,
    ) -> CommandRecord:
        """Run ``steps`` — ``(task, instruction)`` pairs, in order — and return the record."""
        session = self.session
        t0 = time.perf_counter()
        layout = session.reset(self.seed)
        self._frame()
        record = CommandRecord(
            scene=session.scene.name,
            policy=getattr(self.policy, "name", type(self.policy).__name__),
            seed=self.seed,
            order=[t for t, _ in steps],
            subtasks=[],
            command=command,
            plan=plan,
            layout=[round(float(v), 6) for v in layout],
        )
        env_steps = 0
        aborted = False
        for i, (task, instruction) in enumerate(steps):
            rec = SubtaskRecord(
                index=i,
                task=f"{session.scene.name}/{task}",
                instruction=instruction,
                start_step=env_steps,
            )
            record.subtasks.append(rec)
            sub = Subtask(
                index=i,
                name=rec.task,
                task=task,
                env_id=SUBTASKS[task].env_id,
                instruction=instruction,
                embedding=None if embeddings is None else embeddings[i],
            )
            rec.by_expert = by_expert(self.policy, sub)
            if aborted:
                rec.note = "not run: the simulation became unstable"
                continue
            env = session.envs[task]
            try:
                obs = self._observe(env.activate())
                self.policy.begin(sub, obs[None])
                grip = -1.0
                for t in range(self.max_steps):
                    action = np.asarray(self.policy.act(obs[None], sub)).reshape(-1, 4)[0]
                    grip = float(np.clip(action[3], -1.0, 1.0))
                    full, _, _, _, info = self._step(env, action)
                    obs = self._observe(full)
                    rec.steps = t + 1
                    if info["success"]:
                        rec.success = True
                        rec.success_step = t + 1
                        break
                component = self.policy.knowledge_component(sub)
                rec.knowledge_component = None if component is None else int(component)
                rec.return_steps, rec.returned_home = self.return_home(env, grip)
            except LegionError as err:
                rec.note = str(err)
                aborted = True
            env_steps += rec.steps + rec.return_steps
        self._end_checks(record)
        record.env_steps = env_steps
        record.seconds = round(time.perf_counter() - t0, 3)
        return record

    def _end_checks(self, record: CommandRecord) -> None:
        session = self.session
        last_on: dict[str, int] = {}
        for rec in record.subtasks:
            for kind in SUBTASKS[rec.task.split("/", 1)[1]].kinds:
                last_on[kind] = rec.index
        for rec in record.subtasks:
            task = rec.task.split("/", 1)[1]
            how = END_CHECKS.get(task, "latched")
            if rec.steps == 0:
                rec.end_check, rec.end_state = how, False
                continue
            if how == "state" and any(last_on[k] != rec.index for k in SUBTASKS[task].kinds):
                rec.end_check, rec.end_state = "superseded", None
                continue
            rec.end_check = how
            if how == "latched":
                rec.end_state = rec.success
            elif how == "unplugged":
                rec.end_state = plug_unplugged(session.model, session.data)
            else:
                rec.end_state = task_success_now(session.envs[task])


def task_success_now(env) -> bool:
    """The task's own success criterion on the current state (the goal of its last
    activation)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs = env._get_obs()
        _, info = env.evaluate_state(obs, np.zeros(4))
    return bool(info["success"])


def plug_unplugged(model, data) -> bool:
    """Whether the plug is out of its socket."""
    plugged = model.body("plug_box").pos + np.array([0.044, 0.0, 0.131])
    j = model.joint("plug1_joint")
    pos = data.qpos[int(j.qposadr[0]) : int(j.qposadr[0]) + 3]
    return bool(np.linalg.norm(pos - plugged) > UNPLUGGED_DISTANCE)


def write_record(record: CommandRecord, folder: Path) -> Path:
    import json

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "record.json"
    record.files.setdefault("record", str(path))
    path.write_text(json.dumps(record.to_dict(), indent=2) + "\n", "utf-8")
    return path
