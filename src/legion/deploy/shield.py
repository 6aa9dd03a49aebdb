"""The safety shield: the last stage before the robot, always on.

Every command the runtime sends passes :meth:`SafetyShield.filter`, which guarantees, for the
sequence of TCP targets ``p_k`` it lets through (``d_k = p_k - p_{k-1}``, one control
period ``T`` apart, ``d_0 = 0`` at the subtask's start):

* every number is finite (NaN/inf proposals are replaced by a braking step);
* speed: ``|d_k| ≤ v_max T``;
* acceleration: ``|d_k - d_{k-1}| ≤ a_max T²``;
* every target lies inside the workspace box and outside every keep-out box, and so does
  the whole straight path to it *and the braking path after it*: from ``p_k`` the robot can
  still stop, decelerating at ``a_max``, without leaving the workspace or touching a
  keep-out zone. This is what makes the guarantee hold for ever: braking is always a valid
  next step, so the shield never has to choose between the acceleration limit and the walls;
* gripper opening within ``[min_opening, max_opening]``, force within ``[0, max_force]``.

:meth:`SafetyShield.check` (called every period before the agent acts) stops the robot when
the robot state is NaN/inf or stale, the camera stream is stale, the measured TCP has left
the workspace, or the loop overran too many periods in a row. Each intervention is reported
(kind, reason, what was asked, what was sent) to a callback that the runtime logs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from legion.deploy.interface import Command, RobotObservation, RobotState
from legion.errors import LegionError

#: Numerical slack of the geometric checks (metres).
GEOM_TOL = 1e-9


# --------------------------------------------------------------------------- boxes


@dataclass(frozen=True)
class Box:
    """An oriented box in the robot's base frame: points ``p`` with
    ``|rotation.T @ (p - center)| ≤ half_size`` per axis."""

    center: np.ndarray
    half_size: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    name: str = ""

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=np.float64).reshape(3)
        h = np.asarray(self.half_size, dtype=np.float64).reshape(3)
        r = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        if not (np.isfinite(c).all() and np.isfinite(h).all() and (h > 0).all()):
            raise LegionError(f"box {self.name or ''}: needs a finite centre and positive size")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "half_size", h)
        object.__setattr__(self, "rotation", r)

    @classmethod
    def from_bounds(cls, lower: Sequence[float], upper: Sequence[float], name: str = "") -> Box:
        lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not (hi > lo).all():
            raise LegionError(f"box {name!r}: 'min' must be below 'max' on every axis")
        return cls((lo + hi) / 2, (hi - lo) / 2, np.eye(3), name)

    def transformed(self, a_from_b) -> Box:
        """The same box expressed in frame ``a`` (``a_from_b``: a RigidTransform)."""
        return Box(
            a_from_b.apply(self.center),
            self.half_size,
            a_from_b.rotation @ self.rotation,
            self.name,
        )

    def local(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.float64) - self.center) @ self.rotation

    def contains(self, p: np.ndarray, tol: float = GEOM_TOL) -> bool:
        return bool((np.abs(self.local(p)) <= self.half_size + tol).all())

    def clip(self, p: np.ndarray) -> np.ndarray:
        """The point of the box nearest to ``p`` along the box's own axes."""
        q = np.clip(self.local(p), -self.half_size, self.half_size)
        return self.center + self.rotation @ q

    def intersects_segment(self, p0: np.ndarray, p1: np.ndarray, tol: float = GEOM_TOL) -> bool:
        """Does the closed segment ``p0``–``p1`` touch the (closed) box? (slab method)"""
        a, b = self.local(p0), self.local(p1)
        d = b - a
        t0, t1 = 0.0, 1.0
        h = self.half_size + tol
        for i in range(3):
            if abs(d[i]) < 1e-15:
                if abs(a[i]) > h[i]:
                    return False
                continue
            lo, hi = (-h[i] - a[i]) / d[i], (h[i] - a[i]) / d[i]
            if lo > hi:
                lo, hi = hi, lo
            t0, t1 = max(t0, lo), min(t1, hi)
            if t0 > t1:
                return False
        return True

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "center": self.center.tolist(),
            "half_size": self.half_size.tolist(),
            "rotation": self.rotation.tolist(),
        }


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class ShieldConfig:
    """The limits the shield enforces (SI units, robot base frame)."""

    workspace: Box
    keep_out: tuple[Box, ...] = ()
    #: TCP speed limit (m/s). The default passes Meta-World's whole action range at 20 Hz
    #: (1 cm per axis per period: 0.35 m/s diagonally); lower it for first trials.
    max_speed: float = 0.35
    #: TCP acceleration limit (m/s²).
    max_accel: float = 5.0
    min_gripper_opening: float = 0.0
    max_gripper_opening: float = 0.085
    #: Gripper force cap (N).
    max_gripper_force: float = 60.0
    #: Robot state older than this (s) stops the robot.
    state_stale_after: float = 0.1
    #: A camera frame older than this (s) stops the robot (when the robot has a camera).
    camera_stale_after: float = 0.5
    #: This many overrun periods in a row stop the robot.
    max_consecutive_overruns: int = 3
    #: Target further than this (m) from the measured TCP stops the robot (it is not
    #: following: blocked, in collision, faulted); None disables the check.
    max_tracking_error: float | None = 0.15
    #: A measured TCP this far (m) outside the workspace stops the robot.
    workspace_exit_margin: float = 0.03

    def __post_init__(self) -> None:
        for name in (
            "max_speed",
            "max_accel",
            "max_gripper_opening",
            "max_gripper_force",
            "state_stale_after",
            "camera_stale_after",
            "workspace_exit_margin",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise LegionError(f"shield setting {name!r} must be a non-negative number, got {v}")
        if self.max_speed <= 0 or self.max_accel <= 0:
            raise LegionError("shield settings 'max_speed' and 'max_accel' must be positive")
        if not 0 <= self.min_gripper_opening <= self.max_gripper_opening:
            raise LegionError("shield setting 'min_gripper_opening' must be in [0, max]")
        if self.max_consecutive_overruns < 1:
            raise LegionError("shield setting 'max_consecutive_overruns' must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["workspace"] = self.workspace.to_dict()
        d["keep_out"] = [b.to_dict() for b in self.keep_out]
        return d


SHIELD_FIELDS = (
    "max_speed",
    "max_accel",
    "min_gripper_opening",
    "max_gripper_opening",
    "max_gripper_force",
    "state_stale_after",
    "camera_stale_after",
    "max_consecutive_overruns",
    "max_tracking_error",
    "workspace_exit_margin",
)


def _parse_box(entry: Any, where: str, world_to_base) -> Box:
    if not isinstance(entry, dict) or "min" not in entry or "max" not in entry:
        raise LegionError(f"{where}: must be a table with 'min', 'max' (and optional 'frame')")
    bad = set(entry) - {"min", "max", "frame", "name"}
    if bad:
        raise LegionError(f"{where}: unknown field(s) {sorted(bad)}")
    frame = entry.get("frame", "base")
    try:
        box = Box.from_bounds(entry["min"], entry["max"], str(entry.get("name", "")))
    except (TypeError, ValueError) as err:
        raise LegionError(f"{where}: 'min' and 'max' must be 3 numbers each ({err})") from None
    except LegionError as err:
        raise LegionError(f"{where}: {err}") from None
    if frame == "base":
        return box
    if frame == "world":
        if world_to_base is None:
            raise LegionError(f"{where}: frame 'world' needs a calibration (base_from_world)")
        return box.transformed(world_to_base)
    raise LegionError(f"{where}: field 'frame' must be 'base' or 'world', got {frame!r}")


def parse_shield_config(data: dict[str, Any], source: str, base_from_world=None) -> ShieldConfig:
    """A :class:`ShieldConfig` from a mapping (a YAML/JSON file's content). Boxes are given
    as ``{min: [x, y, z], max: [x, y, z], frame: base|world}``."""
    bad = set(data) - {"workspace", "keep_out", *SHIELD_FIELDS}
    if bad:
        raise LegionError(f"{source}: unknown field(s) {sorted(bad)}")
    if "workspace" not in data:
        raise LegionError(f"{source}: field 'workspace' is required (the box the TCP must stay in)")
    ws = _parse_box(data["workspace"], f"{source}: field 'workspace'", base_from_world)
    ko_raw = data.get("keep_out") or []
    if not isinstance(ko_raw, list):
        raise LegionError(f"{source}: field 'keep_out' must be a list of boxes")
    ko = tuple(
        _parse_box(b, f"{source}: field 'keep_out[{i}]'", base_from_world)
        for i, b in enumerate(ko_raw)
    )
    kwargs = {k: data[k] for k in SHIELD_FIELDS if k in data}
    try:
        return ShieldConfig(workspace=ws, keep_out=ko, **kwargs)
    except LegionError as err:
        raise LegionError(f"{source}: {err}") from None


def load_shield_config(path: str | Path, base_from_world=None) -> ShieldConfig:
    from legion.deploy.calibration import _load_mapping

    path = Path(path)
    return parse_shield_config(_load_mapping(path), str(path), base_from_world)


# --------------------------------------------------------------------------- shield


@dataclass(frozen=True)
class Intervention:
    """One thing the shield changed or stopped, and why."""

    kind: str  # non_finite, workspace, keep_out, speed, acceleration, gripper, stale, ...
    reason: str
    action: str  # clip | brake | hold | stop
    requested: list[float | None] | None = None
    applied: list[float] | None = None
    stamp: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def braking_distance(step: float, delta: float) -> float:
    """Distance covered after a step of length ``step`` while each next step shrinks by
    ``delta`` until zero: ``Σ_{j≥1} max(step - j·delta, 0)``."""
    if step <= 0:
        return 0.0
    n = math.floor(step / delta)
    return n * step - delta * n * (n + 1) / 2.0


class Shield(Protocol):
    """What the runtime needs from a shield (the real one is :class:`SafetyShield`)."""

    @property
    def target(self) -> np.ndarray | None:
        """The last target let through (base frame): Sim2Real adds the next step to it."""
        ...

    def start(self, state: RobotState) -> None: ...

    def check(self, obs: RobotObservation, now: float, overran: bool) -> str | None: ...

    def filter(self, proposal: Command | None, state: RobotState) -> Command | None: ...


def _unit(v: np.ndarray) -> tuple[np.ndarray, float]:
    n = float(np.linalg.norm(v))
    return (v / n if n > 0 else np.zeros(3)), n


class SafetyShield:
    """Enforces a :class:`ShieldConfig` (see the module docstring)."""

    #: Fractions tried, from the proposal back to braking, when the braking path is blocked.
    _LAMBDAS = (1.0, 0.8, 0.6, 0.4, 0.2, 0.1, 0.05, 0.0)

    def __init__(
        self,
        config: ShieldConfig,
        period: float,
        on_intervention: Callable[[Intervention], None] | None = None,
    ) -> None:
        if not (period > 0 and math.isfinite(period)):
            raise LegionError(f"the control period must be positive, got {period}")
        self.config = config
        self.period = float(period)
        self.max_step = config.max_speed * self.period
        self.max_dstep = config.max_accel * self.period**2
        self.on_intervention = on_intervention
        self._target: np.ndarray | None = None
        self._step = np.zeros(3)
        self._gripper = (config.max_gripper_opening, 0.0)
        self._orientation = np.array([1.0, 0.0, 0.0, 0.0])
        self._overruns = 0
        self._now = 0.0

    # ------------------------------------------------------------------ state

    @property
    def target(self) -> np.ndarray | None:
        """The last target let through (base frame)."""
        return None if self._target is None else self._target.copy()

    @property
    def last_step(self) -> np.ndarray:
        return self._step.copy()

    def _report(self, kind: str, reason: str, action: str, requested=None, applied=None) -> None:
        if self.on_intervention is not None:
            req = (
                None
                if requested is None
                else [float(x) if math.isfinite(x) else None for x in np.ravel(requested)]
            )
            app = None if applied is None else [float(x) for x in np.ravel(applied)]
            self.on_intervention(Intervention(kind, reason, action, req, app, self._now))

    def free(self, p: np.ndarray) -> str | None:
        """Why the point ``p`` is not allowed (None when it is)."""
        if not self.config.workspace.contains(p):
            return "outside the workspace"
        for i, box in enumerate(self.config.keep_out):
            if box.contains(p):
                return f"inside keep-out zone {box.name or i}"
        return None

    def start(self, state: RobotState) -> None:
        """Begin a subtask from the measured TCP pose, at rest: the first target is where the
        robot is (for a position-controlled arm: hold here). Raises :class:`LegionError` when
        the robot is not in a safe place."""
        if not state.is_finite():
            raise LegionError("the robot state contains NaN or inf; not starting")
        why = self.free(state.position)
        if why:
            raise LegionError(
                f"the robot's TCP at {np.round(state.position, 4).tolist()} (base frame) is "
                f"{why}; move it into the workspace before deploying"
            )
        self._target = state.position.copy()
        self._step = np.zeros(3)
        self._orientation = state.orientation.copy()
        g = float(
            np.clip(
                state.gripper_opening,
                self.config.min_gripper_opening,
                self.config.max_gripper_opening,
            )
        )
        self._gripper = (g, 0.0)
        self._overruns = 0

    # ------------------------------------------------------------------ observation checks

    def check(self, obs: RobotObservation, now: float, overran: bool = False) -> str | None:
        """A reason to stop the robot now, or None. Call once per period, before acting."""
        self._now = now
        c = self.config
        self._overruns = self._overruns + 1 if overran else 0
        why = None
        if self._overruns >= c.max_consecutive_overruns:
            why = ("overrun", f"the control loop overran {self._overruns} periods in a row")
        elif not obs.state.is_finite():
            why = ("non_finite", "the robot state contains NaN or inf")
        elif now - obs.state.stamp > c.state_stale_after:
            age = now - obs.state.stamp
            why = (
                "stale",
                f"robot state is {age * 1e3:.0f} ms old (limit {c.state_stale_after * 1e3:.0f} ms)",
            )
        elif obs.state.stamp - now > max(c.state_stale_after, 0.05):
            why = ("clock", "robot state is stamped in the future: are the clocks in step?")
        elif obs.camera_stamp is not None and now - obs.camera_stamp > c.camera_stale_after:
            age = now - obs.camera_stamp
            why = (
                "stale",
                f"camera frame is {age * 1e3:.0f} ms old (limit "
                f"{c.camera_stale_after * 1e3:.0f} ms)",
            )
        else:
            p = obs.state.position
            ws = c.workspace
            out = np.abs(ws.local(p)) - ws.half_size
            if (out > c.workspace_exit_margin).any():
                why = (
                    "workspace",
                    f"the measured TCP {np.round(p, 4).tolist()} is "
                    f"{out.max() * 100:.1f} cm outside the workspace",
                )
        if why is None:
            return None
        self._report(why[0], why[1], "stop")
        return why[1]

    # ------------------------------------------------------------------ command filter

    def _path_ok(self, start: np.ndarray, step: np.ndarray) -> str | None:
        """Is the path from ``start`` through ``start + step`` and on, braking, allowed?"""
        u, s = _unit(step)
        end = start + u * (s + braking_distance(s, self.max_dstep))
        if not self.config.workspace.contains(end):
            return "workspace"
        for box in self.config.keep_out:
            if box.intersects_segment(start, end):
                return "keep_out"
        return None

    def _limits_ok(self, step: np.ndarray) -> bool:
        return bool(
            np.isfinite(step).all()
            and np.linalg.norm(step) <= self.max_step * (1 + 1e-12) + 1e-15
            and np.linalg.norm(step - self._step) <= self.max_dstep * (1 + 1e-12) + 1e-15
        )

    def brake_step(self) -> np.ndarray:
        """The braking step: the last step shortened by the acceleration limit."""
        u, s = _unit(self._step)
        return u * max(s - self.max_dstep, 0.0)

    def filter(self, proposal: Command | None, state: RobotState) -> Command | None:
        """The command to send instead of ``proposal`` (None: stop the robot)."""
        if self._target is None:
            raise LegionError("SafetyShield.filter called before start()")
        c = self.config
        prev = self._target
        brake = self.brake_step()
        if proposal is None or not proposal.is_finite():
            self._report(
                "non_finite",
                "the proposed command contains NaN or inf (or the agent gave no valid action)",
                "brake",
                None if proposal is None else proposal.position,
            )
            step = brake
            opening, force = self._gripper
        else:
            want = proposal.position
            target = c.workspace.clip(want)
            if not np.allclose(target, want, rtol=0, atol=1e-12):
                self._report(
                    "workspace",
                    "target outside the workspace: clipped to its box",
                    "clip",
                    want,
                    target,
                )
            step = target - prev
            u, s = _unit(step)
            if s > self.max_step:
                step = u * self.max_step
                self._report(
                    "speed",
                    f"speed {s / self.period:.3g} m/s over the limit {c.max_speed:g} m/s",
                    "clip",
                    want,
                    prev + step,
                )
            dv = step - self._step
            dn = float(np.linalg.norm(dv))
            if dn > self.max_dstep:
                step = self._step + dv * (self.max_dstep / dn)
                self._report(
                    "acceleration",
                    f"acceleration {dn / self.period**2:.3g} m/s² "
                    f"over the limit {c.max_accel:g} m/s²",
                    "clip",
                    want,
                    prev + step,
                )
            blocked = self._path_ok(prev, step)
            if blocked:
                for lam in self._LAMBDAS[1:]:
                    cand = brake + lam * (step - brake)
                    if self._path_ok(prev, cand) is None:
                        break
                what = "the workspace boundary" if blocked == "workspace" else "a keep-out zone"
                self._report(
                    blocked,
                    f"the path (with braking distance) would reach {what}: "
                    f"slowed to {lam:.0%} of the allowed step",
                    "brake" if lam == 0 else "clip",
                    want,
                    prev + cand,
                )
                step = cand
            opening = float(proposal.gripper_opening)
            force = float(proposal.gripper_force)
            o2 = float(np.clip(opening, c.min_gripper_opening, c.max_gripper_opening))
            f2 = float(np.clip(force, 0.0, c.max_gripper_force))
            if o2 != opening or f2 != force:
                self._report(
                    "gripper",
                    f"gripper opening {opening:.4g} m / force {force:.4g} N outside the limits",
                    "clip",
                    [opening, force],
                    [o2, f2],
                )
            opening, force = o2, f2
        # Verify; fall back to braking, and stop if even that cannot be verified.
        if not (self._limits_ok(step) and self._path_ok(prev, step) is None):
            step = brake
            if not (self._limits_ok(step) and self._path_ok(prev, step) is None):
                self._report("infeasible", "no command satisfies the limits", "stop")
                return None
        new_target = prev + step
        if c.max_tracking_error is not None:
            err = float(np.linalg.norm(new_target - state.position))
            if state.is_finite() and err > c.max_tracking_error:
                self._report(
                    "tracking",
                    f"the target is {err * 100:.1f} cm from the measured "
                    f"TCP (limit {c.max_tracking_error * 100:.1f} cm): the robot is "
                    "not following",
                    "stop",
                )
                return None
        self._target = new_target
        self._step = step
        self._gripper = (opening, force)
        seq = proposal.seq if proposal is not None else 0
        stamp = proposal.stamp if proposal is not None else self._now
        return Command(
            position=new_target,
            orientation=self._orientation,
            velocity=step / self.period,
            gripper_opening=opening,
            gripper_force=force,
            seq=seq,
            stamp=stamp,
        )
