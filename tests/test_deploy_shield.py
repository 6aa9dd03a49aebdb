"""The safety shield: properties over thousands of random and adversarial commands and
states (hypothesis), the watchdog, stale observations, overruns and the emergency stop."""

import os
import subprocess
import sys
import tempfile
import threading
import time

# Hypothesis caches under ./.hypothesis unless told otherwise: keep the work tree clean.
os.environ.setdefault(
    "HYPOTHESIS_STORAGE_DIRECTORY", os.path.join(tempfile.gettempdir(), "legion-hypothesis")
)

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from legion.deploy.agents import AdversarialAgent, RandomAgent
from legion.deploy.calibration import Calibration
from legion.deploy.estop import EmergencyStop
from legion.deploy.interface import Command, RobotObservation, RobotState, as_action
from legion.deploy.mapping import Sim2Real
from legion.deploy.runtime import Deployment, FakeClock, LoopConfig
from legion.deploy.shield import Box, SafetyShield, ShieldConfig, braking_distance
from legion.deploy.testing import PointRobot
from legion.deploy.transforms import RigidTransform, random_rotation
from legion.errors import LegionError

TOL = 1e-8
IDENTITY = Calibration(RigidTransform.identity(), RigidTransform.identity())


def state_at(p, stamp=0.0, opening=0.05):
    return RobotState(p, [1, 0, 0, 0], opening, stamp)


def command(p, opening=0.04, force=20.0):
    return Command(p, [1, 0, 0, 0], np.zeros(3), opening, force)


class Checker:
    """Checks every command a shield lets through against its config."""

    def __init__(self, cfg: ShieldConfig, period: float, start: np.ndarray):
        self.cfg, self.period = cfg, period
        self.prev = np.array(start)
        self.step = np.zeros(3)
        self.n = 0

    def check(self, cmd: Command) -> None:
        c = self.cfg
        assert cmd.is_finite()
        p = cmd.position
        assert c.workspace.contains(p, TOL), "target outside the workspace"
        d = p - self.prev
        for box in c.keep_out:
            assert not box.intersects_segment(self.prev, p, -TOL), "path through a keep-out zone"
        assert np.linalg.norm(d) <= c.max_speed * self.period * (1 + 1e-9) + 1e-12, "speed"
        dv = np.linalg.norm(d - self.step)
        assert dv <= c.max_accel * self.period**2 * (1 + 1e-9) + 1e-12, "acceleration"
        assert c.min_gripper_opening <= cmd.gripper_opening <= c.max_gripper_opening
        assert 0 <= cmd.gripper_force <= c.max_gripper_force
        assert np.allclose(cmd.velocity, d / self.period)
        self.prev, self.step = p.copy(), d
        self.n += 1


# --------------------------------------------------------------------------- strategies

floats = st.floats(allow_nan=True, allow_infinity=True)
coord = st.one_of(
    st.floats(-2.0, 2.0),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e9, -1e9, 1e300, 0.0]),
)


