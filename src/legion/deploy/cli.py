"""``legion deploy``: run an agent on a robot; ``legion deploy calibrate|serve|estop``.

``legion deploy [RUN_DIR] --robot ... --command ...`` runs a deployment. The helper
commands are words in the same position as RUN_DIR (argparse has no default sub-command, so
the ``deploy`` parser routes ``calibrate``, ``serve`` and ``estop`` to their own parsers and
everything else to the run parser; a run folder literally named like one of them is given
as ``./calibrate``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

SUBCOMMANDS = ("calibrate", "serve", "estop")


class _DeployParser(argparse.ArgumentParser):
    """The ``deploy`` parser: sub-command words go to their own parsers."""

    helpers: dict[str, argparse.ArgumentParser]

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[override]
        args = list(sys.argv[1:] if args is None else args)
        if args and args[0] in getattr(self, "helpers", {}):
            return self.helpers[args[0]].parse_known_args(args[1:], namespace)
        return super().parse_known_args(args, namespace)


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("simulated robot (--robot sim...)")
    g.add_argument("--seed", type=int, default=0, help="layout seed of the simulated task")
    g.add_argument("--layout-mode", default="random", help="random or fixed layouts")
    g.add_argument(
        "--noise",
        type=float,
        default=1.0,
        help="sensor noise scale: 1 = 0.3 mm TCP, 2 mm / 0.01 rad camera (0 = none)",
    )
    g.add_argument(
        "--latency", type=float, default=1.0, help="latency scale: 1 = 5 ms state, 30 ms camera"
    )
    g.add_argument("--drop-rate", type=float, default=0.05, help="fraction of camera frames lost")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "deploy",
        usage="legion deploy [RUN_DIR | --agent KIND] --robot ROBOT --command TEXT [options]\n"
        "       legion deploy {calibrate,serve,estop} ... (see legion deploy calibrate -h)",
        help="run an agent on a robot (simulated or real) behind the safety shield",
        description="Run an agent on a robot: observations through Real2Sim, actions through "
        "Sim2Real and the safety shield, at a fixed rate, with a deployment log (per-step "
        "timing, interventions, success). Helpers: `legion deploy calibrate` (fit a "
        "calibration from point pairs), `legion deploy serve` (the robot side of the network "
        "bridge, for a simulated robot), `legion deploy estop` (emergency-stop a running "
        "deployment from another process).",
        epilog="robots: sim (task resolved from the first command), sim:TASK, sim:SCENE (a "
        "long-horizon scene: one subtask per --command), remote:HOST:PORT (a robot process "
        "behind `legion deploy serve` or your own RobotServer). Exit status: 0 all subtasks "
        "succeeded, 1 a subtask failed or was stopped, 2 bad input.",
    )
    p.__class__ = _DeployParser
    p.add_argument(
        "run_dir",
        nargs="?",
        metavar="RUN_DIR",
        help="a training run folder whose agent to deploy (or give --agent)",
    )
    p.add_argument(
        "--agent",
        choices=("expert", "random", "adversarial"),
        help="a built-in policy instead of RUN_DIR: Meta-World's scripted expert, or a test policy",
    )
    p.add_argument("--robot", required=True, help="sim, sim:TASK, sim:SCENE or remote:HOST:PORT")
    p.add_argument(
        "--command",
        action="append",
        required=True,
        metavar="TEXT",
        help="the instruction; repeat for a sequence of subtasks",
    )
    p.add_argument("--out", help="log folder (default runs/deploy/<time>)")
    p.add_argument("--rate", type=float, default=20.0, help="control rate in Hz (default 20)")
    p.add_argument("--max-steps", type=int, default=150, help="steps per subtask (default 150)")
    p.add_argument(
        "--no-stop-on-success",
        action="store_true",
        help="run every subtask to the step limit even after the robot reports success",
    )
    p.add_argument("--calibration", help="calibration file (YAML/JSON); required for remote")
    p.add_argument("--shield", help="safety limits file (YAML/JSON); required for remote")
    p.add_argument("--task", help="the expert's task (default: the sim's, or from the command)")
    p.add_argument("--token-file", help="bridge token (remote robots; or $LEGION_BRIDGE_TOKEN)")
    p.add_argument("--estop-file", help="creating this file stops the robot (estop helper)")
    p.add_argument("--device", default="cpu", help="device for a trained agent (cpu, cuda)")
    p.add_argument(
        "--z-mode", default="sample", help="latent of a trained agent: sample, mean, recall"
    )
    p.add_argument("--encoder", help="sentence encoder for instructions (default: the run's)")
    _add_sim_options(p)
    p.set_defaults(func=cmd_deploy)

    c = argparse.ArgumentParser(
        prog="legion deploy calibrate",
        description="Fit a rigid transform (least squares, Kabsch) from paired measurements "
        "of the same points in two frames and write it into a calibration file. For the "
        "eye-to-hand camera: put a marker on the gripper, move the arm to 10+ positions "
        "spread over the workspace, and record each marker position as the robot computes it "
        "(base frame) and as the camera sees it (camera frame).",
    )
    c.add_argument("--pairs", required=True, help="CSV (header base_x,...,camera_z) or JSON")
    c.add_argument("--out", required=True, help="the calibration file to write (YAML/JSON)")
    c.add_argument(
        "--frame",
        default="base_from_camera",
        choices=("base_from_camera", "base_from_world"),
        help="which transform to fit (default base_from_camera)",
    )
    c.add_argument(
        "--update", help="start from this calibration file (default: --out when it exists)"
    )
    c.add_argument(
        "--max-rms",
        type=float,
        default=0.01,
        help="fail when the fit's RMS residual exceeds this (m; default 0.01)",
    )
    c.set_defaults(func=cmd_calibrate)

    s = argparse.ArgumentParser(
        prog="legion deploy serve",
        description="Serve a simulated robot over the network bridge (loopback only), as a "
        "robot-side process would serve a real arm; `legion deploy ... --robot "
        "remote:127.0.0.1:PORT` drives it. Every session's end stops the robot; each new "
        "session starts a new episode.",
    )
    s.add_argument("--robot", required=True, help="sim:TASK or sim:SCENE")
    s.add_argument("--host", default="127.0.0.1", help="listen address (loopback only)")
    s.add_argument("--port", type=int, default=47650, help="TCP port (0: any free port)")
    s.add_argument(
        "--token-file", help="shared secret (created when missing; or $LEGION_BRIDGE_TOKEN)"
    )
    s.add_argument("--heartbeat-timeout", type=float, default=0.5, help="seconds (default 0.5)")
    s.add_argument("--duration", type=float, help="stop serving after this many seconds")
    s.add_argument("--port-file", help="write the port here once listening")
    s.add_argument("--events", help="append the server's events here (JSON lines)")
    s.add_argument(
        "--write-config",
        metavar="DIR",
        help="write the simulated lab's calibration.yaml and shield.yaml here",
    )
    _add_sim_options(s)
    s.set_defaults(func=cmd_serve)

    e = argparse.ArgumentParser(
        prog="legion deploy estop",
        description="Emergency-stop a running deployment started with --estop-file FILE.",
    )
    e.add_argument("--file", required=True, help="the deployment's --estop-file")
    e.add_argument("--reason", default="", help="recorded in the deployment log")
    e.set_defaults(func=cmd_estop)

    p.helpers = {"calibrate": c, "serve": s, "estop": e}


# --------------------------------------------------------------------------- helpers


def _sim_config(task: str, args: argparse.Namespace, scene: bool = False):
    from legion.deploy.sim import SimConfig
    from legion.errors import LegionError

    for name in ("noise", "latency", "drop_rate"):
        if getattr(args, name) < 0:
            raise LegionError(f"--{name.replace('_', '-')} must be >= 0")
    if args.drop_rate >= 1:
        raise LegionError("--drop-rate must be below 1")
    cfg = SimConfig(task, seed=args.seed, layout_mode=args.layout_mode, scene=scene)
    return cfg.with_noise(args.noise, args.latency, args.drop_rate)


#: Meta-World's simulated arm lags its target far more than a stiff industrial arm (up to
#: ~22 cm while pushing a door): the simulated lab allows that much tracking error.
SIM_TRACKING_ERROR = 0.3


def _parse_remote(spec: str) -> tuple[str, int]:
    from legion.errors import LegionError

    rest = spec[len("remote:") :]
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit():
        raise LegionError(f"bad robot {spec!r}: use remote:HOST:PORT, e.g. remote:127.0.0.1:47650")
    return host, int(port)


def _fmt_stats(s: dict[str, Any] | None) -> str:
    if not s:
        return "n/a"
    return f"p50 {s['p50_ms']:.2f} ms, p95 {s['p95_ms']:.2f} ms, max {s['max_ms']:.2f} ms"


def cmd_deploy(args: argparse.Namespace) -> int:
    import signal
    import threading
    import time
    from pathlib import Path

    from legion.deploy.agents import load_frozen_agent, make_agent, resolve_task
    from legion.deploy.calibration import load_calibration
    from legion.deploy.estop import EmergencyStop
    from legion.deploy.runtime import Deployment, DeploymentLog, LoopConfig, validate_instruction
    from legion.deploy.shield import load_shield_config
    from legion.errors import LegionError

    if bool(args.run_dir) == bool(args.agent):
        raise LegionError("give either RUN_DIR (a trained agent) or --agent (a built-in policy)")
    loop = LoopConfig(
        rate_hz=args.rate, max_steps=args.max_steps, stop_on_success=not args.no_stop_on_success
    )
    robot_spec = args.robot.strip()
    robot: Any
    task = args.task
    sim_cfg = None
    scene_catalogue = None  # a simulated scene: the expert resolves each subtask in it
    if robot_spec == "sim" or robot_spec.startswith("sim:"):
        from legion.deploy.sim import SimRobot, parse_sim_target

        target = parse_sim_target(robot_spec)
        if target is None:
            first = validate_instruction(args.command[0])
            target = (task or resolve_task(first, encoder=args.encoder), False)
            print(f"legion deploy: {first!r} → simulated task {target[0]}", file=sys.stderr)
        sim_name, is_scene = target
        if not is_scene:
            task = task or sim_name
        sim_cfg = _sim_config(sim_name, args, scene=is_scene)
        robot = SimRobot(sim_cfg)
        if is_scene:
            scene_catalogue = robot.physics.catalogue
    elif robot_spec.startswith("remote:"):
        from legion.deploy.bridge import RemoteRobot, load_token

        if not args.calibration or not args.shield:
            raise LegionError("a remote robot needs --calibration FILE and --shield FILE")
        host, port = _parse_remote(robot_spec)
        robot = RemoteRobot(host, port, load_token(args.token_file))
    else:
        raise LegionError(
            f"unknown robot {robot_spec!r}: use sim, sim:TASK, sim:SCENE or remote:HOST:PORT"
        )

    # From here on a robot is connected: whatever goes wrong leaves it stopped.
    try:
        if args.calibration:
            calibration = load_calibration(args.calibration)
        else:
            assert sim_cfg is not None
            calibration = sim_cfg.calibration()
        if args.shield:
            shield = load_shield_config(args.shield, calibration.base_from_world)
        else:
            assert sim_cfg is not None
            shield = sim_cfg.shield_config(max_tracking_error=SIM_TRACKING_ERROR)
        if args.run_dir:
            agent = load_frozen_agent(
                args.run_dir, device=args.device, z_mode=args.z_mode, encoder=args.encoder
            )
            agent_name = f"{args.run_dir} ({agent.summary()})"
        else:
            agent = make_agent(args.agent, task=task, seed=args.seed, catalogue=scene_catalogue)
            agent_name = args.agent + (f" ({task})" if args.agent == "expert" and task else "")
        out = Path(args.out) if args.out else Path("runs/deploy") / time.strftime("%Y%m%d-%H%M%S")
        log = DeploymentLog(out)
        if sim_cfg is not None and not args.calibration:
            calibration.save(out / "calibration.yaml")
    except BaseException as err:
        robot.stop(f"not starting: {err}")
        if hasattr(robot, "close"):
            robot.close()
        raise
    estop = EmergencyStop(args.estop_file).watch()
    if threading.current_thread() is threading.main_thread() and hasattr(signal, "SIGUSR1"):
        signal.signal(
            signal.SIGUSR1,
            lambda *_: threading.Thread(target=estop.trigger, args=("SIGUSR1",)).start(),
        )
    print(
        f"legion deploy: robot {robot_spec}, agent {agent_name} "
        f"({getattr(agent, 'obs_layout', '?')}), {loop.rate_hz:g} Hz, "
        f"≤{loop.max_steps} steps per subtask",
        file=sys.stderr,
    )
    dep = Deployment(
        agent,
        robot,
        calibration=calibration,
        shield=shield,
        loop=loop,
        log=log,
        estop=estop,
        info={
            "robot": robot_spec,
            "agent": agent_name,
            "commands": list(args.command),
            **({"trained_agent": agent.describe()} if args.run_dir else {}),
        },
    )
    try:
        result = dep.run(args.command)
    finally:
        estop.close()
        log.close()
        if hasattr(robot, "close"):
            robot.close()
    n = len(args.command)
    for i, sub in enumerate(result.subtasks, 1):
        secs = sub.steps / loop.rate_hz
        what = f"{sub.status.replace('_', ' ')} after {sub.steps} steps (~{secs:.1f} s)"
        if sub.stop_reason and sub.status == "stopped":
            what += f": {sub.stop_reason}"
        print(f"[{i}/{n}] {sub.instruction!r}: {what}")
        t = sub.timing
        per = t.get("period")
        if per:
            print(
                f"      period {per['mean_ms']:.2f} ± {per['std_ms']:.2f} ms, jitter "
                f"{_fmt_stats(t.get('jitter'))}; overruns {sub.overruns}"
            )
        print(f"      inference {_fmt_stats(t.get('inference'))}")
        ivs = ", ".join(f"{k} {v}" for k, v in sorted(sub.interventions.items())) or "none"
        print(f"      shield interventions: {ivs}")
    if result.emergency_stop:
        print(f"emergency stop: {result.emergency_stop}")
    print(f"log: {out}/ (steps.jsonl, events.jsonl, summary.json)")
    return 0 if result.success else 1


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from legion.deploy.calibration import (
        Calibration,
        fit_summary,
        load_calibration,
        load_point_pairs,
    )
    from legion.deploy.transforms import RigidTransform, fit_rigid
    from legion.errors import LegionError

    frame_a, _, frame_b = args.frame.partition("_from_")
    pts_a, pts_b = load_point_pairs(args.pairs, frame_a, frame_b)
    fit = fit_rigid(pts_b, pts_a)
    summary = fit_summary(fit)
    print(
        f"fit {args.frame} from {summary['pairs']} pairs: RMS residual "
        f"{fit.rms * 1e3:.2f} mm, max {fit.max * 1e3:.2f} mm"
    )
    if fit.rms > args.max_rms:
        raise LegionError(
            f"the fit's RMS residual {fit.rms * 1e3:.1f} mm exceeds --max-rms "
            f"{args.max_rms * 1e3:.1f} mm: check the pairs (swapped columns? a moved camera? "
            "units in mm?)"
        )
    out = Path(args.out)
    base = args.update or (str(out) if out.exists() else None)
    identity = RigidTransform.identity()
    if base:
        calib = load_calibration(base)
    else:
        calib = Calibration(base_from_world=identity, base_from_camera=identity)
        other = "base_from_world" if args.frame == "base_from_camera" else "base_from_camera"
        print(f"note: {other} is the identity in the new file; set it before deploying")
    fits = dict(calib.meta.get("fit") or {})
    fits[args.frame] = summary
    meta = dict(calib.meta, fit=fits)
    calib = calib.replace(**{args.frame: fit.transform, "meta": meta})
    calib.save(out)
    t = fit.transform
    print(f"translation (m): {[round(float(x), 4) for x in t.translation]}")
    print(f"rotation (quaternion wxyz): {[round(float(x), 5) for x in t.quaternion]}")
    print(f"wrote {out}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from legion.deploy.bridge import RobotServer, create_token_file, load_token
    from legion.deploy.sim import SimRobot, parse_sim_target
    from legion.errors import LegionError

    target = parse_sim_target(args.robot.strip()) if args.robot.startswith("sim") else None
    if target is None:
        raise LegionError(
            "`legion deploy serve` serves a simulated robot: --robot sim:TASK or sim:SCENE"
        )
    if args.token_file and not Path(args.token_file).exists():
        create_token_file(args.token_file)
        print(f"created token file {args.token_file}", file=sys.stderr)
    token = load_token(args.token_file)
    cfg = _sim_config(target[0], args, scene=target[1])
    robot = SimRobot(cfg)
    if args.write_config:
        d = Path(args.write_config)
        cfg.calibration().save(d / "calibration.yaml")
        import yaml

        shield = cfg.shield_dict(max_tracking_error=SIM_TRACKING_ERROR)
        text = yaml.safe_dump(shield, sort_keys=False, default_flow_style=None)
        (d / "shield.yaml").write_text("# safety limits of the simulated lab\n" + text, "utf-8")
        print(f"wrote {d / 'calibration.yaml'} and {d / 'shield.yaml'}", file=sys.stderr)
    events = open(args.events, "a", encoding="utf-8") if args.events else None  # noqa: SIM115

    def on_event(ev: dict[str, Any]) -> None:
        line = json.dumps(ev)
        print(f"legion deploy serve: {line}", file=sys.stderr, flush=True)
        if events is not None:
            events.write(line + "\n")
            events.flush()

    server = RobotServer(
        robot,
        token,
        args.host,
        args.port,
        heartbeat_timeout=args.heartbeat_timeout,
        on_event=on_event,
        on_session=robot.reset,
    )
    if args.port_file:
        Path(args.port_file).write_text(f"{server.address[1]}\n", "utf-8")
    try:
        server.serve(duration=args.duration)
    finally:
        robot.stop("server exiting")
        if events is not None:
            events.close()
    return 0


def cmd_estop(args: argparse.Namespace) -> int:
    from legion.deploy.estop import trigger_file

    trigger_file(args.file, args.reason)
    print(f"emergency stop requested through {args.file}")
    return 0
