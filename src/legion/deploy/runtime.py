"""The deployment runtime: a fixed-rate control loop that drives a robot with an agent,
through Real2Sim, the safety shield and Sim2Real, and logs its own timing.

One tick (every ``1 / rate_hz`` seconds, at most ``max_steps`` ticks per subtask)::

    robot.observe() → shield.check (stale? NaN? overruns? left the workspace?)
                    → Real2Sim → agent.act(observation, instruction)   (latency measured)
                    → Sim2Real → shield.filter → robot.send(command)

The loop schedules ticks on absolute times (``start + k·period``), so lateness does not
accumulate; a tick that ends after the next one was due is an *overrun*, and the missed
ticks are skipped rather than run in a burst. A watchdog thread stops the robot when no
tick completes for ``stall_periods`` periods (a hung agent or a blocked call), and the
emergency stop (:mod:`legion.deploy.estop`) stops it at once from any thread or process.
Whatever ends a run — success, the step limit, a stop, an error — the robot is left stopped.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from legion.deploy.calibration import Calibration
from legion.deploy.estop import EmergencyStop
from legion.deploy.interface import Agent, Command, Robot, RobotObservation, as_action
from legion.deploy.mapping import (
    ActionMapping,
    MissingDetection,
    ObservationMapping,
    Real2Sim,
    Sim2Real,
)
from legion.deploy.shield import Intervention, SafetyShield, Shield, ShieldConfig
from legion.errors import LegionError


@dataclass(frozen=True)
class LoopConfig:
    """The control loop's rate and limits."""

    #: Control rate (Hz); the paper's robot ran at 20 Hz.
    rate_hz: float = 20.0
    #: Ticks per subtask (the paper's 150, as in simulation).
    max_steps: int = 150
    #: End a subtask early when the robot reports success.
    stop_on_success: bool = True
    #: The watchdog thread stops the robot when no tick completes for this many periods.
    stall_periods: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 1000):
            raise LegionError(f"the control rate must be in (0, 1000] Hz, got {self.rate_hz}")
        if self.max_steps < 1:
            raise LegionError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.stall_periods < 2:
            raise LegionError("stall_periods must be >= 2")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


class Clock(Protocol):
    def now(self) -> float: ...

    def wait_until(self, t: float, wake: threading.Event) -> bool:
        """Sleep until ``t`` or until ``wake`` is set; True when woken by ``wake``."""
        ...


class FakeClock:
    """A clock that only moves when waited on (or advanced): deterministic tests and
    faster-than-real-time simulation. Pass ``clock.now`` to a simulated robot as its clock."""

    def __init__(self, start: float = 1000.0) -> None:
        self.t = float(start)

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt

    def wait_until(self, t: float, wake: threading.Event) -> bool:
        if wake.is_set():
            return True
        self.t = max(self.t, t)
        return wake.is_set()


class MonotonicClock:
    """``time.monotonic`` (the clock robot timestamps use)."""

    def now(self) -> float:
        return time.monotonic()

    def wait_until(self, t: float, wake: threading.Event) -> bool:
        dt = t - time.monotonic()
        if dt <= 0:
            return wake.is_set()
        return wake.wait(dt)


def validate_instruction(instruction: Any) -> str:
    """The instruction with surrounding blanks removed; an empty one is an error."""
    if not isinstance(instruction, str):
        raise LegionError(f"an instruction must be text, got {type(instruction).__name__}")
    text = " ".join(instruction.split())
    if not text:
        raise LegionError("the instruction is empty: say what the robot should do")
    return text


# --------------------------------------------------------------------------- the robot latch


class GuardedRobot:
    """A robot behind a stop latch: once ``stop`` is called (by the loop, the watchdog, the
    emergency stop or an error), every later ``send`` is dropped, whatever thread sends."""

    def __init__(self, robot: Robot, clock: Callable[[], float] = time.monotonic) -> None:
        self.robot = robot
        self._clock = clock
        self._lock = threading.Lock()
        self.stop_reason: str | None = None
        self.stopped_at: float | None = None
        self.dropped = 0

    @property
    def stopped(self) -> bool:
        return self.stop_reason is not None

    def observe(self) -> RobotObservation:
        return self.robot.observe()

    def begin_subtask(self, instruction: str) -> None:
        """Tell the robot side which subtask starts, when it wants to know (a simulated
        scene activates it; a lab may switch which tags mark the subtask's objects)."""
        begin = getattr(self.robot, "begin_subtask", None)
        if begin is not None:
            begin(instruction)

    def send(self, command: Command) -> bool:
        """Send unless stopped; True when sent."""
        with self._lock:
            if self.stop_reason is not None:
                self.dropped += 1
                return False
            self.robot.send(command)
            return True

    def stop(self, reason: str) -> None:
        # Latch first, without waiting for a send in flight, then stop the robot itself.
        if self.stop_reason is None:
            self.stop_reason = reason
            self.stopped_at = self._clock()
        self.robot.stop(reason)


