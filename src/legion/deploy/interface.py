"""What flows between the agent, the runtime and a robot: robot state, detections, commands,
and the two protocols, :class:`Robot` and :class:`Agent`.

Units and frames on the robot side: metres, seconds, newtons; positions and orientations in
the robot's **base** frame (robot state, commands) or the **camera** frame (detections);
quaternions ``(w, x, y, z)``. Timestamps are seconds on the robot's monotonic clock
(``time.monotonic()`` on the host that measured them; the network bridge converts them to
the agent host's clock).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)


def _arr(x: Any, n: int) -> np.ndarray:
    a = np.array(x, dtype=np.float64).reshape(n)
    a.setflags(write=False)
    return a


def _floats(a: np.ndarray) -> list[float | None]:
    """JSON-safe floats: NaN and inf become ``None`` (JSON has no NaN)."""
    return [float(v) if math.isfinite(v) else None for v in np.asarray(a, dtype=np.float64)]


def _num(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _vec(x: Any, n: int) -> np.ndarray:
    return _arr([_num(v) for v in x], n)


@dataclass(frozen=True)
class RobotState:
    """The arm's proprioception: end-effector (the robot's TCP) pose in the base frame and
    the gripper's opening."""

    position: np.ndarray  # (3,) m, base frame
    orientation: np.ndarray  # (4,) wxyz, base frame
    gripper_opening: float  # m between the fingers
    stamp: float  # s, when it was measured

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _arr(self.position, 3))
        object.__setattr__(self, "orientation", _arr(self.orientation, 4))

    def is_finite(self) -> bool:
        return bool(
            np.isfinite(self.position).all()
            and np.isfinite(self.orientation).all()
            and math.isfinite(self.gripper_opening)
            and math.isfinite(self.stamp)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "position": _floats(self.position),
            "orientation": _floats(self.orientation),
            "gripper_opening": _floats([self.gripper_opening])[0],
            "stamp": self.stamp,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotState:
        return cls(
            _vec(d["position"], 3),
            _vec(d["orientation"], 4),
            _num(d["gripper_opening"]),
            _num(d["stamp"]),
        )


@dataclass(frozen=True)
class Detection:
    """One object seen by the camera (e.g. an AprilTag), in the camera frame."""

    label: str  # which object ("obj1", "obj2", "goal", ...)
    position: np.ndarray  # (3,) m, camera frame
    orientation: np.ndarray = field(default_factory=lambda: np.array(IDENTITY_QUAT))
    stamp: float = 0.0
    tag_id: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _arr(self.position, 3))
        object.__setattr__(self, "orientation", _arr(self.orientation, 4))

    def to_dict(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "position": _floats(self.position),
            "orientation": _floats(self.orientation),
            "stamp": self.stamp,
            "tag_id": self.tag_id,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Detection:
        return cls(
            str(d["label"]),
            _vec(d["position"], 3),
            _vec(d.get("orientation", IDENTITY_QUAT), 4),
            _num(d.get("stamp", 0.0)),
            d.get("tag_id"),
        )


@dataclass(frozen=True)
class RobotObservation:
    """Everything a robot reports in one ``observe()``."""

    state: RobotState
    detections: tuple[Detection, ...] = ()
    #: When the camera's latest frame was taken (even if it saw no object); None: no camera.
    camera_stamp: float | None = None
    #: Task success when the robot side can tell (a simulator, a lab's checker); else None.
    success: bool | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state.to_dict(),
            "detections": [d.to_dict() for d in self.detections],
            "camera_stamp": self.camera_stamp,
            "success": self.success,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotObservation:
        cam = d.get("camera_stamp")
        succ = d.get("success")
        return cls(
            RobotState.from_dict(d["state"]),
            tuple(Detection.from_dict(x) for x in d.get("detections", [])),
            None if cam is None else float(cam),
            None if succ is None else bool(succ),
        )

    def shifted(self, offset: float) -> RobotObservation:
        """The same observation with every timestamp moved by ``offset`` seconds (to another
        host's clock)."""
        from dataclasses import replace

        return RobotObservation(
            replace(self.state, stamp=self.state.stamp + offset),
            tuple(replace(d, stamp=d.stamp + offset) for d in self.detections),
            None if self.camera_stamp is None else self.camera_stamp + offset,
            self.success,
        )


@dataclass(frozen=True)
class Command:
    """One control-period command: an end-effector target and the gripper's.

    ``position`` is the absolute TCP target in the base frame; ``velocity`` the feed-forward
    (the displacement from the previous target divided by the control period) for
    controllers that take one. A robot treats the command as a position target: when no new
    command arrives it holds the last target.
    """

    position: np.ndarray  # (3,) m, base frame
    orientation: np.ndarray  # (4,) wxyz, base frame (held from the subtask's start)
    velocity: np.ndarray  # (3,) m/s, base frame
    gripper_opening: float  # m
    gripper_force: float  # N
    seq: int = 0
    stamp: float = 0.0  # when the runtime issued it (agent host's clock)

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _arr(self.position, 3))
        object.__setattr__(self, "orientation", _arr(self.orientation, 4))
        object.__setattr__(self, "velocity", _arr(self.velocity, 3))

    def is_finite(self) -> bool:
        return bool(
            np.isfinite(self.position).all()
            and np.isfinite(self.orientation).all()
            and np.isfinite(self.velocity).all()
            and math.isfinite(self.gripper_opening)
            and math.isfinite(self.gripper_force)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "position": _floats(self.position),
            "orientation": _floats(self.orientation),
            "velocity": _floats(self.velocity),
            "gripper_opening": _floats([self.gripper_opening])[0],
            "gripper_force": _floats([self.gripper_force])[0],
            "seq": self.seq,
            "stamp": self.stamp,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Command:
        return cls(
            _vec(d["position"], 3),
            _vec(d["orientation"], 4),
            _vec(d["velocity"], 3),
            _num(d["gripper_opening"]),
            _num(d["gripper_force"]),
            int(d.get("seq", 0)),
            _num(d.get("stamp", 0.0)),
        )


@runtime_checkable
class Robot(Protocol):
    """A robot the runtime can drive. Implementations must make ``stop`` safe to call from
    any thread at any time (also while ``observe`` or ``send`` run), and must hold position
    when no command arrives."""

    def observe(self) -> RobotObservation:
        """The latest robot state and camera detections (does not block for long)."""
        ...

    def send(self, command: Command) -> None:
        """Move toward ``command`` (a position target held until the next one)."""
        ...

    def stop(self, reason: str = "") -> None:
        """Stop now and hold; ignore further commands until the operator re-enables."""
        ...

    # Optional: ``begin_subtask(instruction: str) -> None``, called before each subtask
    # while the robot is at rest (a simulated scene activates the subtask; a lab may switch
    # which tags mark the subtask's objects and goal).


@runtime_checkable
class Agent(Protocol):
    """A policy the runtime can deploy.

    ``obs_layout`` is the observation it was trained on, ``"paper12"`` (hand xyz, two object
    positions, goal xyz) or ``"full39"`` (Meta-World's 39-d observation); the runtime
    reconstructs exactly that vector, in the simulation's world frame, from robot state and
    detections. ``act`` returns Meta-World's 4-d action: end-effector displacement in
    ``[-1, 1]`` per axis (× the action scale, 1 cm by default, per control period) and the
    gripper effort (−1 open, +1 close). ``reset`` starts a new subtask.

    An agent may also define ``prepare(instruction)``: the runtime calls it after ``reset``
    and before the subtask's control loop starts, with the robot at rest and the watchdog
    not armed — the place for work too slow for a control period (embedding a new
    instruction, a first forward pass that initialises a GPU).
    """

    obs_layout: str

    def reset(self) -> None: ...

    def act(self, observation: np.ndarray, instruction: str) -> np.ndarray: ...


def as_action(x: Any) -> np.ndarray | None:
    """``x`` as a float64 4-vector, or None when it is not one (wrong shape or type)."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if a.shape not in ((4,), (1, 4)):
        return None
    return a.reshape(4)


def detections_by_label(detections: Sequence[Detection]) -> dict[str, Detection]:
    """The newest detection of each label."""
    out: dict[str, Detection] = {}
    for d in detections:
        if d.label not in out or d.stamp >= out[d.label].stamp:
            out[d.label] = d
    return out
