"""The network bridge: a robot driven from its own process, the agent in another.

The robot side wraps any :class:`~legion.deploy.interface.Robot` in a :class:`RobotServer`;
the agent side uses :class:`RemoteRobot`, itself a ``Robot``, so the runtime cannot tell the
difference. The transport is plain TCP from the standard library:

* **Framing.** Each message is a 4-byte big-endian length, then the bytes. Before
  authentication the bytes are UTF-8 JSON; after it, a 32-byte HMAC-SHA256 tag followed by
  the JSON.
* **Handshake** (mutual, the token never crosses the wire). Server → ``{"protocol",
  "nonce", "time"}``; client → ``{"protocol", "nonce", "proof"}`` with
  ``proof = HMAC(token, "client|" + server_nonce + client_nonce)``; the server checks it
  with a constant-time compare and answers ``{"ok": true, "proof": HMAC(token, "server|" +
  ...)}`` (or an error, and hangs up). Both derive ``key = HMAC(token, "session|" + ...)``.
* **Messages.** Every later message carries ``seq`` (0, 1, 2, … per direction) and is
  tagged ``HMAC(key, direction + json)`` with direction ``c2s`` or ``s2c``: a forged,
  altered, replayed or reordered message is detected, and the robot is stopped.
* **Requests** (client → server, one answer each): ``observe`` → ``{"ok", "observation"}``,
  ``send`` with ``command`` → ``{"ok"}``, ``stop`` with ``reason``, ``ping`` →
  ``{"ok", "time"}`` (the heartbeat, and the clock-offset estimate), ``begin`` with
  ``instruction`` (a subtask starts; robots that do not care ignore it), ``bye``.
* **Safety.** The server binds to loopback unless explicitly allowed otherwise, serves one
  commander at a time (others are told ``busy``), and stops the robot when a session ends for
  any reason: ``bye``, a dropped connection, no message for ``heartbeat_timeout`` seconds, a
  bad tag. The client pings whenever it has been quiet for ``heartbeat`` seconds.

The choice of the standard library over ZeroMQ or gRPC: the traffic is one small
request/answer pair per control period on one link; TCP gives ordering and tells a dead
peer at once; HMAC gives authentication without keys to distribute beyond one token; and
a robot-side implementation in any language (a ROS 2 node in C++ or Python) needs only a
socket, JSON and HMAC-SHA256, no extra dependency to install on the robot computer. It does
not encrypt: observations and commands are readable on the wire, which is why it stays on
loopback (use an SSH tunnel or a VPN to reach another host).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import ipaddress
import json
import os
import secrets
import socket
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from legion.deploy.interface import Command, Robot, RobotObservation
from legion.errors import LegionError

PROTOCOL = "legion-bridge/1"
MAX_FRAME = 1 << 20
TAG = 32
TOKEN_ENV = "LEGION_BRIDGE_TOKEN"
MIN_TOKEN_CHARS = 16
DEFAULT_PORT = 47650


class BridgeError(LegionError):
    """The bridge failed: refused, timed out, disconnected or tampered with."""


# --------------------------------------------------------------------------- tokens


def load_token(token_file: str | Path | None = None, env: str = TOKEN_ENV) -> bytes:
    """The shared secret: from ``token_file`` (its first line) or the environment
    variable ``env``. At least 16 characters."""
    if token_file is not None:
        path = Path(token_file)
        try:
            text = path.read_text("utf-8").strip()
        except OSError as err:
            raise LegionError(f"cannot read the bridge token file {path}: {err.strerror}") from None
        where = str(path)
    else:
        text = os.environ.get(env, "").strip()
        where = f"${env}"
        if not text:
            raise LegionError(
                f"no bridge token: give --token-file FILE or set {env} (both sides need the "
                "same secret; `legion deploy serve` creates a token file when none exists)"
            )
    if len(text) < MIN_TOKEN_CHARS:
        raise LegionError(
            f"the bridge token in {where} is too short ({len(text)} characters; "
            f"use at least {MIN_TOKEN_CHARS})"
        )
    return text.encode("utf-8")


def create_token_file(path: str | Path) -> Path:
    """Write a fresh random token to ``path``, readable by its owner only."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(secrets.token_urlsafe(32) + "\n")
    return path


def check_bind_host(host: str, allow_remote: bool = False) -> str:
    """``host`` when it is a loopback address (or remote binding is allowed)."""
    try:
        infos = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise LegionError(f"cannot resolve bridge host {host!r}: {err}") from None
    addrs = {info[4][0] for info in infos}
    if not allow_remote and not all(ipaddress.ip_address(a).is_loopback for a in addrs):
        raise LegionError(
            f"refusing to listen on {host!r} ({', '.join(sorted(addrs))}): the bridge listens "
            "on loopback only (127.0.0.1); it does not encrypt, so reach other hosts through an "
            "SSH tunnel or a VPN (or, knowingly, serve from Python with allow_remote=True)"
        )
    return sorted(addrs)[0]


