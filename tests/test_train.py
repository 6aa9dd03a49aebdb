"""The lifelong loop on real Meta-World: run folders, success matrix, resume, bad input."""

import json
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from legion.agents.method import METHODS, Method
from legion.errors import LegionError
from legion.train.checkpoint import latest_checkpoint, load_checkpoint
from legion.train.config import resolve_config
from legion.train.lifelong import Learner, NonFiniteError, TrainingStopped, make_learner
from runtools import (
    TINY,
    Crash,
    crash_after_checkpoint,
    kill_after_checkpoint,
    legion,
    read_csv,
    signal_after_checkpoint,
    signal_at_step,
    slow_but,
)
from runtools import training_rows as train_rows


def tiny(*extra):
    return resolve_config("smoke", TINY + list(extra))


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "smoke"
    cfg = resolve_config("smoke", ["agent=finetune", "progress=false", "threads=1"])
    summary = Learner(cfg, out).train()
    return out, summary


def test_smoke_run_writes_a_self_describing_folder(smoke_run):
    out, _ = smoke_run
    for name in [
        "config.json",
        "log.txt",
        "train.csv",
        "episodes.csv",
        "eval.csv",
        "curves.csv",
        "success_matrix.csv",
        "data_ratio.csv",
        "metrics.json",
        "summary.json",
        "report.md",
    ]:
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["agent"] == "finetune"
    assert config["stream"]["tasks"] == ["reach", "drawer-close"]
    assert config["versions"]["metaworld"] == "3.1.1"
    assert (out / "checkpoints" / "LATEST").is_file()
    assert list((out / "tb").iterdir()), "TensorBoard event files"


def test_success_matrix_has_documented_shape_and_range(smoke_run):
    out, summary = smoke_run
    rows = read_csv(out / "success_matrix.csv")
    assert rows[0] == ["task", "reach", "drawer-close"]
    assert [r[0] for r in rows[1:]] == ["reach", "drawer-close"]
    values = np.array([[float(v) for v in r[1:]] for r in rows[1:]])
    assert values.shape == (2, 2)
    assert ((values >= 0) & (values <= 1)).all()
    # the matrix is the end-of-task evaluations
    ends = [e for e in summary["evals"] if e["end_of_task"]]
    assert [e["step"] for e in ends] == [1500, 3000]
    assert values[0, 1] == pytest.approx(ends[1]["success"]["reach"], abs=1e-4)


def test_curves_cover_every_task_at_every_evaluation(smoke_run):
    out, _ = smoke_run
    rows = read_csv(out / "eval.csv")[1:]
    steps = sorted({int(r[0]) for r in rows})
    assert steps == [750, 1500, 2250, 3000]
    assert len(rows) == 2 * len(steps)
    ratio = read_csv(out / "data_ratio.csv")
    shares = np.array([[float(v) for v in r[2:]] for r in ratio[1:]])
    np.testing.assert_allclose(shares.sum(1), 1.0)


def test_metrics_json_matches_the_metrics_module(smoke_run):
    from legion.metrics import SuccessMatrix, lifelong_metrics

    out, _ = smoke_run
    m = json.loads((out / "metrics.json").read_text())["loops"][0]
    ref = lifelong_metrics(SuccessMatrix.from_csv(out / "success_matrix.csv"))
    assert m["mean_forgetting"] == pytest.approx(ref.mean_forgetting, abs=1e-4)


class Recorder(Method):
    name = "test-recorder"
    reset_optimizer = True

    def setup(self, learner):
        super().setup(learner)
        self.events = []

    def on_task_start(self, visit):
        self.events.append(("start", visit.task, id(self.learner.sac.optimizer)))

    def after_update(self, batch):
        self.events.append(("update", None, id(self.learner.sac.optimizer)))


class NoReset(Recorder):
    name = "test-noreset"
    reset_optimizer = False


