"""Shared tools for tests that drive `legion` runs in real subprocesses."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

LEGION = [sys.executable, "-m", "legion.cli"]


#: Two tasks of 100 steps in 50-step episodes, tiny networks, one held-out layout: a stream
#: that trains in seconds in this process (``resolve_config("smoke", SMOKE_STREAM + [...])``).
SMOKE_STREAM = [
    "stream=reach,drawer-close",
    "steps_per_task=100",
    "warmup_steps=50",
    "episode_steps=50",
    "eval_every=100",
    "eval_layouts=1",
    "checkpoint_every=100",
    "log_every=50",
    "threads=1",
    "progress=false",
    "tensorboard=false",
    "sac.hidden=16",
    "sac.batch_size=16",
    "replay.record_every=25",
]

#: LEGION on that stream with a knowledge-space fit in each task.
SMOKE_LEGION = SMOKE_STREAM + [
    "agent=legion",
    "log_every=25",
    "legion.first_fit_step=40",
    "legion.refit_every=40",
    "legion.refit_samples=120",
    "legion.compare_z_modes=false",
]


def assert_resumes_bit_for_bit(cfg, tmp_path, monkeypatch, at=130, files=("eval.csv",)):
    """A run of ``cfg`` stopped by SIGTERM at env step ``at`` and resumed writes ``files`` and
    the training statistics of the same run never stopped; returns the resumed learner."""
    from legion.train.lifelong import TrainingStopped, make_learner

    reference = Path(tmp_path) / "reference"
    make_learner(cfg, reference).train()
    out = Path(tmp_path) / "run"
    learner = make_learner(cfg, out)
    signal_at_step(monkeypatch, learner, at, signal.SIGTERM)
    with pytest.raises(TrainingStopped):
        learner.train()
    resumed = make_learner(cfg, out, resume=True)
    resumed.train()
    for name in files:
        assert read_csv(out / name) == read_csv(reference / name), name
    assert training_rows(out) == training_rows(reference)
    return resumed


def slow_but(values, keep, ids=None):
    """Parameters of a test family: ``keep`` in the default suite, every other one marked slow
    (``make test-slow``), so that each family runs once in CI's budget and whole elsewhere."""
    out = []
    for i, v in enumerate(values):
        marks = () if v == keep else (pytest.mark.slow,)
        out.append(
            pytest.param(
                *v if isinstance(v, tuple) else (v,),
                marks=marks,
                id=None if ids is None else ids[i],
            )
        )
    return out


#: A very small stream on the smoke preset: two tasks, 600 steps each, checkpoints every 300,
#: tiny networks, one thread.
TINY = [
    "steps_per_task=600",
    "warmup_steps=150",
    "eval_every=300",
    "checkpoint_every=300",
    "log_every=150",
    "threads=1",
    "progress=false",
    "tensorboard=false",
    "sac.hidden=32",
    "sac.batch_size=32",
]


def legion(*args: str, env: dict[str, str] | None = None, check: bool = True):
    """Run ``legion ARGS`` in a subprocess; raise with its stderr if it fails and ``check``."""
    proc = subprocess.run(
        LEGION + list(args), capture_output=True, text=True, env={**os.environ, **(env or {})}
    )
    if check and proc.returncode != 0:
        raise AssertionError(proc.stderr)
    return proc