class Watchdog:
    """Stops the robot when, while armed, the loop has not kicked it for ``timeout``
    seconds. The runtime arms it for the control loop of each subtask only: preparing a
    subtask (embedding a new instruction, warming up a model) happens with the robot at
    rest and may take longer than a period."""

    def __init__(self, timeout: float, on_stall: Callable[[str], None]) -> None:
        self.timeout = float(timeout)
        self.on_stall = on_stall
        self._last = time.monotonic()
        self._armed = False
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="legion-watchdog", daemon=True)
        self.fired = False

    def start(self) -> Watchdog:
        self._thread.start()
        return self

    def close(self) -> None:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    def arm(self) -> None:
        self._last = time.monotonic()
        self._armed = True

    def disarm(self) -> None:
        self._armed = False

    def kick(self) -> None:
        self._last = time.monotonic()

    def _run(self) -> None:
        while not self._done.wait(self.timeout / 4):
            idle = time.monotonic() - self._last
            if self._armed and idle > self.timeout:
                self.fired = True
                self.on_stall(f"watchdog: no control tick for {idle * 1e3:.0f} ms")
                return


class _NoWatchdog:
    def arm(self) -> None: ...

    def disarm(self) -> None: ...

    def kick(self) -> None: ...

    def close(self) -> None: ...


# --------------------------------------------------------------------------- logging


