"""A simulated robot that behaves like a real one: a :class:`~legion.deploy.interface.Robot`
backed by a Meta-World task, seen through deliberately offset frames.

The simulated lab has its own robot base (offset, yawed and slightly tilted from the
simulation's world frame), a camera at the table edge looking down at the table, and a TCP
offset from the simulation's hand point. :class:`SimRobot` reports the TCP pose in its base
frame and the objects (and a goal marker) as camera-frame detections, optionally with
Gaussian noise, latency and dropped camera frames; it takes TCP targets in its base frame.
Nothing in the runtime can tell it from hardware except through the calibration: the
transforms, the shield and the loop are exercised exactly as on a real arm.

Each command advances the physics by one Meta-World step (one control period); without
commands the simulation stands still, as a position-controlled arm holds its target. After
``stop()`` every command is rejected (and counted) until :meth:`SimRobot.reset`.

Behind the robot is either one Meta-World task (:class:`TaskPhysics`) or a long-horizon
scene of :mod:`legion.compose` (:class:`ScenePhysics`), where each instruction activates one
of the scene's subtasks.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from legion.deploy.calibration import Calibration
from legion.deploy.interface import Command, Detection, RobotObservation, RobotState
from legion.deploy.mapping import GripperSpec
from legion.deploy.shield import ShieldConfig, parse_shield_config
from legion.deploy.transforms import (
    RigidTransform,
    matrix_to_quat,
    quat_to_matrix,
    rpy_to_matrix,
)
from legion.errors import LegionError

#: The simulation-world box every Meta-World task's hand stays in (with margin).
SIM_WORKSPACE_WORLD = ((-0.5, 0.38, 0.04), (0.5, 1.0, 0.5))


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> RigidTransform:
    """``world_from_camera`` of a camera at ``eye`` looking at ``target`` (optical axis z,
    image x right, image y down: the OpenCV convention)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(np.column_stack([x, y, z]), eye)


def _default_world_from_base() -> RigidTransform:
    # The arm's base stands in front of the table, yawed 90° and tilted by a degree or two
    # (an imperfectly levelled mount), well away from the simulation's origin.
    return RigidTransform(rpy_to_matrix(*np.deg2rad([1.5, -2.0, 90.0])), [0.05, 0.05, -0.03])


def _default_world_from_camera() -> RigidTransform:
    return look_at([0.25, 1.35, 0.75], [0.0, 0.65, 0.1])


@dataclass(frozen=True)
class SimConfig:
    """The simulated lab: task (or long-horizon scene), frames (ground truth), sensor
    imperfections."""

    #: A catalogue task, or with ``scene=True`` a scene of :mod:`legion.compose`.
    task: str
    seed: int = 0
    layout_mode: str = "random"
    world_from_base: RigidTransform = field(default_factory=_default_world_from_base)
    world_from_camera: RigidTransform = field(default_factory=_default_world_from_camera)
    #: The simulation's hand point in the robot's TCP frame.
    ee_from_hand: RigidTransform = field(
        default_factory=lambda: RigidTransform(np.eye(3), [0.0, 0.0, 0.015])
    )
    #: Std of the TCP position noise (m).
    state_noise: float = 0.0
    #: Std of detected positions (m) and orientations (rad).
    camera_noise: float = 0.0
    camera_angle_noise: float = 0.0
    #: Age of the robot state / camera frame when it is observed (s).
    state_latency: float = 0.0
    camera_latency: float = 0.0
    #: Probability that a camera frame is lost (the previous one is reported again).
    drop_rate: float = 0.0
    gripper: GripperSpec = GripperSpec()
    #: ``task`` names a long-horizon scene: one table with several objects, one subtask
    #: per instruction (see :class:`ScenePhysics`).
    scene: bool = False

    @property
    def kind(self) -> str:
        return "scene" if self.scene else "task"

    def calibration(self) -> Calibration:
        """The exact calibration of this lab (what a perfect calibration would measure)."""
        base_from_world = self.world_from_base.inverse()
        return Calibration(
            base_from_world=base_from_world,
            base_from_camera=base_from_world @ self.world_from_camera,
            ee_from_hand=self.ee_from_hand,
            meta={"note": f"ground truth of the simulated lab ({self.kind} {self.task})"},
        )

    def shield_dict(self, **overrides: Any) -> dict[str, Any]:
        """This lab's limits in the file form of a shield config (workspace: the box the
        simulated hand works in, given in the world frame; every other limit explicit)."""
        from dataclasses import fields

        lo, hi = SIM_WORKSPACE_WORLD
        data: dict[str, Any] = {
            "workspace": {
                "min": list(lo),
                "max": list(hi),
                "frame": "world",
                "name": "sim workspace",
            },
            "keep_out": [],
        }
        for f in fields(ShieldConfig):
            if f.name not in data:
                data[f.name] = f.default
        data.update(overrides)
        return data

    def shield_config(self, **overrides: Any) -> ShieldConfig:
        """Default limits for this lab (:meth:`shield_dict`), in the base frame."""
        return parse_shield_config(
            self.shield_dict(**overrides),
            f"simulated lab ({self.task})",
            self.world_from_base.inverse(),
        )

    def with_noise(
        self, noise: float = 1.0, latency: float = 1.0, drop_rate: float = 0.05
    ) -> SimConfig:
        """This lab with typical sensor imperfections, scaled by ``noise`` and ``latency``:
        0.3 mm TCP noise, 2 mm / 0.01 rad camera noise, 5 ms state and 30 ms camera latency."""
        from dataclasses import replace

        return replace(
            self,
            state_noise=0.0003 * noise,
            camera_noise=0.002 * noise,
            camera_angle_noise=0.01 * noise,
            state_latency=0.005 * latency,
            camera_latency=0.03 * latency,
            drop_rate=drop_rate,
        )