def read_csv(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


def training_rows(run: Path) -> list[list[str]]:
    """``train.csv`` without its wall-clock column (``steps_per_s``), which no resume repeats."""
    return [r[:-1] for r in read_csv(Path(run) / "train.csv")]


def assert_same_curves(run: Path, reference: Path) -> None:
    """A resumed run wrote the evaluation curves and training statistics of the reference."""
    assert read_csv(Path(run) / "eval.csv") == read_csv(Path(reference) / "eval.csv")
    assert training_rows(run) == training_rows(reference)


class Crash(Exception):
    """A crash injected into a run (:func:`crash_after_checkpoint`)."""


def crash_after_checkpoint(monkeypatch, step: int):
    """Make every ``Learner`` raise :class:`Crash` right after writing its checkpoint at
    ``step`` (the checkpoint intact, as when a job dies); returns a function that undoes it."""
    from legion.train.lifelong import Learner

    checkpoint = Learner.checkpoint

    def crash(self):
        path = checkpoint(self)
        if self.pos.global_step == step:
            raise Crash
        return path

    monkeypatch.setattr(Learner, "checkpoint", crash)
    return lambda: monkeypatch.setattr(Learner, "checkpoint", checkpoint)


def assert_resumes_exactly(tmp_path: Path, monkeypatch, overrides: list[str], step: int = 600):
    """A ``smoke`` run with ``overrides``, crashed right after its checkpoint at ``step`` and
    resumed, writes the curves and episodes of the same run never stopped."""
    from legion.train.config import resolve_config
    from legion.train.lifelong import Learner

    Learner(resolve_config("smoke", overrides), tmp_path / "ref").train()
    undo = crash_after_checkpoint(monkeypatch, step)
    try:
        Learner(resolve_config("smoke", overrides), tmp_path / "run").train()
    except Crash:
        pass
    else:
        raise AssertionError(f"the run did not reach its checkpoint at step {step}")
    undo()
    Learner(resolve_config("smoke", overrides), tmp_path / "run", resume=True).train()
    assert_same_curves(tmp_path / "run", tmp_path / "ref")  # train.csv less its steps/s
    episodes = [read_csv(tmp_path / name / "episodes.csv") for name in ("run", "ref")]
    assert episodes[0] == episodes[1]


def signal_after_checkpoint(
    args: list[str], out: Path, checkpoint: str, sig: int, timeout: float = 180
) -> tuple[int, str]:
    """Start ``legion ARGS`` writing into ``out``, wait until its newest checkpoint is at least
    ``checkpoint`` (e.g. ``"step-000000000600"``) and training has moved on, then send it
    ``sig``; returns its exit status and stderr once it has ended."""
    # the signal's default disposition in the child, as under a terminal: a test suite run as a
    # background job inherits SIGINT ignored, which the loop (rightly) keeps ignored;
    # SIGKILL's disposition cannot be set (and needs no setting)
    catchable = sig not in (signal.SIGKILL, signal.SIGSTOP)
    proc = subprocess.Popen(
        LEGION + list(args),
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=(lambda: signal.signal(sig, signal.SIG_DFL)) if catchable else None,
    )
    deadline = time.time() + timeout
    latest = Path(out) / "checkpoints" / "LATEST"
    while time.time() < deadline:
        if latest.exists() and latest.read_text().strip() >= checkpoint:
            break
        time.sleep(0.05)
    time.sleep(0.3)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def signal_at_step(monkeypatch, learner, step: int, sig: int = signal.SIGTERM) -> None:
    """Send this process ``sig`` right after ``learner``'s env step ``step`` (as a scheduler
    preempting the job would), from inside its training loop."""
    after = learner._after_env_step

    def step_then_signal(*args):
        due = after(*args)
        if learner.pos.global_step == step:
            os.kill(os.getpid(), sig)
        return due

    monkeypatch.setattr(learner, "_after_env_step", step_then_signal)


def kill_after_checkpoint(args: list[str], out: Path, checkpoint: str, timeout: float = 180):
    """:func:`signal_after_checkpoint` with SIGKILL: a crash, no chance to clean up."""
    code, _ = signal_after_checkpoint(args, out, checkpoint, signal.SIGKILL, timeout)
    assert code == -signal.SIGKILL, code


def report_rows(report_dir: Path) -> list[str]:
    """The first cell of every table row of a report's ``report.md`` (method labels, ...)."""
    text = (report_dir / "report.md").read_text()
    return [line.split(" | ")[0].lstrip("| ") for line in text.splitlines()]