def timing_stats(values: Sequence[float]) -> dict[str, float] | None:
    """Mean, spread and tail of a list of durations (seconds in, milliseconds out)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return None
    v = v * 1e3
    return {
        "n": int(v.size),
        "mean_ms": round(float(v.mean()), 3),
        "std_ms": round(float(v.std()), 3),
        "min_ms": round(float(v.min()), 3),
        "p50_ms": round(float(np.percentile(v, 50)), 3),
        "p95_ms": round(float(np.percentile(v, 95)), 3),
        "max_ms": round(float(v.max()), 3),
    }


class DeploymentLog:
    """The deployment log: ``steps.jsonl`` (one line per tick), ``events.jsonl``
    (interventions, stops, errors, with reasons) and ``summary.json``. With ``out=None`` it
    only keeps the records in memory."""

    def __init__(self, out: str | Path | None = None) -> None:
        self.out = Path(out) if out is not None else None
        self.steps: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self._files: dict[str, Any] = {}
        self._lock = threading.Lock()
        if self.out is not None:
            try:
                self.out.mkdir(parents=True, exist_ok=True)
                self._files = {
                    "steps": open(self.out / "steps.jsonl", "w", encoding="utf-8"),  # noqa: SIM115
                    "events": open(self.out / "events.jsonl", "w", encoding="utf-8"),  # noqa: SIM115
                }
            except OSError as err:
                raise LegionError(f"cannot write the deployment log to {self.out}: {err}") from None

    def _write(self, kind: str, record: dict[str, Any]) -> None:
        with self._lock:
            (self.steps if kind == "steps" else self.events).append(record)
            f = self._files.get(kind)
            if f is not None:
                f.write(
                    json.dumps(record, allow_nan=False, ensure_ascii=False, default=_json_default)
                    + "\n"
                )

    def step(self, record: dict[str, Any]) -> None:
        self._write("steps", record)

    def event(self, record: dict[str, Any]) -> None:
        self._write("events", record)
        f = self._files.get("events")
        if f is not None:
            f.flush()

    def summary(self, summary: dict[str, Any]) -> None:
        if self.out is not None:
            text = json.dumps(summary, indent=2, allow_nan=False, default=_json_default)
            (self.out / "summary.json").write_text(text + "\n", "utf-8")

    def close(self) -> None:
        with self._lock:
            for f in self._files.values():
                f.close()
            self._files = {}


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return [_finite(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        return _finite(x.item())
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _finite(v: Any) -> Any:
    return v if not isinstance(v, float) or math.isfinite(v) else None


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x * 1e3, nd)


# --------------------------------------------------------------------------- results


@dataclass
class SubtaskResult:
    instruction: str
    steps: int = 0
    #: ``success`` (the robot reported success), ``step_limit``, ``stopped`` or ``error``.
    status: str = "running"
    success: bool | None = None
    stop_reason: str | None = None
    overruns: int = 0
    missed_ticks: int = 0
    interventions: dict[str, int] = field(default_factory=dict)
    timing: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class DeploymentResult:
    subtasks: list[SubtaskResult]
    stop_reason: str | None
    emergency_stop: str | None
    config: dict[str, Any]

    @property
    def success(self) -> bool:
        return bool(self.subtasks) and all(s.status == "success" for s in self.subtasks)

    def to_dict(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "stop_reason": self.stop_reason,
            "emergency_stop": self.emergency_stop,
            "subtasks": [s.to_dict() for s in self.subtasks],
            "config": self.config,
        }


ShieldFactory = Callable[[ShieldConfig, float, Callable[[Intervention], None]], Shield]


# --------------------------------------------------------------------------- the runtime


class Deployment:
    """Runs instructions on a robot with an agent (see the module docstring)."""

    def __init__(
        self,
        agent: Agent,
        robot: Robot,
        *,
        calibration: Calibration,
        shield: ShieldConfig,
        loop: LoopConfig | None = None,
        actions: ActionMapping | None = None,
        observations: ObservationMapping | None = None,
        log: DeploymentLog | None = None,
        estop: EmergencyStop | None = None,
        clock: Clock | None = None,
        watchdog: bool = True,
        shield_factory: ShieldFactory = SafetyShield,
        info: dict[str, Any] | None = None,
    ) -> None:
        self.agent = agent
        self.loop = loop or LoopConfig()
        self.clock = clock or MonotonicClock()
        self.robot = GuardedRobot(robot, self.clock.now)
        self.calibration = calibration
        self.shield_config = shield
        self.actions = actions or ActionMapping()
        self.sim2real = Sim2Real(calibration, self.loop.period, self.actions)
        self.real2sim = Real2Sim(calibration, observations, self.actions.gripper)
        self.log = log or DeploymentLog(None)
        self.estop = estop or EmergencyStop()
        self.use_watchdog = watchdog
        self.info = dict(info or {})
        self._subtask = 0
        self._step = 0
        self._counts: Counter[str] = Counter()
        self._orientation: np.ndarray | None = None
        self._shield_reason: str | None = None
        self._watchdog: Watchdog | _NoWatchdog = _NoWatchdog()
        self.shield = shield_factory(shield, self.loop.period, self._on_intervention)
        self.estop.on_trigger(lambda reason: self._stop(reason, "estop"))

    # ------------------------------------------------------------------ events

    def _event(self, event_type: str, **fields: Any) -> None:
        self.log.event(
            {
                "t": round(self.clock.now(), 6),
                "subtask": self._subtask,
                "step": self._step,
                "type": event_type,
                **fields,
            }
        )

    def _on_intervention(self, iv: Intervention) -> None:
        self._counts[iv.kind] += 1
        if iv.action == "stop":
            self._shield_reason = iv.reason
        self._event("intervention", **iv.to_dict())

    def _stop(self, reason: str, source: str) -> None:
        first = not self.robot.stopped
        self.robot.stop(reason)
        if first:
            self._event("stop", source=source, reason=reason)

    # ------------------------------------------------------------------ running

    def run(self, instructions: Sequence[str] | str) -> DeploymentResult:
        """Run each instruction as one subtask, in order, and leave the robot stopped. Bad
        input (an empty instruction, a robot outside the workspace, a missing object)
        raises :class:`LegionError` after stopping the robot."""
        if isinstance(instructions, str):
            instructions = [instructions]
        results: list[SubtaskResult] = []
        error: BaseException | None = None
        try:
            texts = [validate_instruction(i) for i in instructions]
            if not texts:
                raise LegionError("no instruction given")
            self._watchdog = (
                Watchdog(
                    self.loop.stall_periods * self.loop.period, lambda r: self._stop(r, "watchdog")
                ).start()
                if self.use_watchdog
                else _NoWatchdog()
            )
            try:
                for i, text in enumerate(texts):
                    self._subtask = i
                    res = self._run_subtask(text)
                    results.append(res)
                    if res.status in ("stopped", "error") or self.robot.stopped:
                        break
            finally:
                self._watchdog.close()
        except BaseException as err:  # noqa: BLE001 - the robot must stop whatever happened
            error = err
            self._stop(f"error: {err}", "error")
            self._event("error", error=f"{type(err).__name__}: {err}")
            raise
        finally:
            if not self.robot.stopped:
                self._stop("deployment finished", "runtime")
            result = DeploymentResult(
                results,
                self.robot.stop_reason,
                self.estop.reason,
                {
                    "loop": asdict(self.loop),
                    "shield": self.shield_config.to_dict(),
                    "obs_layout": getattr(self.agent, "obs_layout", None),
                    **self.info,
                },
            )
            summary = result.to_dict()
            if error is not None:
                summary["error"] = f"{type(error).__name__}: {error}"
            summary["dropped_after_stop"] = self.robot.dropped
            self.log.summary(summary)
            self.result = result
        return result

    def _run_subtask(self, instruction: str) -> SubtaskResult:
        res = SubtaskResult(instruction)
        self._counts = Counter()
        clock, loop, shield = self.clock, self.loop, self.shield
        period = loop.period
        layout = getattr(self.agent, "obs_layout", "paper12")
        self._step = 0
        self._event("subtask", instruction=instruction)
        self.agent.reset()
        prepare = getattr(self.agent, "prepare", None)
        if prepare is not None:
            prepare(instruction)  # heavy per-instruction work, outside the real-time loop
        self.robot.begin_subtask(instruction)
        self.real2sim.reset()
        obs = self.robot.observe()
        why = shield.check(obs, clock.now(), False)
        if why:
            self._stop(why, "shield")
            raise LegionError(f"not starting '{instruction}': {why}")
        shield.start(obs.state)
        if self._subtask == 0 or self._orientation is None:
            self._orientation = obs.state.orientation  # held for the whole deployment
        orientation = self._orientation
        try:
            self.real2sim.observation(obs, layout)
        except MissingDetection as err:
            raise LegionError(f"not starting '{instruction}': {err}") from None
        self.real2sim.reset_history()  # the first tick's observation starts the history

        jitters, periods, infer, compute, ages, cam_ages = [], [], [], [], [], []
        t0 = clock.now()
        k = 0  # index of the scheduled tick
        last_start: float | None = None
        overran = False
        seen_success = False
        wake = self.estop.event
        self._watchdog.arm()
        for step in range(loop.max_steps):
            self._step = step
            if self.robot.stopped:
                break
            start = clock.now()
            scheduled = t0 + k * period
            jitter = start - scheduled
            per = None if last_start is None else start - last_start
            last_start = start
            obs = self.robot.observe()
            now = clock.now()
            why = shield.check(obs, now, overran)
            if why:
                self._stop(why, "shield")
                break
            seen_success = seen_success or bool(obs.success)
            if loop.stop_on_success and obs.success:
                res.success = True
                res.status = "success"
                break
            x = self.real2sim.observation(obs, layout)
            ta = clock.now()
            raw = self.agent.act(x, instruction)
            latency = clock.now() - ta
            action = as_action(raw)
            proposal = None
            if action is None:
                self._event(
                    "bad_action", reason="the agent's action is not a 4-vector", got=repr(raw)[:200]
                )
            else:
                proposal = self.sim2real.command(
                    action, shield.target, orientation, seq=step, stamp=now
                )
            cmd = shield.filter(proposal, obs.state)
            if cmd is None:
                self._stop(self._shield_reason or "the shield stopped the robot", "shield")
                break
            sent = self.robot.send(cmd)
            end = clock.now()
            self._watchdog.kick()
            res.steps = step + 1
            age = now - obs.state.stamp
            cam_age = None if obs.camera_stamp is None else now - obs.camera_stamp
            jitters.append(jitter)
            if per is not None:
                periods.append(per)
            infer.append(latency)
            compute.append(end - start)
            ages.append(age)
            cam_ages.append(cam_age)
            k += 1
            next_due = t0 + k * period
            overran = end > next_due
            missed = 0
            if overran:
                missed = math.ceil((end - next_due) / period)
                k += missed
                res.overruns += 1
                res.missed_ticks += missed
            self.log.step(
                {
                    "subtask": self._subtask,
                    "step": step,
                    "t": round(start, 6),
                    "jitter_ms": _r(jitter),
                    "period_ms": _r(per),
                    "inference_ms": _r(latency),
                    "compute_ms": _r(end - start),
                    "obs_age_ms": _r(age),
                    "camera_age_ms": _r(cam_age),
                    "overrun": overran,
                    "missed_ticks": missed,
                    "action": None if action is None else action,
                    "target": cmd.position,
                    "gripper_opening": round(cmd.gripper_opening, 5),
                    "sent": sent,
                    "interventions": sum(self._counts.values()),
                    "success": obs.success,
                }
            )
            if clock.wait_until(t0 + k * period, wake):
                break
        self._watchdog.disarm()
        if res.status == "running":
            if self.robot.stopped:
                res.status = "stopped"
                res.stop_reason = self.robot.stop_reason
            else:
                final = self.robot.observe().success
                res.success = (
                    None if final is None and not seen_success else (seen_success or bool(final))
                )
                res.status = "success" if res.success else "step_limit"
        res.interventions = dict(self._counts)
        res.timing = {
            "rate_hz": loop.rate_hz,
            "period": timing_stats(periods),
            "jitter": timing_stats(jitters),
            "inference": timing_stats(infer),
            "compute": timing_stats(compute),
            "obs_age": timing_stats(ages),
            "camera_age": timing_stats([a for a in cam_ages if a is not None]),
        }
        self._event(
            "subtask_end",
            status=res.status,
            steps=res.steps,
            success=res.success,
            reason=res.stop_reason,
        )
        return res