@dataclass
class _Snapshot:
    stamp: float
    obs: np.ndarray  # Meta-World's 39-d observation
    hand_rot: np.ndarray  # hand body orientation (world)
    success: bool


def _small_rotation(rng: np.random.Generator, std: float) -> np.ndarray:
    if std <= 0:
        return np.eye(3)
    w = rng.normal(0.0, std, 3)
    return rpy_to_matrix(*w)


class TaskPhysics:
    """The simulation behind a :class:`SimRobot` on one Meta-World task."""

    def __init__(self, config: SimConfig) -> None:
        from legion.tasks.env import TaskEnv

        # Long enough for any number of subtasks; the runtime enforces the step limit.
        self.env = TaskEnv(
            config.task,
            obs_layout="full39",
            layout_mode=config.layout_mode,
            seed=config.seed,
            max_episode_steps=1_000_000,
        )
        self.name = self.env.task
        self.active = self.name

    @property
    def mw(self) -> Any:
        """The Meta-World env whose task is active (physics, mocap, action scale)."""
        return self.env.mw

    def reset(self, seed: int | None) -> np.ndarray:
        self.env.reset(seed=seed)
        return self.observation()

    def observation(self) -> np.ndarray:
        return np.asarray(self.env.full_obs, dtype=np.float64)

    def step(self, action: np.ndarray) -> bool:
        _, _, _, _, info = self.env.step(action)
        return bool(info["success"])

    def begin(self, instruction: str) -> str:
        return self.name

    def close(self) -> None:
        self.env.close()


class _Full39:
    obs_layout = "full39"


class ScenePhysics:
    """The simulation behind a :class:`SimRobot` on a long-horizon scene of
    :mod:`legion.compose`: one table with several objects, a Meta-World env per subtask, all
    simulating the same state. Each instruction is resolved to one of the scene's subtasks
    (:func:`~legion.deploy.agents.resolve_task` over the scene's subtasks), which becomes the
    active task: its objects and goal are what the camera reports, its success what the
    robot reports. Before every subtask but the first, the hand is brought home with the
    scene's scripted return-home (as ``legion compose`` does between subtasks)."""

    def __init__(self, config: SimConfig) -> None:
        try:
            from legion.compose.catalogue import scene_task_spec
            from legion.compose.executor import Executor
            from legion.compose.subtasks import scene_subtasks
        except ImportError as err:  # pragma: no cover - compose ships with LEGION
            raise LegionError(f"long-horizon scenes need legion.compose: {err}") from None
        from legion.tasks.catalogue import Catalogue

        self.tasks = scene_subtasks(config.task)
        self.executor = Executor(config.task, self.tasks, _Full39(), seed=config.seed)
        self.session = self.executor.session
        self.name = self.session.scene.name
        self.catalogue = Catalogue(
            tasks={f"{self.name}/{t}": scene_task_spec(self.name, t) for t in self.tasks}
        )
        self.seed = config.seed
        self.active = self.tasks[0]
        self._started = False
        self._grip = -1.0
        self._obs = np.zeros(39)

    @property
    def mw(self) -> Any:
        return self.session.envs[self.active]

    def reset(self, seed: int | None) -> np.ndarray:
        self.session.reset(self.seed if seed is None else seed)
        self.active = self.tasks[0]
        self._started = False
        self._grip = -1.0
        self._obs = np.asarray(self.mw.activate(), dtype=np.float64)
        return self._obs

    def observation(self) -> np.ndarray:
        return self._obs

    def step(self, action: np.ndarray) -> bool:
        full, _, _, _, info = self.mw.step(np.clip(action, -1.0, 1.0))
        self._obs = np.asarray(full, dtype=np.float64)
        self._grip = float(np.clip(action[3], -1.0, 1.0))
        return bool(info["success"])

    def begin(self, instruction: str) -> str:
        from legion.deploy.agents import resolve_task

        task = resolve_task(instruction, self.catalogue).split("/", 1)[1]
        if self._started:
            self.executor.return_home(self.mw, self._grip)
        self._started = True
        self.active = task
        self._obs = np.asarray(self.mw.activate(), dtype=np.float64)
        return f"{self.name}/{task}"

    def close(self) -> None:
        for env in self.session.envs.values():
            env.close()


