"""`legion tasks`, `legion check-env`, `legion language`: output and bad input."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from legion.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("code", [0, 1, 2, 3])
def test_the_console_script_exits_with_the_commands_status(monkeypatch, code):
    import legion.cli

    monkeypatch.setattr(legion.cli, "main", lambda: code)
    with pytest.raises(SystemExit) as exit_:
        legion.cli.run()
    assert exit_.value.code == code


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_the_console_script_ends_by_the_signal_that_stopped_the_command(monkeypatch, sig):
    import legion.cli

    sent, handlers = [], {}
    monkeypatch.setattr(legion.cli, "main", lambda: 128 + sig)
    monkeypatch.setattr(legion.cli.signal, "signal", lambda s, h: handlers.update({s: h}))
    monkeypatch.setattr(legion.cli.os, "kill", lambda pid, s: sent.append((pid, s)))
    with pytest.raises(SystemExit):  # reached only because the kill above is a stand-in
        legion.cli.run()
    assert sent == [(os.getpid(), sig)] and handlers == {sig: signal.SIG_DFL}


def test_tasks_lists_catalogue(capsys):
    code, out, _ = run(capsys, "tasks")
    assert code == 0
    assert "50 tasks" in out and "* window-close" in out and "Slide the window shut." in out


def test_tasks_stream_json(capsys):
    code, out, _ = run(capsys, "tasks", "--stream", "few-shot", "--format", "json")
    data = json.loads(out)
    assert code == 0 and data["loops"] == 3 and data["tasks"][0] == "reach"
    assert len(data["descriptions"]["push"]) >= 3


def test_check_env_runs_the_expert(capsys):
    code, out, _ = run(capsys, "check-env", "drawer-close-v3", "--episodes", "2")
    assert code == 0
    assert "expert success 1.00 over 2 episodes" in out and "env steps/s" in out


@pytest.mark.parametrize(
    ("argv", "pattern"),
    [
        (["tasks", "--stream", "reach,pusj"], "unknown task 'pusj'; closest: push"),
        (["check-env", "windw-close"], "unknown task 'windw-close'; closest: window-close"),
        (["check-env", "reach", "--layout-mode", "odd"], "unknown layout mode 'odd'"),
        (["tasks", "--stream", "a,,b"], "item 2 is empty"),
        (["tasks", "--catalogue", "/nonexistent.toml"], "cannot read catalogue file"),
    ],
)
def test_bad_input_is_one_clear_line(capsys, argv, pattern):
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert pattern in err
    assert "Traceback" not in err


def test_malformed_catalogue_via_cli(capsys, tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[tasks.x]\nenv_id = "reach-v3"\ndescriptions = 3\n')
    code, _, err = run(capsys, "tasks", "--catalogue", str(f))
    assert code == 2 and f"{f}:3: field 'descriptions'" in err


def test_language_cosines(capsys):
    code, out, _ = run(capsys, "language", "cosines", "--stream", "reach,push,window-close")
    assert code == 0 and "centred cosines between different tasks" in out


def test_console_script_reports_errors_without_traceback():
    exe = Path(sys.executable).with_name("legion")
    assert exe.exists(), "the `legion` console script must be installed"
    proc = subprocess.run([str(exe), "check-env", "rech"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "legion: error: unknown task 'rech'; closest: reach" in proc.stderr
    assert "Traceback" not in proc.stderr