@pytest.mark.parametrize("method", slow_but([Recorder, NoReset], Recorder))
def test_optimizer_is_recreated_exactly_at_task_switches(tmp_path, method, monkeypatch):
    monkeypatch.setitem(METHODS, method.name, method)
    learner = Learner(tiny(f"agent={method.name}", "checkpoint_every=0"), tmp_path / "r")
    learner.train()
    events = learner.method.events
    ids = [e[2] for e in events]
    changes = [i for i in range(1, len(ids)) if ids[i] != ids[i - 1]]
    starts = [i for i, e in enumerate(events) if e[0] == "start"]
    if method.reset_optimizer:
        assert changes == starts[1:]  # a new optimiser at the second task's start, only
    else:
        assert changes == []


class NaNAt(Method):
    name = "test-nan"

    def auxiliary_loss(self, batch):
        if self.learner.pos.global_step >= 760:
            return torch.tensor(float("nan"))
        return None


def test_nan_loss_stops_the_run_naming_step_task_and_tensor(tmp_path, monkeypatch):
    monkeypatch.setitem(METHODS, NaNAt.name, NaNAt)
    learner = Learner(tiny("agent=test-nan"), tmp_path / "r")
    with pytest.raises(NonFiniteError) as err:
        learner.train()
    msg = str(err.value)
    # the method's loss turns NaN at step 760 (the first update of task 2 is at step 751)
    assert "non-finite aux_loss at env step 760" in msg
    assert "task 'drawer-close'" in msg
    assert "step-000000000600" in msg  # the last good checkpoint, named and intact
    latest = (tmp_path / "r" / "checkpoints" / "LATEST").read_text().strip()
    assert latest == "step-000000000600"


@pytest.mark.slow  # about 20 s
def test_training_time_excludes_evaluation_and_survives_a_mid_task_resume(tmp_path, monkeypatch):
    out = tmp_path / "r"
    learner = Learner(tiny(), out)
    undo = crash_after_checkpoint(monkeypatch, 300)  # mid-way through the first task
    t0 = time.perf_counter()
    with pytest.raises(Crash):
        learner.train()
    before = time.perf_counter() - t0
    _, state, _ = load_checkpoint(latest_checkpoint(out))
    # the time of the visit under way is in the checkpoint; evaluations are counted apart
    assert state["train_seconds"] > 0
    assert state["eval_seconds"] > 0
    assert state["train_seconds"] + state["eval_seconds"] <= before
    undo()
    resumed = Learner(tiny(), out, resume=True)
    t0 = time.perf_counter()
    summary = resumed.train()
    after = time.perf_counter() - t0
    assert summary["train_seconds"] > state["train_seconds"]
    total = summary["train_seconds"] + summary["eval_seconds"]
    assert total <= state["train_seconds"] + state["eval_seconds"] + after
    assert 0 < state["cpu_seconds"] < summary["cpu_seconds"]  # carried over the resume


def test_the_run_clock_counts_cpu_time_not_waiting():
    from legion.train.clock import RunClock

    clock = RunClock()
    outer = time.perf_counter()
    clock.start()
    inner = time.perf_counter()
    t0 = time.process_time()
    while time.process_time() - t0 < 0.2:  # busy: CPU time
        pass
    time.sleep(0.3)  # waiting: wall time only
    inner = time.perf_counter() - inner
    clock.stop()
    outer = time.perf_counter() - outer
    # wall time, the sleep included (the process's other threads can make CPU time outrun the
    # wall clock during the busy stretch, so the bounds are the wall time measured around it)
    assert 0.3 <= inner <= clock.train_seconds <= outer
    # CPU time, the sleep excluded
    assert 0.2 <= clock.cpu_seconds < clock.train_seconds - 0.2
    clock.start()
    assert clock.process_seconds() >= clock.cpu_seconds  # the stretch under way counts
    clock.stop()
    resumed = RunClock()
    resumed.cpu_seconds = None  # a checkpoint from before the count
    resumed.start()
    resumed.stop()
    assert resumed.cpu_seconds is None


