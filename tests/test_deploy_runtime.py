"""The runtime end to end on the simulated robot: the expert at 20 Hz through offset frames,
noise and latency; the shield versus an adversarial policy; bad input; the CLI."""

import json

import numpy as np
import pytest

from legion.cli import main
from legion.deploy import sim as sim_module
from legion.deploy.agents import AdversarialAgent, ExpertAgent, load_frozen_agent, resolve_task
from legion.deploy.interface import Agent, Robot
from legion.deploy.mapping import ObservationMapping
from legion.deploy.runtime import Deployment, DeploymentLog, FakeClock
from legion.deploy.shield import Box, ShieldConfig
from legion.deploy.sim import SimConfig, SimRobot
from legion.deploy.transforms import RigidTransform
from legion.errors import LegionError


def read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def sim_deployment(task="reach", seed=0, agent=None, clock=None, noise=True, **kw):
    cfg = SimConfig(task, seed=seed)
    if noise:
        cfg = cfg.with_noise()
    robot = SimRobot(cfg, clock=clock.now) if clock else SimRobot(cfg)
    shield = kw.pop("shield", None) or cfg.shield_config(max_tracking_error=0.3)
    dep = Deployment(
        agent or ExpertAgent(task),
        robot,
        calibration=cfg.calibration(),
        shield=shield,
        clock=clock,
        watchdog=clock is None,
        **kw,
    )
    return dep, robot, cfg


def test_protocols_are_satisfied():
    cfg = SimConfig("reach")
    assert isinstance(SimRobot(cfg), Robot)
    assert isinstance(ExpertAgent("reach"), Agent)
    assert isinstance(AdversarialAgent(), Agent)


def test_the_simulated_lab_is_offset_and_rotated_from_the_simulation():
    cfg = SimConfig("reach")
    cal = cfg.calibration()
    assert not cal.base_from_world.allclose(RigidTransform.identity(), atol=0.01)
    assert np.degrees(np.arccos((np.trace(cal.base_from_world.rotation) - 1) / 2)) > 45
    robot = SimRobot(cfg)
    obs = robot.observe()
    hand = robot.physics.observation()[:3]
    # The robot reports its TCP in its own base frame, not the simulation's coordinates.
    assert np.linalg.norm(obs.state.position - hand) > 0.1
    assert {d.label for d in obs.detections} == {"obj1", "goal"}


