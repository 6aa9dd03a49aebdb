"""The network bridge: a robot-side process on loopback, authentication, dropped
connections, heartbeats, tampering, and a whole deployment across the process boundary."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from legion.deploy import bridge
from legion.deploy.agents import ExpertAgent
from legion.deploy.bridge import BridgeError, RemoteRobot, RobotServer, load_token
from legion.deploy.calibration import load_calibration
from legion.deploy.interface import Command
from legion.deploy.runtime import Deployment, LoopConfig
from legion.deploy.shield import load_shield_config
from legion.deploy.testing import PointRobot
from legion.errors import LegionError

TOKEN = b"correct-horse-battery-staple-42"
WRONG = b"incorrect-horse-battery-staple"
SRC = str(Path(__file__).resolve().parents[1] / "src")


def env():
    e = dict(os.environ)
    e["PYTHONPATH"] = SRC + os.pathsep + e.get("PYTHONPATH", "")
    return e


def wait_for(predicate, timeout=5.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def a_command(p=(0.0, 0.0, 0.3)):
    return Command(p, [1, 0, 0, 0], np.zeros(3), 0.04, 20.0)


@pytest.fixture
def server():
    robot = PointRobot()
    events = []
    srv = RobotServer(robot, TOKEN, heartbeat_timeout=0.3, on_event=events.append).start()
    yield srv, robot, events
    srv.close()


# --------------------------------------------------------------------------- in-process server


def test_observe_send_stop_over_loopback(server):
    srv, robot, events = server
    host, port = srv.address
    assert host == "127.0.0.1"
    with RemoteRobot(host, port, TOKEN) as remote:
        assert abs(remote.clock_offset) < 0.05  # same host, same monotonic clock
        obs = remote.observe()
        assert np.allclose(obs.state.position, robot.position)
        assert {d.label for d in obs.detections} == {"obj1", "goal"}
        assert abs(obs.state.stamp - time.monotonic()) < 0.5
        remote.send(a_command((0.01, 0.0, 0.3)))
        assert np.allclose(robot.position, [0.01, 0.0, 0.3])
        remote.stop("operator")
        assert robot.stopped and "operator" in robot.stops[0][1]
        with pytest.raises(BridgeError, match="robot stopped"):
            remote.send(a_command())
    assert any(e["event"] == "session" for e in events)


def test_wrong_token_is_refused_and_cannot_touch_the_robot(server):
    srv, robot, events = server
    with pytest.raises(BridgeError, match="authentication failed"):
        RemoteRobot(*srv.address, WRONG)
    wait_for(lambda: any(e["event"] == "refused" for e in events), what="refusal")
    assert not robot.stopped and robot.commands == []


def test_a_second_commander_is_refused(server):
    srv, _, _ = server
    with RemoteRobot(*srv.address, TOKEN), pytest.raises(BridgeError, match="busy"):
        RemoteRobot(*srv.address, TOKEN)


def test_silent_client_is_stopped_by_the_heartbeat_timeout(server):
    srv, robot, events = server
    remote = RemoteRobot(*srv.address, TOKEN, heartbeat=60.0)  # never pings
    remote.observe()
    wait_for(lambda: robot.stopped, timeout=3.0, what="heartbeat stop")
    assert "heartbeat timeout" in robot.stops[0][1]
    remote._closed.set()
    remote._sock.close()


def test_pings_keep_an_idle_session_alive(server):
    srv, robot, _ = server
    with RemoteRobot(*srv.address, TOKEN, heartbeat=0.05) as remote:
        time.sleep(0.8)  # well past the 0.3 s heartbeat timeout
        assert not robot.stopped
        remote.observe()
    wait_for(lambda: robot.stopped, what="stop at bye")


def test_dropped_connection_stops_the_robot(server):
    srv, robot, events = server
    remote = RemoteRobot(*srv.address, TOKEN)
    remote.send(a_command())
    remote._closed.set()
    remote._sock.shutdown(socket.SHUT_RDWR)
    remote._sock.close()
    wait_for(lambda: robot.stopped, timeout=2.0, what="stop after drop")
    assert "connection lost" in robot.stops[0][1]


def test_forged_message_stops_the_robot(server):
    srv, robot, _ = server
    remote = RemoteRobot(*srv.address, TOKEN)
    payload = json.dumps({"op": "send", "seq": remote._chan.send_seq}).encode()
    bridge._send_raw(remote._sock, b"\0" * 32 + payload)  # a tag made without the key
    wait_for(lambda: robot.stopped, what="stop after forgery")
    assert "authentication failed" in robot.stops[0][1]
    remote._sock.close()


def test_replayed_message_stops_the_robot(server):
    srv, robot, _ = server
    remote = RemoteRobot(*srv.address, TOKEN)
    chan = remote._chan
    chan.send({"op": "ping"})
    chan.recv()
    chan.send_seq -= 1  # send seq n again: a replay
    chan.send({"op": "ping"})
    wait_for(lambda: robot.stopped, what="stop after replay")
    assert "out of sequence" in robot.stops[0][1]
    remote._sock.close()


def test_server_refuses_non_loopback_addresses_and_short_tokens():
    with pytest.raises(LegionError, match="loopback only"):
        RobotServer(PointRobot(), TOKEN, host="0.0.0.0")
    with pytest.raises(LegionError, match="at least 16"):
        RobotServer(PointRobot(), b"short")


def test_token_loading(tmp_path, monkeypatch):
    monkeypatch.delenv(bridge.TOKEN_ENV, raising=False)
    with pytest.raises(LegionError, match="no bridge token"):
        load_token()
    path = bridge.create_token_file(tmp_path / "token")
    assert (path.stat().st_mode & 0o777) == 0o600
    assert len(load_token(path)) >= 32
    (tmp_path / "weak").write_text("abc\n")
    with pytest.raises(LegionError, match="too short"):
        load_token(tmp_path / "weak")
    monkeypatch.setenv(bridge.TOKEN_ENV, TOKEN.decode())
    assert load_token() == TOKEN


CLIENT = """
import sys, time
from legion.deploy.bridge import RemoteRobot
robot = RemoteRobot("127.0.0.1", int(sys.argv[1]), sys.argv[2].encode())
print("connected", flush=True)
while True:
    robot.observe()
    time.sleep(0.02)
