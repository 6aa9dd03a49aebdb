"""Sim2Real and Real2Sim: units, ranges and frames between the agent and the robot.

**Sim2Real** turns Meta-World's normalised action into a robot command. The action is first
bounded to the action space ``[-1, 1]⁴`` exactly as the simulator bounds it (so the robot
executes what the training environment would have; NaN stays NaN). The displacement
``a[:3] × action_scale`` (metres per control period, in the simulation's world frame) is
rotated into the base frame and added to the previous target; the gripper effort
``a[3]`` (−1 open, +1 close) becomes an opening in metres. Sim2Real enforces no safety
limit: the shield, which sees the command next, is the only authority on those.

**Real2Sim** rebuilds, from robot state and camera detections, the observation the agent was
trained on, in the simulation's world frame: Meta-World's 39-d vector (hand xyz, gripper
opening normalised as Meta-World does, two object poses, the previous frame, goal xyz) or
the paper's 12-d slice of it. An object not detected in a frame keeps its last position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from legion.deploy.calibration import Calibration
from legion.deploy.interface import Command, Detection, RobotObservation, RobotState
from legion.deploy.transforms import RigidTransform, matrix_to_quat, quat_to_matrix
from legion.errors import LegionError

#: Meta-World's action scale: one unit of action moves the hand target 1 cm per step.
META_WORLD_ACTION_SCALE = 0.01


class MissingDetection(LegionError):
    """An object the observation needs has never been detected."""


@dataclass(frozen=True)
class GripperSpec:
    """The real gripper's range and how it maps to Meta-World's gripper."""

    #: Fully open, metres between the fingers (Robotiq 2F-85: 0.085).
    max_opening: float = 0.085
    #: Force the gripper is commanded with (N); the shield caps it.
    force: float = 40.0
    #: Meta-World's normalised finger distance (observation index 3) when the fingers touch.
    sim_closed: float = 0.25

    def opening_from_effort(self, effort: float) -> float:
        """Meta-World's effort ``[-1, 1]`` → opening (m): −1 fully open, +1 closed."""
        return self.max_opening * (1.0 - effort) / 2.0

    def effort_from_opening(self, opening: float) -> float:
        return 1.0 - 2.0 * opening / self.max_opening

    def sim_from_opening(self, opening: float) -> float:
        """Opening (m) → Meta-World's observation ``[sim_closed, 1]`` (clipped to [0, 1])."""
        g = self.sim_closed + (1.0 - self.sim_closed) * opening / self.max_opening
        return float(np.clip(g, 0.0, 1.0))

    def opening_from_sim(self, g: float) -> float:
        frac = (g - self.sim_closed) / (1.0 - self.sim_closed)
        return float(self.max_opening * np.clip(frac, 0.0, 1.0))


@dataclass(frozen=True)
class ActionMapping:
    """How Meta-World's actions become metres and gripper openings."""

    #: Metres per control period for one unit of action (Meta-World's 1/100).
    action_scale: float = META_WORLD_ACTION_SCALE
    gripper: GripperSpec = GripperSpec()


@dataclass(frozen=True)
class ObservationMapping:
    """Which detections fill Meta-World's object and goal slots."""

    #: Labels of the detections that fill the first and second object slot (None: empty,
    #: zeros, as Meta-World pads tasks with one object).
    objects: tuple[str | None, str | None] = ("obj1", "obj2")
    #: Label of the goal marker, or None to use ``goal_position``.
    goal: str | None = "goal"
    #: A fixed goal in the simulation's world frame, when no marker gives one.
    goal_position: tuple[float, float, float] | None = None
    #: Labels that must have been seen before the agent may act.
    required: tuple[str, ...] = ("obj1", "goal")