def test_unknown_preset_and_key():
    with pytest.raises(LegionError, match=r"unknown preset 'quik'; valid presets: paper, quick"):
        resolve_config("quik")
    with pytest.raises(
        LegionError, match=r"unknown config key 'sac.batchsize' \(closest: sac.batch_size"
    ):
        resolve_config("smoke", ["sac.batchsize=3"])
    with pytest.raises(LegionError, match=r"override seed='x': expected int"):
        resolve_config("smoke", ["seed=x"])
    with pytest.raises(LegionError, match=r"unknown agent 'ewk'"):
        Learner(tiny("agent=ewk"), "/tmp/never-created")


def test_new_run_refuses_to_overwrite(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "config.json").write_text("{}")
    with pytest.raises(LegionError, match="already holds a run"):
        Learner(tiny(), tmp_path / "r")


# ---------------------------------------------------------------------------- CLI and resume

cli = legion


def eval_rows(run):
    return read_csv(run / "eval.csv")


def train_args(out):
    return ["train", "--preset", "smoke", "--out", str(out), *TINY]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    cli(*train_args(out))
    return out


def test_resume_after_sigkill_mid_task_gives_identical_curves(tmp_path, reference_run):
    out = tmp_path / "run"
    kill_after_checkpoint(train_args(out), out, "step-000000000600")
    cli("train", "--resume", str(out))
    assert eval_rows(out) == eval_rows(reference_run)
    assert train_rows(out) == train_rows(reference_run)
    assert read_csv(out / "episodes.csv") == read_csv(reference_run / "episodes.csv")


@pytest.mark.slow  # the same stop path as SIGTERM, which stays
def test_ctrl_c_stops_training_after_a_checkpoint_and_says_how_to_resume(tmp_path, reference_run):
    out = tmp_path / "run"
    code, err = signal_after_checkpoint(train_args(out), out, "step-000000000300", signal.SIGINT)
    assert code == -signal.SIGINT, err  # it ends by the signal, so a calling shell stops too
    stopped = latest_checkpoint(out).name
    step = int(stopped.removeprefix("step-"))
    assert 300 <= step < 1200 and step % 150 == 0, "stopped mid-stream, at an episode's end"
    assert f"stopped by SIGINT at env step {step:,}, checkpoint {stopped} written" in err
    assert f"continue with: legion train --resume {out}" in err
    log = (out / "log.txt").read_text()
    assert "SIGINT: stopping after a checkpoint" in log and not (out / "summary.json").exists()
    cli("train", "--resume", str(out))
    assert eval_rows(out) == eval_rows(reference_run)
    assert train_rows(out) == train_rows(reference_run)


@pytest.mark.parametrize(
    "extra, at, stop",
    [
        # mid-episode: the episode ends at 450, no regular checkpoint there
        pytest.param([], 320, 450, id="mid-episode"),
        # in a visit's last episode: stops at the visit's end
        pytest.param([], 460, 600, id="last-episode", marks=pytest.mark.slow),
        # training statistics and update debt under way at the stop
        pytest.param(
            ["log_every=200", "updates_per_step=0.5"],
            320,
            450,
            id="stats-and-debt",
            marks=pytest.mark.slow,
        ),
    ],
)
def test_sigterm_stops_at_the_end_of_the_episode_and_resume_is_exact(
    tmp_path, reference_run, monkeypatch, extra, at, stop
):
    cfg = tiny(*extra)
    reference = reference_run
    if extra:
        reference = tmp_path / "reference"
        make_learner(cfg, reference).train()
    out = tmp_path / "run"
    learner = make_learner(cfg, out)
    signal_at_step(monkeypatch, learner, at)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingStopped, match=f"stopped by SIGTERM at env step {stop}") as info:
        learner.train()
    assert info.value.checkpoint.name == f"step-{stop:012d}" == latest_checkpoint(out).name
    assert signal.getsignal(signal.SIGTERM) is before, "the handler is removed"
    make_learner(cfg, out, resume=True).train()
    assert eval_rows(out) == eval_rows(reference)
    assert train_rows(out) == train_rows(reference)
    assert read_csv(out / "episodes.csv") == read_csv(reference / "episodes.csv")