@st.composite
def shield_setups(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    rotated = draw(st.booleans())
    ws = Box(
        rng.uniform(-0.5, 0.5, 3),
        rng.uniform(0.05, 0.5, 3),
        random_rotation(rng) if rotated else np.eye(3),
        "workspace",
    )
    start = ws.center + ws.rotation @ (rng.uniform(-0.9, 0.9, 3) * ws.half_size)
    keep_out = []
    for i in range(draw(st.integers(0, 3))):
        box = Box(
            ws.center + rng.uniform(-1, 1, 3) * ws.half_size,
            rng.uniform(0.01, 0.2, 3),
            random_rotation(rng) if rotated else np.eye(3),
            f"zone{i}",
        )
        if not box.contains(start, 1e-3):
            keep_out.append(box)
    cfg = ShieldConfig(
        workspace=ws,
        keep_out=tuple(keep_out),
        max_speed=draw(st.floats(0.01, 2.0)),
        max_accel=draw(st.floats(0.1, 50.0)),
        min_gripper_opening=0.0,
        max_gripper_opening=draw(st.floats(0.01, 0.2)),
        max_gripper_force=draw(st.floats(1.0, 200.0)),
        max_tracking_error=None,
    )
    period = draw(st.sampled_from([0.005, 0.02, 0.05, 0.1, 0.25]))
    return cfg, period, start


vec3 = st.tuples(coord, coord, coord)
unit3 = st.tuples(*[st.floats(-1.0, 1.0)] * 3)
steps = st.tuples(
    st.sampled_from(["near", "far", "wild", "none", "wall"]),
    unit3,
    vec3,
    floats,  # gripper opening
    floats,  # gripper force
    st.one_of(unit3, vec3),  # measured TCP: near the target, or anything at all
    st.booleans(),
)


def proposal(step, target, scale):
    kind, unit, wild, opening, force, _, _ = step
    if kind == "none":
        return None
    if kind == "wild":
        pos = np.array(wild, dtype=np.float64)
    elif kind == "wall":
        pos = np.sign(np.array(unit) + 1e-9) * 1e3
    else:
        pos = target + np.array(unit) * scale * (10 if kind == "far" else 1)
    return command(pos, opening, force)


def measured(step, target):
    _, _, _, _, _, m, wild = step
    return np.array(m, dtype=np.float64) if wild else target + np.array(m) * 0.05


@settings(
    max_examples=200,
    deadline=None,
    database=None,  # no .hypothesis folder in the work tree
    suppress_health_check=[HealthCheck.too_slow],
)
@given(setup=shield_setups(), sequence=st.lists(steps, min_size=5, max_size=30))
def test_no_command_leaves_the_limits_whatever_the_agent_or_the_state(setup, sequence):
    """Random and adversarial proposals (NaN, inf, 1e300, far away, into walls) and random
    measured states: every command let through is finite, inside the workspace, clear of
    keep-out zones, within the speed, acceleration and gripper limits."""
    cfg, period, start = setup
    shield = SafetyShield(cfg, period)
    shield.start(state_at(start))
    check = Checker(cfg, period, start)
    scale = cfg.max_speed * period * 3
    for step in sequence:
        target = shield.target
        out = shield.filter(proposal(step, target, scale), state_at(measured(step, target)))
        assert out is not None  # without a tracking limit the shield can always brake
        check.check(out)


@pytest.mark.parametrize("agent_cls", [AdversarialAgent, RandomAgent])
def test_thousands_of_agent_outputs_through_sim2real_stay_inside(agent_cls):
    """Long runs (so the walls are reached) of adversarial and random agents through
    Sim2Real and the shield, with a rotated workspace and a keep-out zone."""
    rng = np.random.default_rng(0)
    cal = Calibration(
        RigidTransform(random_rotation(rng), [0.1, -0.2, 0.3]), RigidTransform.identity()
    )
    ws = Box([0.0, 0.0, 0.3], [0.12, 0.08, 0.1], random_rotation(rng), "ws")
    zone = Box(ws.center + [0.05, 0.0, 0.0], [0.02, 0.02, 0.2], name="post")
    cfg = ShieldConfig(workspace=ws, keep_out=(zone,), max_tracking_error=None)
    period = 0.05
    s2r = Sim2Real(cal, period)
    for seed in range(2):
        agent = agent_cls(seed=seed)
        start = ws.center - [0.04, 0.0, 0.0]
        shield = SafetyShield(cfg, period)
        shield.start(state_at(start))
        check = Checker(cfg, period, start)
        for _ in range(1500):
            a = as_action(agent.act(np.zeros(12), "x"))
            prop = None if a is None else s2r.command(a, shield.target, [1, 0, 0, 0])
            out = shield.filter(prop, state_at(shield.target))
            check.check(out)
        assert check.n == 1500


def test_commands_within_the_limits_pass_unchanged():
    cfg = ShieldConfig(workspace=Box.from_bounds([-1, -1, -1], [1, 1, 1]))
    shield = SafetyShield(cfg, 0.05)
    events = []
    shield.on_intervention = events.append
    shield.start(state_at([0, 0, 0]))
    p = np.zeros(3)
    for k in range(20):
        p = p + [0.001 * min(k, 5), 0.0, 0.0]
        out = shield.filter(command(p), state_at(p))
        assert np.allclose(out.position, p, atol=1e-15) and out.gripper_opening == 0.04
    assert events == []


def test_braking_distance_matches_a_simulated_stop():
    for step, delta in [(0.01, 0.001), (0.0173, 0.0125), (0.005, 0.02), (0.0, 0.01)]:
        s, total = step, 0.0
        while s - delta > 0:
            s -= delta
            total += s
        assert braking_distance(step, delta) == pytest.approx(total, abs=1e-15)


def test_shield_refuses_to_start_outside_the_workspace_or_in_a_keep_out_zone():
    cfg = ShieldConfig(
        workspace=Box.from_bounds([0, 0, 0], [1, 1, 1]),
        keep_out=(Box.from_bounds([0.4, 0.4, 0.0], [0.6, 0.6, 0.2], "fixture"),),
    )
    shield = SafetyShield(cfg, 0.05)
    with pytest.raises(LegionError, match="outside the workspace"):
        shield.start(state_at([2, 0, 0]))
    with pytest.raises(LegionError, match="keep-out zone fixture"):
        shield.start(state_at([0.5, 0.5, 0.1]))
    with pytest.raises(LegionError, match="NaN"):
        shield.start(state_at([np.nan, 0, 0]))


def test_every_intervention_is_reported_with_a_reason():
    cfg = ShieldConfig(workspace=Box.from_bounds([-0.1] * 3, [0.1] * 3), max_gripper_force=10)
    events = []
    shield = SafetyShield(cfg, 0.05, events.append)
    shield.start(state_at([0, 0, 0]))
    shield.filter(command([np.nan, 0, 0]), state_at([0, 0, 0]))
    shield.filter(command([5.0, 0, 0]), state_at([0, 0, 0]))
    shield.filter(command([0, 0, 0], opening=1.0, force=1e6), state_at([0, 0, 0]))
    kinds = {e.kind for e in events}
    assert {"non_finite", "workspace", "speed", "acceleration", "gripper"} <= kinds
    assert all(e.reason and e.action in ("clip", "brake", "hold", "stop") for e in events)


def test_tracking_error_stops_the_robot():
    cfg = ShieldConfig(workspace=Box.from_bounds([-1] * 3, [1] * 3), max_tracking_error=0.05)
    shield = SafetyShield(cfg, 0.05)
    shield.start(state_at([0, 0, 0]))
    assert shield.filter(command([0.01, 0, 0]), state_at([0, 0, 0])) is not None
    assert shield.filter(command([0.02, 0, 0]), state_at([0.3, 0, 0])) is None


def test_a_shield_stop_is_logged_with_its_reason():
    clock = FakeClock()
    robot = PointRobot(clock=clock.now)

    def block(n):
        if n == 5:  # the arm hits something: commands arrive, it no longer follows them
            robot.blocked = True

    cfg = ShieldConfig(workspace=Box.from_bounds([-1, -1, 0], [1, 1, 1]), max_tracking_error=0.02)
    dep = Deployment(
        HoldAgent(block),
        robot,
        calibration=IDENTITY,
        shield=cfg,
        clock=clock,
        watchdog=False,
    )
    result = dep.run("go")
    assert result.subtasks[0].status == "stopped"
    assert "not following" in robot.stops[0][1]
    assert result.subtasks[0].interventions == {"tracking": 1}


# --------------------------------------------------------------------------- the loop's checks


class HoldAgent:
    obs_layout = "paper12"

    def __init__(self, on_act=None):
        self.on_act = on_act
        self.calls = 0

    def reset(self):
        pass

    def act(self, observation, instruction):
        self.calls += 1
        if self.on_act:
            self.on_act(self.calls)
        return np.array([0.3, 0.0, 0.0, 0.0])


def point_deployment(agent, robot, clock=None, estop=None, **loop):
    cfg = ShieldConfig(workspace=Box.from_bounds([-1, -1, 0], [1, 1, 1]), state_stale_after=0.1)
    return Deployment(
        agent,
        robot,
        calibration=IDENTITY,
        shield=cfg,
        loop=LoopConfig(**loop),
        clock=clock,
        estop=estop,
        watchdog=clock is None,
    )


def test_stale_observations_stop_the_robot_within_one_period():
    """A sensor that freezes at t_f: the robot is stopped at the first tick after
    t_f + state_stale_after, i.e. within one period, and nothing is sent after that."""
    clock = FakeClock()
    robot = PointRobot(clock=clock.now)
    period = 0.05

    def freeze(n):
        if n == 7:
            robot.freeze()

    dep = point_deployment(HoldAgent(freeze), robot, clock, rate_hz=1 / period)
    result = dep.run("move right")
    assert result.subtasks[0].status == "stopped"
    t_stop, reason = robot.stops[0]
    assert "stale" in reason or "old" in reason
    deadline = robot.frozen_at + 0.1
    assert deadline - 1e-9 <= t_stop <= deadline + period + 1e-9
    assert all(t <= t_stop for t, _ in robot.commands)


def test_stale_sensor_stops_a_real_time_loop():
    robot = PointRobot()
    threading.Timer(0.25, robot.freeze).start()
    dep = point_deployment(HoldAgent(), robot, rate_hz=20)
    t0 = time.monotonic()
    result = dep.run("move right")
    assert result.subtasks[0].status == "stopped"
    t_stop, reason = robot.stops[0]
    assert "old" in reason
    # Robust on a loaded machine: well before the 150-step limit (7.5 s) ends it.
    assert t_stop - robot.frozen_at < 0.1 + 0.05 + 0.5
    assert time.monotonic() - t0 < 3.0


def test_repeated_overruns_stop_the_robot():
    clock = FakeClock()
    robot = PointRobot(clock=clock.now)
    period = 0.05
    agent = HoldAgent(lambda n: clock.advance(1.3 * period) if n >= 4 else None)
    result = point_deployment(agent, robot, clock, rate_hz=1 / period).run("go")
    sub = result.subtasks[0]
    assert sub.status == "stopped" and "overran 3 periods" in sub.stop_reason
    assert sub.overruns == 3 and sub.missed_ticks >= 3


def test_watchdog_stops_the_robot_when_the_agent_hangs():
    robot = PointRobot()
    hang = threading.Event()

    def act(n):
        if n == 4:
            hang.set()
            time.sleep(0.6)

    dep = point_deployment(HoldAgent(act), robot, rate_hz=20, stall_periods=4)
    t0 = time.monotonic()
    dep.run("go")
    t_stop, reason = robot.stops[0]
    assert reason.startswith("watchdog")
    assert t_stop < t0 + 0.6  # during the hang, not after it
    assert len(robot.commands) == 3  # the hung tick's command was dropped by the latch


def test_slow_preparation_outside_the_loop_does_not_trip_the_watchdog():
    class SlowStart(HoldAgent):
        def prepare(self, instruction):
            self.prepared = instruction
            time.sleep(0.5)  # e.g. embedding a new instruction: 10 watchdog periods

    robot = PointRobot()
    robot.success_after = 3
    agent = SlowStart()
    result = point_deployment(agent, robot, rate_hz=20, stall_periods=2).run("  go  there ")
    assert agent.prepared == "go there"
    assert result.subtasks[0].status == "success"
    assert robot.stops[0][1] == "deployment finished"


def test_emergency_stop_from_another_thread_stops_at_once():
    robot = PointRobot()
    estop = EmergencyStop()
    dep = point_deployment(HoldAgent(), robot, estop=estop, rate_hz=20)
    stopped_by_return = []

    def press():
        estop.trigger("operator pressed e-stop")
        stopped_by_return.append(robot.stopped)

    threading.Timer(0.3, press).start()
    t0 = time.monotonic()
    result = dep.run("go")
    assert stopped_by_return == [True]  # stopped before trigger() even returned
    assert result.emergency_stop == "operator pressed e-stop"
    assert result.subtasks[0].status == "stopped"
    t_stop = robot.stops[0][0]
    assert t_stop - estop.triggered_at < 0.05
    assert all(t <= t_stop for t, _ in robot.commands)
    assert time.monotonic() - t0 < 2.0


def test_emergency_stop_from_another_process(tmp_path):
    robot = PointRobot()
    flag = tmp_path / "estop"
    estop = EmergencyStop(flag).watch()
    dep = Deployment(
        HoldAgent(),
        robot,
        calibration=IDENTITY,
        shield=ShieldConfig(workspace=Box.from_bounds([-1, -1, 0], [1, 1, 1])),
        loop=LoopConfig(rate_hz=20),
        estop=estop,
    )
    code = (
        "import time; time.sleep(0.3); from legion.deploy.estop import trigger_file; "
        f"trigger_file({str(flag)!r}, 'stop from the safety PLC')"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        result = dep.run("go")
    finally:
        proc.wait(timeout=10)
        estop.close()
    assert "stop from the safety PLC" in result.emergency_stop
    assert result.subtasks[0].status == "stopped"
    assert robot.stops and result.subtasks[0].steps < 150


def test_nan_robot_state_stops_the_robot():
    clock = FakeClock()
    robot = PointRobot(clock=clock.now)

    def go_nan(n):
        if n == 3:
            robot.nan_state = True

    result = point_deployment(HoldAgent(go_nan), robot, clock, rate_hz=20).run("go")
    assert result.subtasks[0].status == "stopped"
    assert "NaN" in robot.stops[0][1]


def test_observation_checks_report_reasons():
    cfg = ShieldConfig(workspace=Box.from_bounds([-1] * 3, [1] * 3))
    shield = SafetyShield(cfg, 0.05)
    ok = RobotObservation(state_at([0, 0, 0], stamp=10.0), (), 10.0)
    assert shield.check(ok, 10.01) is None
    assert "old" in shield.check(ok, 10.5)
    cam_old = RobotObservation(state_at([0, 0, 0], stamp=10.0), (), 9.0)
    assert "camera" in shield.check(cam_old, 10.01)
    out = RobotObservation(state_at([1.5, 0, 0], stamp=10.0), (), 10.0)
    assert "outside the workspace" in shield.check(out, 10.01)
    future = RobotObservation(state_at([0, 0, 0], stamp=20.0), (), 20.0)
    assert "future" in shield.check(future, 10.0)
