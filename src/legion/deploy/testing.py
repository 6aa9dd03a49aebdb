"""A kinematic stand-in robot for tests of the runtime, the shield and bridge integrations.

:class:`PointRobot` has no physics: its TCP is wherever the last command put it, its camera
always sees the same objects, and faults can be switched on (frozen timestamps, NaN state).
It records every command it receives and every stop, so a test can check what reached the
robot, when. Faults: :meth:`PointRobot.freeze` (timestamps stop), ``nan_state``, ``blocked``
(commands arrive, the arm does not move).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from legion.deploy.interface import Command, Detection, RobotObservation, RobotState


class PointRobot:
    """A :class:`~legion.deploy.interface.Robot` whose TCP jumps to each target."""

    def __init__(
        self,
        position=(0.0, 0.0, 0.3),
        detections: dict[str, tuple[float, float, float]] | None = None,
        clock: Callable[[], float] = time.monotonic,
        gripper_opening: float = 0.08,
    ) -> None:
        self.clock = clock
        self.position = np.array(position, dtype=np.float64)
        self.orientation = np.array([1.0, 0.0, 0.0, 0.0])
        self.gripper_opening = float(gripper_opening)
        self.detections = detections or {"obj1": (0.1, 0.0, 0.5), "goal": (0.0, 0.1, 0.5)}
        self.commands: list[tuple[float, Command]] = []
        self.stops: list[tuple[float, str]] = []
        self.rejected = 0
        self.frozen_at: float | None = None
        self.nan_state = False
        #: The arm is blocked (in collision, faulted): commands arrive but it does not move.
        self.blocked = False
        self.success_after: int | None = None
        self._lock = threading.Lock()

    @property
    def stopped(self) -> bool:
        return bool(self.stops)

    def freeze(self) -> None:
        """From now on observations carry the current timestamp for ever (a dead sensor)."""
        self.frozen_at = self.clock()

    def observe(self) -> RobotObservation:
        with self._lock:
            now = self.clock() if self.frozen_at is None else self.frozen_at
            pos = np.full(3, np.nan) if self.nan_state else self.position
            state = RobotState(pos, self.orientation, self.gripper_opening, now)
            dets = tuple(
                Detection(label, np.array(p), stamp=now) for label, p in self.detections.items()
            )
            success = None
            if self.success_after is not None:
                success = len(self.commands) >= self.success_after
            return RobotObservation(state, dets, now, success)

    def send(self, command: Command) -> None:
        with self._lock:
            if self.stops:
                self.rejected += 1
                return
            self.commands.append((self.clock(), command))
            if command.is_finite() and not self.blocked:
                self.position = np.array(command.position)
                self.gripper_opening = float(command.gripper_opening)

    def stop(self, reason: str = "") -> None:
        with self._lock:
            self.stops.append((self.clock(), reason))