"""


def test_killed_agent_process_stops_the_robot(server):
    srv, robot, _ = server
    proc = subprocess.Popen(
        [sys.executable, "-c", CLIENT, str(srv.address[1]), TOKEN.decode()],
        stdout=subprocess.PIPE,
        env=env(),
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "connected"
        time.sleep(0.1)
        assert not robot.stopped
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=5)
        wait_for(lambda: robot.stopped, timeout=2.0, what="stop after SIGKILL")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "connection lost" in robot.stops[0][1] or "heartbeat" in robot.stops[0][1]


# --------------------------------------------------------------------------- robot-side process


@pytest.fixture(scope="module")
def sim_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("serve")
    token, port_file, events = d / "token", d / "port", d / "events.jsonl"
    cmd = [
        sys.executable, "-m", "legion.cli", "deploy", "serve",
        "--robot", "sim:reach", "--port", "0", "--port-file", str(port_file),
        "--token-file", str(token), "--events", str(events), "--duration", "60",
        "--write-config", str(d), "--seed", "1",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env(), stderr=subprocess.DEVNULL)
    try:
        wait_for(port_file.exists, timeout=60, what="robot server start")
        wait_for(lambda: port_file.read_text().strip(), timeout=5, what="port")
        yield int(port_file.read_text()), load_token(token), d, events
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def read_events(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_robot_process_refuses_a_wrong_token(sim_server):
    port, _, _, events = sim_server
    with pytest.raises(BridgeError, match="authentication failed"):
        RemoteRobot("127.0.0.1", port, WRONG)
    wait_for(
        lambda: any(e["event"] == "refused" for e in read_events(events)), what="refusal logged"
    )


def test_deployment_across_the_process_boundary(sim_server, tmp_path):
    """The expert, in this process, drives the simulated robot in the server process at
    20 Hz through the bridge, with the calibration and limits the robot side wrote; the
    session's end stops the robot."""
    port, token, d, events = sim_server
    remote = RemoteRobot("127.0.0.1", port, token)
    calibration = load_calibration(d / "calibration.yaml")
    shield = load_shield_config(d / "shield.yaml", calibration.base_from_world)
    dep = Deployment(
        ExpertAgent("reach"),
        remote,
        calibration=calibration,
        shield=shield,
        loop=LoopConfig(rate_hz=20),
    )
    try:
        result = dep.run("reach the goal")
    finally:
        remote.close()
    sub = result.subtasks[0]
    assert sub.status == "success", (sub, result.stop_reason)
    assert sub.timing["period"]["n"] > 0 and sub.timing["obs_age"]["max_ms"] < 500
    wait_for(lambda: any(e["event"] == "stop" for e in read_events(events)), what="stop logged")


def test_robot_process_stops_the_robot_when_the_connection_drops(sim_server):
    port, token, _, events = sim_server
    before = len([e for e in read_events(events) if e["event"] == "stop"])
    remote = RemoteRobot("127.0.0.1", port, token)
    remote.observe()
    remote._closed.set()
    remote._sock.close()  # no bye: the connection just drops

    def stopped():
        stops = [e for e in read_events(events) if e["event"] == "stop"]
        return len(stops) > before and "connection lost" in stops[-1]["reason"]

    wait_for(stopped, timeout=5.0, what="stop after drop")