def _mac(key: bytes, *parts: bytes) -> bytes:
    return hmac.new(key, b"".join(parts), hashlib.sha256).digest()


# --------------------------------------------------------------------------- framing


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("connection closed by the peer")
        buf += chunk
    return bytes(buf)


def _send_raw(sock: socket.socket, data: bytes) -> None:
    sock.sendall(struct.pack(">I", len(data)) + data)


def _recv_raw(sock: socket.socket) -> bytes:
    (n,) = struct.unpack(">I", _recv_exact(sock, 4))
    if n > MAX_FRAME:
        raise BridgeError(f"frame of {n} bytes exceeds the limit of {MAX_FRAME}")
    return _recv_exact(sock, n)


def _dumps(body: dict[str, Any]) -> bytes:
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _loads(data: bytes) -> dict[str, Any]:
    try:
        body = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise BridgeError(f"malformed message: {err}") from None
    if not isinstance(body, dict):
        raise BridgeError("malformed message: not a JSON object")
    return body


class _Channel:
    """An authenticated, sequenced message channel over a connected socket."""

    def __init__(self, sock: socket.socket, key: bytes, send_dir: bytes, recv_dir: bytes):
        self.sock = sock
        self.key = key
        self.send_dir, self.recv_dir = send_dir, recv_dir
        self.send_seq = 0
        self.recv_seq = 0

    def send(self, body: dict[str, Any]) -> None:
        payload = _dumps({**body, "seq": self.send_seq})
        _send_raw(self.sock, _mac(self.key, self.send_dir, payload) + payload)
        self.send_seq += 1

    def recv(self) -> dict[str, Any]:
        data = _recv_raw(self.sock)
        tag, payload = data[:TAG], data[TAG:]
        if len(data) < TAG or not hmac.compare_digest(tag, _mac(self.key, self.recv_dir, payload)):
            raise BridgeError("message authentication failed (forged or corrupted message)")
        body = _loads(payload)
        if body.get("seq") != self.recv_seq:
            raise BridgeError(
                f"message out of sequence (got {body.get('seq')}, expected {self.recv_seq}): "
                "replayed or lost"
            )
        self.recv_seq += 1
        return body


def _proofs(token: bytes, server_nonce: bytes, client_nonce: bytes) -> tuple[bytes, bytes, bytes]:
    n = server_nonce + client_nonce
    return _mac(token, b"client|", n), _mac(token, b"server|", n), _mac(token, b"session|", n)


# --------------------------------------------------------------------------- server