@pytest.mark.slow  # the mid-task SIGKILL test stays in the default suite
def test_resume_after_sigkill_mid_checkpoint_write(tmp_path, reference_run):
    out = tmp_path / "run"
    # die while writing the 3rd checkpoint (step 900, mid-task 2)
    proc = cli(*train_args(out), env={"LEGION_CRASH_IN_CHECKPOINT": "3"}, check=False)
    assert proc.returncode == -signal.SIGKILL
    assert (out / "checkpoints" / "LATEST").read_text().strip() == "step-000000000600"
    assert list((out / "checkpoints").glob(".tmp-*")), "the half-written checkpoint is there"
    cli("train", "--resume", str(out))
    assert eval_rows(out) == eval_rows(reference_run)
    assert train_rows(out) == train_rows(reference_run)


def test_resume_errors(tmp_path, reference_run):
    p = cli("train", "--resume", str(tmp_path), check=False)
    assert p.returncode == 2 and "is not a run folder" in p.stderr
    before = (reference_run / "config.json").read_text()
    p = cli("train", "--resume", str(reference_run), "seed=5", check=False)
    assert p.returncode == 2 and "cannot resume" in p.stderr and "seed is 0, asked 5" in p.stderr
    assert (reference_run / "config.json").read_text() == before
    # a run folder of another format is refused before anything is touched
    other = tmp_path / "other-format"
    shutil.copytree(reference_run, other)
    data = json.loads((other / "config.json").read_text())
    data["format"] = "legion.run/0"
    (other / "config.json").write_text(json.dumps(data))
    files = {f: f.stat().st_mtime_ns for f in other.rglob("*") if f.is_file()}
    p = cli("train", "--resume", str(other), check=False)
    assert p.returncode == 2 and "incompatible run folder" in p.stderr, p.stderr
    assert "'legion.run/0'" in p.stderr and "'legion.run/1'" in p.stderr
    assert {f: f.stat().st_mtime_ns for f in other.rglob("*") if f.is_file()} == files


def test_corrupt_checkpoint_is_refused_and_left_alone(tmp_path, reference_run):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(reference_run, out)
    ckpt = out / "checkpoints" / (out / "checkpoints" / "LATEST").read_text().strip()
    data = (ckpt / "model.pt").read_bytes()
    (ckpt / "model.pt").write_bytes(data[:-10] + b"0123456789")
    p = cli("train", "--resume", str(out), check=False)
    assert p.returncode == 2
    assert "is corrupt: model.pt does not match its recorded SHA-256" in p.stderr
    assert (ckpt / "model.pt").read_bytes()[:-10] == data[:-10]


def test_cli_unknown_key_lists_valid_keys():
    p = cli("train", "--preset", "smoke", "stepz_per_task=5", check=False)
    assert p.returncode == 2 and "unknown config key 'stepz_per_task'" in p.stderr
    assert "valid keys:" in p.stderr and "Traceback" not in p.stderr


def test_list_agents():
    p = cli("train", "--list-agents")
    assert "finetune" in p.stdout


def test_checkpoint_loads_without_executing_code(reference_run):
    """The model file is tensors only: the safe loader accepts it."""
    ckpt = (
        reference_run
        / "checkpoints"
        / (reference_run / "checkpoints" / "LATEST").read_text().strip()
    )
    state = torch.load(ckpt / "model.pt", weights_only=True)
    assert "sac" in state and "actor" in state["sac"]
    assert Path(ckpt / "state.json").read_text().startswith("{")


def test_the_train_help_names_every_preset():
    import argparse

    from legion.train.cli import register
    from legion.train.config import PRESETS

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    train = parser._subparsers._group_actions[0].choices["train"]
    (preset,) = [a for a in train._actions if "--preset" in a.option_strings]
    assert all(name in preset.help for name in PRESETS)