class SimRobot:
    """A :class:`~legion.deploy.interface.Robot` on a Meta-World task or scene (see the
    module docstring)."""

    def __init__(self, config: SimConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.clock = clock
        self.physics: TaskPhysics | ScenePhysics = (
            ScenePhysics(config) if config.scene else TaskPhysics(config)
        )
        self.task = self.physics.name
        self._base_from_world = config.world_from_base.inverse()
        self._camera_from_world = config.world_from_camera.inverse()
        self._lock = threading.RLock()
        self.rng = np.random.default_rng(config.seed + 7919)
        self.reset()

    # ------------------------------------------------------------------ lifecycle

    def reset(self, seed: int | None = None) -> np.ndarray:
        """A new episode (a new layout unless ``layout_mode='fixed'``); clears the stop."""
        with self._lock:
            obs = self.physics.reset(seed)
            self.stopped = False
            self.stop_reasons: list[tuple[float, str]] = []
            self.commands: list[Command] = []
            self.subtasks: list[str] = []
            self.rejected = 0
            self.saturated = 0
            self.success = False
            self._frozen_at: float | None = None
            self._restart_sensors()
            return obs

    def _restart_sensors(self) -> None:
        """Forget what the sensors saw (a new episode or subtask) and take a fresh frame."""
        mw = self.physics.mw
        # The weld between the simulated hand and its target sags a few millimetres;
        # compensate so that a target at the current TCP holds the arm still.
        self._sag = np.array(mw.data.mocap_pos[0]) - self.physics.observation()[:3]
        self._history: deque[_Snapshot] = deque(maxlen=256)
        self._camera_out: tuple[tuple[Detection, ...], float] | None = None
        self._snapshot(False)

    def begin_subtask(self, instruction: str) -> None:
        """Called by the runtime before each subtask: a scene activates the subtask the
        instruction asks for (after bringing the hand home); a task does nothing."""
        with self._lock:
            name = self.physics.begin(instruction)
            self.subtasks.append(name)
            if self.config.scene:
                self.success = False
                self._restart_sensors()

    def _snapshot(self, success: bool) -> None:
        mw = self.physics.mw
        rot = quat_to_matrix(np.array(mw.data.body("hand").xquat))
        self._history.append(
            _Snapshot(self.clock(), self.physics.observation().copy(), rot, success)
        )

    def _at_age(self, latency: float) -> tuple[_Snapshot, float]:
        """The state a sensor with ``latency`` reports now, and when it was measured: the
        physics holds between steps, so a measurement at ``now - latency`` sees the last
        step before then."""
        if self._frozen_at is not None:
            measured = self._frozen_at - latency
        else:
            measured = self.clock() - latency
        for snap in reversed(self._history):
            if snap.stamp <= measured:
                return snap, measured
        return self._history[0], self._history[0].stamp

    def freeze_sensors(self) -> None:
        """Simulate a sensor fault: from now on every observation repeats the last one,
        with the same (ageing) timestamps."""
        with self._lock:
            self._frozen_at = self.clock()

    # ------------------------------------------------------------------ frames

    def tcp_pose_base(self, hand_world: np.ndarray, hand_rot_world: np.ndarray):
        """``(position, rotation)`` of the TCP in the base frame for a hand pose (world)."""
        eh = self.config.ee_from_hand
        r_ee = self._base_from_world.rotation @ hand_rot_world @ eh.rotation.T
        p_ee = self._base_from_world.apply(hand_world) - r_ee @ eh.translation
        return p_ee, r_ee

    def hand_world_from_tcp(self, p_ee: np.ndarray, r_ee: np.ndarray) -> np.ndarray:
        hand_base = p_ee + r_ee @ self.config.ee_from_hand.translation
        return self.config.world_from_base.apply(hand_base)

    # ------------------------------------------------------------------ Robot protocol

    def observe(self) -> RobotObservation:
        with self._lock:
            c = self.config
            snap, measured = self._at_age(c.state_latency)
            p_ee, r_ee = self.tcp_pose_base(snap.obs[:3], snap.hand_rot)
            if c.state_noise > 0:
                p_ee = p_ee + self.rng.normal(0.0, c.state_noise, 3)
            state = RobotState(
                p_ee,
                matrix_to_quat(r_ee),
                c.gripper.opening_from_sim(float(snap.obs[3])),
                measured,
            )
            cam = self._camera_frame()
            return RobotObservation(state, cam[0], cam[1], snap.success)

    def _camera_frame(self) -> tuple[tuple[Detection, ...], float]:
        c = self.config
        if self._camera_out is not None and (
            self._frozen_at is not None or self.rng.random() < c.drop_rate
        ):
            return self._camera_out
        snap, measured = self._at_age(c.camera_latency)
        o = snap.obs
        objs: list[tuple[str, int, np.ndarray, np.ndarray]] = [
            ("obj1", 0, o[4:7], o[7:11]),
        ]
        if np.any(o[11:18] != 0):  # Meta-World pads a missing second object with zeros
            objs.append(("obj2", 1, o[11:14], o[14:18]))
        objs.append(("goal", 2, o[36:39], np.array([1.0, 0.0, 0.0, 0.0])))
        dets = []
        for label, tag, pos, quat in objs:
            q = np.asarray(quat, dtype=np.float64)
            rot_w = quat_to_matrix(q) if np.linalg.norm(q) > 0.5 else np.eye(3)
            p_cam = self._camera_from_world.apply(pos)
            r_cam = self._camera_from_world.rotation @ rot_w
            if c.camera_noise > 0:
                p_cam = p_cam + self.rng.normal(0.0, c.camera_noise, 3)
            r_cam = r_cam @ _small_rotation(self.rng, c.camera_angle_noise)
            dets.append(Detection(label, p_cam, matrix_to_quat(r_cam), measured, tag))
        self._camera_out = (tuple(dets), measured)
        return self._camera_out

    def send(self, command: Command) -> None:
        with self._lock:
            if self.stopped:
                self.rejected += 1
                return
            self.commands.append(command)
            if not command.is_finite():
                # A real controller refuses a NaN target; so does this one (it holds).
                self.rejected += 1
                return
            r_cmd = quat_to_matrix(command.orientation)
            hand_target = self.hand_world_from_tcp(command.position, r_cmd) + self._sag
            mw = self.physics.mw
            delta = (hand_target - np.asarray(mw.data.mocap_pos[0])) / mw.action_scale
            if np.abs(delta).max() > 1.0:
                self.saturated += 1
            effort = self.config.gripper.effort_from_opening(float(command.gripper_opening))
            action = np.append(np.clip(delta, -1.0, 1.0), np.clip(effort, -1.0, 1.0))
            self.success = self.physics.step(action)
            self._snapshot(self.success)

    def stop(self, reason: str = "") -> None:
        with self._lock:
            self.stopped = True
            self.stop_reasons.append((self.clock(), reason))

    def close(self) -> None:
        self.physics.close()

    # ------------------------------------------------------------------ calibration data

    def calibration_pairs(
        self, n: int, noise: float = 0.002, seed: int = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(base_points, camera_points)``: a marker on the gripper measured at ``n``
        positions spread over the workspace, by the robot (exact) and by the camera (with
        ``noise`` m of Gaussian error): what a hand–eye calibration session records."""
        rng = np.random.default_rng(seed)
        lo, hi = (np.asarray(b) for b in SIM_WORKSPACE_WORLD)
        lo, hi = lo + [0.2, 0.05, 0.05], hi - [0.2, 0.1, 0.1]
        world = rng.uniform(lo, hi, (n, 3))
        base = self._base_from_world.apply(world)
        cam = self._camera_from_world.apply(world) + rng.normal(0.0, noise, (n, 3))
        return base, cam


def parse_sim_target(spec: str, catalogue=None) -> tuple[str, bool] | None:
    """``(name, is_scene)`` of a ``sim[:TASK|SCENE]`` robot spec (None for a bare ``sim``)."""
    from legion.tasks.catalogue import load_catalogue

    if spec == "sim":
        return None
    if not spec.startswith("sim:") or not spec[4:].strip():
        raise LegionError(f"bad robot {spec!r}: use sim, sim:TASK, sim:SCENE or remote:HOST:PORT")
    name = spec[4:].strip()
    cat = catalogue or load_catalogue()
    if name in cat:
        return cat.get(name).name, False
    scenes = _scene_names()
    if name in scenes:
        return name, True
    try:
        cat.get(name)
    except LegionError as err:
        hint = f"; scenes: {', '.join(scenes)}" if scenes else ""
        raise LegionError(f"{err}{hint}") from None
    return name, False


def _scene_names() -> list[str]:
    try:
        from legion.compose.scenes import builtin_scenes
    except ImportError:  # pragma: no cover - compose ships with LEGION
        return []
    return list(builtin_scenes())