class RobotServer:
    """Serves a :class:`Robot` to one authenticated agent process at a time (see the module
    docstring). ``on_event(dict)`` receives sessions, refusals and stops."""

    def __init__(
        self,
        robot: Robot,
        token: bytes,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        allow_remote: bool = False,
        heartbeat_timeout: float = 0.5,
        handshake_timeout: float = 2.0,
        on_event: Callable[[dict[str, Any]], None] | None = None,
        on_session: Callable[[], None] | None = None,
    ) -> None:
        if len(token) < MIN_TOKEN_CHARS:
            raise LegionError(f"the bridge token must have at least {MIN_TOKEN_CHARS} characters")
        self.robot = robot
        self.token = token
        self.heartbeat_timeout = float(heartbeat_timeout)
        self.handshake_timeout = float(handshake_timeout)
        self.on_event = on_event
        self.on_session = on_session
        bind = check_bind_host(host, allow_remote)
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((bind, port))
        except OSError as err:
            self._listener.close()
            raise LegionError(f"cannot listen on {bind}:{port}: {err.strerror}") from None
        self._listener.listen(4)
        self._listener.settimeout(0.05)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._closed = threading.Event()
        self._busy = threading.Lock()
        self._thread: threading.Thread | None = None
        self._sessions: list[threading.Thread] = []
        self.sessions = 0

    def _emit(self, event: str, **fields: Any) -> None:
        if self.on_event is not None:
            self.on_event({"t": round(time.monotonic(), 6), "event": event, **fields})

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> RobotServer:
        """Serve in a background thread (until :meth:`close`)."""
        self._thread = threading.Thread(target=self.serve, name="legion-bridge", daemon=True)
        self._thread.start()
        return self

    def serve(self, duration: float | None = None) -> None:
        """Accept sessions until :meth:`close` (or for ``duration`` seconds)."""
        end = None if duration is None else time.monotonic() + duration
        self._emit("listening", host=self.address[0], port=self.address[1])
        try:
            while not self._closed.is_set():
                if end is not None and time.monotonic() >= end:
                    break
                try:
                    conn, peer = self._listener.accept()
                except TimeoutError:
                    continue
                except OSError:
                    break
                t = threading.Thread(target=self._session, args=(conn, peer), daemon=True)
                self._sessions.append(t)
                t.start()
        finally:
            self._listener.close()
            for t in self._sessions:
                t.join(timeout=self.heartbeat_timeout + 1.0)

    def close(self) -> None:
        self._closed.set()
        if self._thread is not None:
            self._thread.join(timeout=self.heartbeat_timeout + 2.0)

    def __enter__(self) -> RobotServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ one session

    def _handshake(self, conn: socket.socket, peer: str) -> _Channel | None:
        conn.settimeout(self.handshake_timeout)
        nonce = secrets.token_bytes(16)
        _send_raw(
            conn, _dumps({"protocol": PROTOCOL, "nonce": nonce.hex(), "time": time.monotonic()})
        )
        msg = _loads(_recv_raw(conn))
        try:
            client_nonce = bytes.fromhex(str(msg.get("nonce", "")))
            proof = bytes.fromhex(str(msg.get("proof", "")))
        except ValueError:
            client_nonce, proof = b"", b""
        if msg.get("protocol") != PROTOCOL:
            _send_raw(
                conn,
                _dumps(
                    {"ok": False, "error": f"unsupported protocol; this robot speaks {PROTOCOL}"}
                ),
            )
            self._emit("refused", peer=peer, reason="protocol")
            return None
        want, server_proof, key = _proofs(self.token, nonce, client_nonce)
        if len(client_nonce) != 16 or not hmac.compare_digest(proof, want):
            _send_raw(conn, _dumps({"ok": False, "error": "authentication failed"}))
            self._emit("refused", peer=peer, reason="authentication failed")
            return None
        if not self._busy.acquire(blocking=False):
            _send_raw(conn, _dumps({"ok": False, "error": "busy: another agent is connected"}))
            self._emit("refused", peer=peer, reason="busy")
            return None
        try:
            _send_raw(conn, _dumps({"ok": True, "proof": server_proof.hex()}))
        except BaseException:
            self._busy.release()
            raise
        return _Channel(conn, key, b"s2c", b"c2s")

    def _session(self, conn: socket.socket, peer_addr: Any) -> None:
        peer = f"{peer_addr[0]}:{peer_addr[1]}"
        authed = False
        reason = "session ended"
        try:
            with conn:
                try:
                    chan = self._handshake(conn, peer)
                except (OSError, ConnectionError, BridgeError, ValueError) as err:
                    self._emit("refused", peer=peer, reason=f"handshake failed: {err}")
                    return
                if chan is None:
                    return
                authed = True
                self.sessions += 1
                if self.on_session is not None:
                    self.on_session()
                self._emit("session", peer=peer)
                conn.settimeout(self.heartbeat_timeout)
                reason = self._serve_session(chan)
        finally:
            if authed:
                self.robot.stop(f"bridge: {reason}")
                self._emit("stop", peer=peer, reason=reason)
                self._busy.release()

    def _serve_session(self, chan: _Channel) -> str:
        stopped = False
        while not self._closed.is_set():
            try:
                msg = chan.recv()
            except TimeoutError:
                return f"heartbeat timeout (no message for {self.heartbeat_timeout:g} s)"
            except (ConnectionError, OSError) as err:
                return f"connection lost ({err})"
            except BridgeError as err:
                return str(err)
            op = msg.get("op")
            try:
                if op == "observe":
                    chan.send({"ok": True, "observation": self.robot.observe().to_dict()})
                elif op == "send":
                    if stopped:
                        chan.send({"ok": False, "error": "robot stopped"})
                        continue
                    self.robot.send(Command.from_dict(msg["command"]))
                    chan.send({"ok": True})
                elif op == "stop":
                    stopped = True
                    self.robot.stop(f"bridge: {msg.get('reason') or 'stop requested'}")
                    chan.send({"ok": True})
                elif op == "ping":
                    chan.send({"ok": True, "time": time.monotonic()})
                elif op == "begin":
                    begin = getattr(self.robot, "begin_subtask", None)
                    if begin is not None:
                        begin(str(msg.get("instruction", "")))
                    chan.send({"ok": True})
                elif op == "bye":
                    chan.send({"ok": True})
                    return "agent said bye"
                else:
                    chan.send({"ok": False, "error": f"unknown op {op!r}"})
            except (ConnectionError, OSError) as err:
                return f"connection lost ({err})"
            except (KeyError, TypeError, ValueError) as err:
                try:
                    chan.send({"ok": False, "error": f"bad request: {err}"})
                except OSError:
                    return "connection lost"
        return "server closing"