def test_cli_expert_drives_the_noisy_simulated_robot_at_20_hz(tmp_path, capsys):
    """`legion deploy --agent expert` end to end, in real time at 20 Hz, on the simulated
    robot with offset frames, sensor noise, latency and dropped camera frames; the loop's
    timing is logged step by step and summarised."""
    out = tmp_path / "log"
    code = main(
        [
            "deploy",
            "--agent",
            "expert",
            "--robot",
            "sim:reach",
            "--command",
            "reach the goal",
            "--out",
            str(out),
            "--seed",
            "1",
        ]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "success after" in text and "jitter" in text and "inference" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"] is True
    sub = summary["subtasks"][0]
    assert sub["status"] == "success" and 0 < sub["steps"] < 150
    timing = sub["timing"]
    assert timing["rate_hz"] == 20
    for key in ("period", "jitter", "inference", "compute", "obs_age", "camera_age"):
        assert timing[key]["n"] >= sub["steps"] - 1, key
        assert np.isfinite(timing[key]["max_ms"])
    # Measured, not asserted tightly: a loaded machine may be late, but not absurdly.
    assert 30 < timing["period"]["mean_ms"] < 100
    steps = read_jsonl(out / "steps.jsonl")
    assert len(steps) == sub["steps"]
    assert all(s["jitter_ms"] is not None and s["inference_ms"] is not None for s in steps)
    assert all(s["period_ms"] is not None for s in steps[1:])
    assert (out / "events.jsonl").exists() and (out / "calibration.yaml").exists()
    assert summary["config"]["shield"]["max_speed"] > 0


class PassThrough:
    """A 'test build' without the shield: lets every command through unchanged."""

    def __init__(self, config, period, on_intervention):
        self.target = None

    def start(self, state):
        self.target = state.position.copy()

    def check(self, obs, now, overran=False):
        return None

    def filter(self, proposal, state):
        if proposal is None:  # not even a 4-vector: hold
            return None
        if proposal.is_finite():
            self.target = np.array(proposal.position)
        return proposal


def violations(commands, cfg: ShieldConfig, period: float, start: np.ndarray):
    """What a robot was asked to do beyond the limits, counted per kind."""
    out = {"non_finite": 0, "workspace": 0, "speed": 0, "acceleration": 0}
    prev, step = start, np.zeros(3)
    for c in commands:
        if not c.is_finite():
            out["non_finite"] += 1
            continue
        d = c.position - prev
        out["workspace"] += not cfg.workspace.contains(c.position, 1e-8)
        out["speed"] += np.linalg.norm(d) > cfg.max_speed * period * (1 + 1e-9)
        out["acceleration"] += np.linalg.norm(d - step) > cfg.max_accel * period**2 * (1 + 1e-9)
        prev, step = c.position, d
    return out


def test_the_shield_is_what_keeps_an_adversarial_policy_inside_the_limits():
    """The same adversarial run twice on the simulated robot (20 Hz, simulated clock): with
    the shield every command the robot receives is inside the limits; with the shield
    replaced by a pass-through, the robot is sent NaNs, targets outside the workspace and
    steps beyond the speed and acceleration limits."""
    results = {}
    for name, factory in (("shield", None), ("none", PassThrough)):
        clock = FakeClock()
        kw = {"shield_factory": factory} if factory else {}
        # A lab's limits below what Meta-World's action range allows at 20 Hz (0.35 m/s).
        limits = SimConfig("reach").shield_config(max_speed=0.25, max_tracking_error=0.3)
        dep, robot, cfg = sim_deployment(
            "reach", agent=AdversarialAgent(seed=3), clock=clock, noise=False, shield=limits, **kw
        )
        start = robot.observe().state.position
        result = dep.run("break things")
        period = dep.loop.period
        results[name] = (
            violations(robot.commands, dep.shield_config, period, start),
            result,
            robot,
        )
    shielded, res, robot = results["shield"]
    assert shielded == {"non_finite": 0, "workspace": 0, "speed": 0, "acceleration": 0}
    assert res.subtasks[0].steps == 150 and len(robot.commands) == 150
    assert sum(res.subtasks[0].interventions.values()) > 50
    unshielded, _, _ = results["none"]
    assert unshielded["non_finite"] > 0
    assert unshielded["workspace"] > 0
    assert unshielded["speed"] > 0
    assert unshielded["acceleration"] > 0


def test_expert_over_two_subtasks_on_a_simulated_clock(tmp_path):
    clock = FakeClock()
    log = DeploymentLog(tmp_path)
    dep, robot, _ = sim_deployment("drawer-close", seed=2, clock=clock, log=log)
    result = dep.run(["close the drawer", "  close   the drawer again "])
    log.close()
    assert [s.status for s in result.subtasks] == ["success", "success"]
    assert result.subtasks[1].instruction == "close the drawer again"
    assert robot.stopped and result.stop_reason == "deployment finished"
    events = read_jsonl(tmp_path / "events.jsonl")
    assert [e["type"] for e in events if e["type"].startswith("subtask")] == [
        "subtask",
        "subtask_end",
        "subtask",
        "subtask_end",
    ]
    assert json.loads((tmp_path / "summary.json").read_text())["success"] is True


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("instruction", ["", "   ", "\n\t"])
def test_empty_instruction_is_an_error_and_the_robot_is_stopped(instruction):
    dep, robot, _ = sim_deployment(clock=FakeClock())
    with pytest.raises(LegionError, match="instruction is empty"):
        dep.run(instruction)
    assert robot.stopped and robot.commands == []


def test_robot_outside_the_workspace_is_not_started():
    cfg = SimConfig("reach")
    small = ShieldConfig(workspace=Box.from_bounds([5, 5, 5], [6, 6, 6]))
    dep, robot, _ = sim_deployment(clock=FakeClock(), shield=small)
    with pytest.raises(LegionError, match="outside the workspace"):
        dep.run("reach the goal")
    assert robot.stopped and robot.commands == [] and cfg


def test_missing_object_is_an_error_and_the_robot_is_stopped():
    dep, robot, _ = sim_deployment(
        clock=FakeClock(), observations=ObservationMapping(required=("obj1", "goal", "mug"))
    )
    with pytest.raises(LegionError, match=r"\['mug'\] not detected"):
        dep.run("reach the goal")
    assert robot.stopped and robot.commands == []


def test_agent_error_stops_the_robot():
    class Broken:
        obs_layout = "paper12"

        def reset(self):
            pass

        def act(self, obs, instruction):
            raise RuntimeError("CUDA out of memory")

    dep, robot, _ = sim_deployment(clock=FakeClock(), agent=Broken())
    with pytest.raises(RuntimeError):
        dep.run("reach the goal")
    assert robot.stopped and "CUDA out of memory" in robot.stop_reasons[0][1]


class RecordingSim(SimRobot):
    instances: list = []

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        RecordingSim.instances.append(self)


BAD_CALIBRATION = """
frames:
  base_from_world: {translation: [0, 0, 0]}
  base_from_camera:
    translation: [1, 0, 1]
    rotation: {matrix: [[1, 0, 0], [0, 0.9, 0], [0, 0, 1]]}
"""


def test_cli_non_orthonormal_calibration_is_a_clear_error_and_the_robot_is_stopped(
    tmp_path, capsys, monkeypatch
):
    bad = tmp_path / "calib.yaml"
    bad.write_text(BAD_CALIBRATION)
    RecordingSim.instances = []
    monkeypatch.setattr(sim_module, "SimRobot", RecordingSim)
    args = ["deploy", "--agent", "expert", "--robot", "sim:reach", "--command", "reach"]
    code = main([*args, "--calibration", str(bad), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    assert str(bad) in err and "'frames.base_from_camera.rotation.matrix'" in err
    assert "not orthonormal" in err
    (robot,) = RecordingSim.instances
    assert robot.stopped and robot.commands == []


def test_cli_empty_command_and_argument_errors(tmp_path, capsys):
    base = ["deploy", "--robot", "sim:reach", "--out", str(tmp_path)]
    assert main([*base, "--agent", "expert", "--command", " "]) == 2
    assert "instruction is empty" in capsys.readouterr().err
    assert main([*base, "--command", "reach"]) == 2
    assert "RUN_DIR" in capsys.readouterr().err
    assert main([*base, "--agent", "expert", "--command", "x", "--rate", "0"]) == 2
    assert "control rate" in capsys.readouterr().err
    assert main(["deploy", "--agent", "expert", "--robot", "sim:nope", "--command", "x"]) == 2
    assert "unknown task 'nope'" in capsys.readouterr().err
    remote = ["deploy", "--agent", "expert", "--robot", "remote:127.0.0.1:1", "--command", "x"]
    assert main(remote) == 2
    assert "--calibration FILE and --shield FILE" in capsys.readouterr().err


def test_folders_that_are_not_runs_are_clear_errors(tmp_path, capsys):
    with pytest.raises(LegionError, match="no run folder"):
        load_frozen_agent(tmp_path / "missing")
    with pytest.raises(LegionError, match="z mode"):
        load_frozen_agent(tmp_path, z_mode="best")
    code = main(["deploy", str(tmp_path), "--robot", "sim:reach", "--command", "reach"])
    assert code == 2 and "is not a run folder (it has no config.json" in capsys.readouterr().err


def test_helper_words_and_run_dir_coexist(capsys):
    with pytest.raises(SystemExit):
        main(["deploy", "calibrate", "--help"])
    assert "legion deploy calibrate" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["deploy", "--help"])
    out = capsys.readouterr().out
    assert "RUN_DIR" in out and "calibrate" in out


def test_instructions_resolve_to_tasks_by_exact_description():
    assert resolve_task("Shut the drawer.") == "drawer-close"
    assert resolve_task("drawer close") == "drawer-close"
    assert resolve_task("  DRAWER-CLOSE ") == "drawer-close"


def test_expert_runs_a_long_horizon_scene_one_subtask_per_instruction(tmp_path):
    """A scene of legion.compose behind the simulated robot: each instruction activates its
    subtask (the hand brought home in between), the camera reports that subtask's objects
    and goal, and the expert, resolving the same instructions, solves them in a row."""
    clock = FakeClock()
    cfg = SimConfig("table", seed=0, scene=True).with_noise()
    robot = SimRobot(cfg, clock=clock.now)
    dep = Deployment(
        ExpertAgent(catalogue=robot.physics.catalogue),
        robot,
        calibration=cfg.calibration(),
        shield=cfg.shield_config(max_tracking_error=0.3),
        clock=clock,
        watchdog=False,
        log=DeploymentLog(tmp_path),
    )
    result = dep.run(["drawer open", "drawer close", "button press topdown"])
    assert robot.subtasks == [
        "table/drawer-open",
        "table/drawer-close",
        "table/button-press-topdown",
    ]
    assert [s.status for s in result.subtasks] == ["success"] * 3, result.to_dict()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["success"] is True


def test_sim_spec_parsing():
    from legion.deploy.sim import parse_sim_target

    assert parse_sim_target("sim") is None
    assert parse_sim_target("sim:drawer-close-v3") == ("drawer-close", False)
    assert parse_sim_target("sim:table") == ("table", True)
    with pytest.raises(LegionError, match="scenes: table"):
        parse_sim_target("sim:tabel")