class Sim2Real:
    """Agent actions → robot commands (see the module docstring)."""

    def __init__(
        self, calibration: Calibration, period: float, mapping: ActionMapping | None = None
    ) -> None:
        if period <= 0:
            raise LegionError(f"the control period must be positive, got {period}")
        self.calibration = calibration
        self.period = float(period)
        self.mapping = mapping or ActionMapping()

    def displacement(self, action: np.ndarray) -> np.ndarray:
        """The TCP displacement (m, base frame) for one control period."""
        d_world = np.clip(np.asarray(action, dtype=np.float64)[:3], -1.0, 1.0)
        d_world = d_world * self.mapping.action_scale
        return self.calibration.base_from_world.apply_vector(d_world)

    def action_from_displacement(self, displacement_base: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`displacement` (the 3 position components)."""
        d_world = self.calibration.world_from_base.apply_vector(displacement_base)
        return d_world / self.mapping.action_scale

    def command(
        self,
        action: np.ndarray,
        previous_target: np.ndarray,
        orientation: np.ndarray,
        *,
        seq: int = 0,
        stamp: float = 0.0,
    ) -> Command:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        d = self.displacement(a)
        g = self.mapping.gripper
        return Command(
            position=np.asarray(previous_target, dtype=np.float64) + d,
            orientation=orientation,
            velocity=d / self.period,
            gripper_opening=g.opening_from_effort(float(a[3])),
            gripper_force=g.force,
            seq=seq,
            stamp=stamp,
        )


def _pose_matrix(position: np.ndarray, quat: np.ndarray) -> RigidTransform:
    return RigidTransform(quat_to_matrix(quat), position)


class Real2Sim:
    """Robot observations → the agent's observation vector (see the module docstring)."""

    def __init__(
        self,
        calibration: Calibration,
        mapping: ObservationMapping | None = None,
        gripper: GripperSpec | None = None,
    ) -> None:
        self.calibration = calibration
        self.mapping = mapping or ObservationMapping()
        self.gripper = gripper or GripperSpec()
        self._world_from_base = calibration.world_from_base
        self._world_from_camera = self._world_from_base @ calibration.base_from_camera_corrected
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame and the last-seen objects (a new subtask)."""
        self._prev: np.ndarray | None = None
        self._last_seen: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}

    def reset_history(self) -> None:
        """Forget only the previous frame (the next observation starts a new episode)."""
        self._prev = None

    # ------------------------------------------------------------------ pieces

    def hand_world(self, state: RobotState) -> np.ndarray:
        """The simulation's hand point, world frame, from the robot's TCP pose."""
        r_ee = quat_to_matrix(state.orientation)
        hand_base = state.position + r_ee @ self.calibration.ee_from_hand.translation
        return self._world_from_base.apply(hand_base)

    def object_world(self, det: Detection) -> tuple[np.ndarray, np.ndarray]:
        """``(position, quaternion wxyz)`` of a detected object in the world frame."""
        camera_from_object = _pose_matrix(det.position, det.orientation)
        tag = self.calibration.tag_from_object.get(det.label)
        if tag is not None:
            camera_from_object = camera_from_object @ tag
        world = self._world_from_camera @ camera_from_object
        return world.translation.copy(), matrix_to_quat(world.rotation)

    def last_seen(self, label: str) -> tuple[np.ndarray, np.ndarray, float] | None:
        """``(position, quaternion, stamp)`` of the newest sighting of ``label``."""
        return self._last_seen.get(label)

    def update(self, obs: RobotObservation) -> None:
        for det in obs.detections:
            if not (np.isfinite(det.position).all() and np.isfinite(det.orientation).all()):
                continue
            old = self._last_seen.get(det.label)
            if old is None or det.stamp >= old[2]:
                pos, quat = self.object_world(det)
                self._last_seen[det.label] = (pos, quat, det.stamp)

    def missing(self) -> list[str]:
        """Required labels never seen so far."""
        return [lab for lab in self.mapping.required if lab not in self._last_seen]

    # ------------------------------------------------------------------ the vector

    def full39(self, obs: RobotObservation) -> np.ndarray:
        """Meta-World's 39-d observation (float64) rebuilt from ``obs``."""
        self.update(obs)
        missing = self.missing()
        if missing:
            raise MissingDetection(
                f"required object(s) {missing} not detected yet; detected: "
                f"{sorted(self._last_seen) or 'nothing'} (check the camera, the tags and "
                "ObservationMapping's labels)"
            )
        cur = np.zeros(18)
        cur[0:3] = self.hand_world(obs.state)
        cur[3] = self.gripper.sim_from_opening(obs.state.gripper_opening)
        for slot, label in enumerate(self.mapping.objects):
            seen = self._last_seen.get(label) if label else None
            if seen is not None:
                base = 4 + 7 * slot
                cur[base : base + 3] = seen[0]
                cur[base + 3 : base + 7] = seen[1]
        out = np.zeros(39)
        out[:18] = cur
        out[18:36] = cur if self._prev is None else self._prev
        self._prev = cur
        out[36:39] = self.goal_world()
        return out

    def goal_world(self) -> np.ndarray:
        m = self.mapping
        if m.goal and m.goal in self._last_seen:
            return self._last_seen[m.goal][0]
        if m.goal_position is not None:
            return np.asarray(m.goal_position, dtype=np.float64)
        raise MissingDetection(
            f"no goal: marker {m.goal!r} not detected and no fixed goal_position configured"
        )

    def observation(self, obs: RobotObservation, layout: str) -> np.ndarray:
        """The observation of ``layout`` (``paper12`` or ``full39``) as float32, as the
        training environment produced it."""
        from legion.tasks.env import check_obs_layout, select_obs

        return select_obs(self.full39(obs), check_obs_layout(layout)).astype(np.float32)