# --------------------------------------------------------------------------- client


class RemoteRobot:
    """The agent side of the bridge: a :class:`Robot` whose calls go to a
    :class:`RobotServer`. Timestamps in observations are converted to this host's
    monotonic clock (offset estimated from a ping at connect time)."""

    def __init__(
        self,
        host: str,
        port: int,
        token: bytes,
        *,
        timeout: float = 1.0,
        heartbeat: float = 0.1,
    ) -> None:
        self.address = (host, int(port))
        self.timeout = float(timeout)
        self._lock = threading.Lock()
        try:
            sock = socket.create_connection(self.address, timeout=self.timeout)
        except OSError as err:
            raise BridgeError(
                f"cannot connect to the robot at {host}:{port}: {err.strerror or err}"
            ) from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        try:
            self._chan = self._handshake(token)
        except BaseException:
            sock.close()
            raise
        self._last = time.monotonic()
        self.clock_offset = 0.0
        self.clock_offset = self._estimate_offset()
        self._closed = threading.Event()
        self._heartbeat = float(heartbeat)
        self._hb = threading.Thread(target=self._heartbeats, name="legion-bridge-hb", daemon=True)
        self._hb.start()

    def _handshake(self, token: bytes) -> _Channel:
        try:
            hello = _loads(_recv_raw(self._sock))
            if hello.get("protocol") != PROTOCOL:
                raise BridgeError(
                    f"the robot speaks {hello.get('protocol')!r}, this LEGION {PROTOCOL!r}"
                )
            server_nonce = bytes.fromhex(str(hello["nonce"]))
            client_nonce = secrets.token_bytes(16)
            proof, server_proof, key = _proofs(token, server_nonce, client_nonce)
            _send_raw(
                self._sock,
                _dumps({"protocol": PROTOCOL, "nonce": client_nonce.hex(), "proof": proof.hex()}),
            )
            answer = _loads(_recv_raw(self._sock))
        except (OSError, ConnectionError, KeyError, ValueError) as err:
            raise BridgeError(f"handshake with {self._where} failed: {err}") from None
        if not answer.get("ok"):
            raise BridgeError(f"the robot at {self._where} refused: {answer.get('error')}")
        got = bytes.fromhex(str(answer.get("proof", "")))
        if not hmac.compare_digest(got, server_proof):
            raise BridgeError(f"the robot at {self._where} failed to prove it knows the token")
        return _Channel(self._sock, key, b"c2s", b"s2c")

    @property
    def _where(self) -> str:
        return f"{self.address[0]}:{self.address[1]}"

    def _call(self, body: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            try:
                self._chan.send(body)
                answer = self._chan.recv()
            except TimeoutError:
                raise BridgeError(
                    f"the robot at {self._where} did not answer {body.get('op')!r} within "
                    f"{self.timeout:g} s"
                ) from None
            except (OSError, ConnectionError) as err:
                raise BridgeError(
                    f"lost the connection to the robot at {self._where}: {err}"
                ) from None
            self._last = time.monotonic()
        if not answer.get("ok"):
            raise BridgeError(f"the robot refused {body.get('op')!r}: {answer.get('error')}")
        return answer

    def _estimate_offset(self) -> float:
        t0 = time.monotonic()
        answer = self._call({"op": "ping"})
        t1 = time.monotonic()
        return (t0 + t1) / 2.0 - float(answer["time"])

    def _heartbeats(self) -> None:
        while not self._closed.wait(self._heartbeat / 2):
            if time.monotonic() - self._last >= self._heartbeat:
                try:
                    self._call({"op": "ping"})
                except BridgeError:
                    return

    # ------------------------------------------------------------------ Robot protocol

    def observe(self) -> RobotObservation:
        obs = RobotObservation.from_dict(self._call({"op": "observe"})["observation"])
        return obs.shifted(self.clock_offset)

    def send(self, command: Command) -> None:
        self._call({"op": "send", "command": command.to_dict()})

    def begin_subtask(self, instruction: str) -> None:
        self._call({"op": "begin", "instruction": instruction})

    def stop(self, reason: str = "") -> None:
        # If this fails the connection is gone, and the server stops the robot by itself.
        with contextlib.suppress(BridgeError):
            self._call({"op": "stop", "reason": reason})

    def close(self) -> None:
        """Say goodbye (the server stops the robot) and hang up."""
        self._closed.set()
        try:
            self._call({"op": "bye"})
        except BridgeError:
            pass
        finally:
            self._sock.close()
        self._hb.join(timeout=1.0)

    def __enter__(self) -> RemoteRobot:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
