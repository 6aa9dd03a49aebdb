"""Every lifelong baseline on real Meta-World: a smoke stream to completion, a run folder like any
other run's, a resume after SIGKILL that continues bit for bit, and the replay each one uses."""

import json

import numpy as np
import pytest
import torch

from legion.agents import METHODS
from legion.agents.baselines import PackNet
from legion.replay import Reservoir as ReservoirBuffer
from legion.report.build import build_report
from legion.report.runs import group_runs, load_runs
from legion.train.config import resolve_config
from legion.train.lifelong import Learner
from legion.train.rundir import CSV_FILES
from runtools import assert_same_curves, legion, read_csv, report_rows, slow_but

AGENTS = ["finetune", "l2", "ewc", "packnet", "agem", "reservoir", "perfect-memory"]

#: Two tasks of 300 steps, 150-step episodes: checkpoints at 150, 300 (task end), 450, 600.
SMALL = [
    "steps_per_task=300",
    "warmup_steps=100",
    "eval_every=300",
    "eval_layouts=1",
    "checkpoint_every=150",
    "log_every=150",
    "threads=1",
    "progress=false",
    "tensorboard=false",
    "sac.hidden=32",
    "sac.batch_size=32",
    "replay.record_every=50",
]
RUN_FILES = [
    "config.json",
    "log.txt",
    *CSV_FILES,
    "curves.csv",
    "success_matrix.csv",
    "data_ratio.csv",
    "metrics.json",
    "summary.json",
    "report.md",
]
cli = legion


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``runs(agent)``: the agent's smoke run, trained in this process once."""
    root = tmp_path_factory.mktemp("baselines")
    done = {}

    def get(agent):
        if agent not in done:
            learner = Learner(resolve_config("smoke", SMALL + [f"agent={agent}"]), root / agent)
            done[agent] = (root / agent, learner.train(), learner)
        return done[agent]

    return get


@pytest.mark.parametrize("agent", AGENTS)
def test_every_baseline_runs_a_smoke_stream_and_writes_a_run_folder(runs, agent):
    out, summary, learner = runs(agent)
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["agent"] == agent
    assert config["method"]["name"] == agent
    assert summary["global_step"] == 600
    matrix = np.array(summary["matrices"][0])
    assert matrix.shape == (2, 2) and ((matrix >= 0) & (matrix <= 1)).all()
    metrics = json.loads((out / "metrics.json").read_text())
    assert "mean_forgetting" in metrics["loops"][0]
    assert (out / "checkpoints" / "LATEST").read_text().strip() == "step-000000000600"
    state = torch.load(out / "checkpoints" / "step-000000000600" / "model.pt", weights_only=True)
    assert "method" in state


@pytest.mark.parametrize("agent", slow_but(AGENTS, "packnet"))
def test_resume_after_sigkill_mid_task_continues_bit_for_bit(tmp_path, runs, agent):
    reference, _, _ = runs(agent)
    out = tmp_path / agent
    args = ["train", "--preset", "smoke", "--agent", agent, "--out", str(out), *SMALL]
    # killed while writing the 4th checkpoint (step 600): resumes from step 450, mid-task 2
    proc = cli(*args, env={"LEGION_CRASH_IN_CHECKPOINT": "4"}, check=False)
    assert proc.returncode == -9, proc.stderr
    assert (out / "checkpoints" / "LATEST").read_text().strip() == "step-000000000450"
    cli("train", "--resume", str(out))
    assert_same_curves(out, reference)
    assert read_csv(out / "episodes.csv") == read_csv(reference / "episodes.csv")
    ref_state = torch.load(
        reference / "checkpoints" / "step-000000000600" / "model.pt", weights_only=True
    )
    state = torch.load(out / "checkpoints" / "step-000000000600" / "model.pt", weights_only=True)
    for key in ("actor", "critic"):
        for name, t in ref_state["sac"][key].items():
            assert torch.equal(state["sac"][key][name], t), (key, name)


def test_reservoir_agent_trains_with_the_capped_reservoir(runs):
    out, _, learner = runs("reservoir")
    buffer = learner.buffer
    assert isinstance(buffer, ReservoirBuffer)
    assert (buffer.capacity, buffer.max_task_fraction) == (300, 0.5)
    # 600 transitions offered, 300 kept: about half of each task (hypergeometric, sd ≈ 6)
    counts = buffer.task_counts()
    assert len(buffer) == 300 and abs(counts[0] - 150) < 30 and abs(counts[1] - 150) < 30
    recorded = json.loads((out / "config.json").read_text())["method"]["replay"]
    assert recorded["policy"] == "reservoir" and recorded["capacity"] == 300
    # no task above half of a batch once two tasks are stored (records of 50 batches)
    rows = read_csv(out / "data_ratio.csv")
    assert rows[0] == ["step", "update", "task_0", "task_1"]
    shares = np.array([[float(v) for v in r[2:]] for r in rows[1:] if int(r[0]) > 360])
    assert len(shares) and shares.max() <= 0.5 + 1e-9


def test_perfect_memory_agent_keeps_every_transition(runs):
    _, _, learner = runs("perfect-memory")
    assert isinstance(learner.buffer, ReservoirBuffer)
    assert learner.buffer.capacity == 600 and len(learner.buffer) == 600
    assert learner.buffer.task_counts() == {0: 300, 1: 300}


class RecordingPackNet(PackNet):
    """PackNet that keeps its weights and its actions for task 0 when task 1 starts."""

    name = "test-packnet"

    def on_task_start(self, visit):
        super().on_task_start(visit)
        if self.slot == 1:
            self.before = {n: p.detach().clone() for n, p in self.parameters().items()}
            self.owner_before = {n: o.clone() for n, o in self.owner.items()}
            gen = torch.Generator().manual_seed(0)
            self.probe = torch.randn(32, self.learner.sac.obs_dim, generator=gen)
            self.acts_before = self.act(self.probe, torch.zeros(32, dtype=torch.long), True)


def test_packnet_run_leaves_the_first_tasks_weights_bit_identical(tmp_path, monkeypatch):
    monkeypatch.setitem(METHODS, RecordingPackNet.name, RecordingPackNet)
    learner = Learner(resolve_config("smoke", SMALL + ["agent=test-packnet"]), tmp_path / "r")
    learner.train()
    pack = learner.method
    assert pack.owner, "PackNet manages the actor's weights"
    for n, p in pack.parameters().items():
        if n in pack.owner:
            first = pack.owner_before[n] == 0
            assert torch.equal(pack.owner[n][first], pack.owner_before[n][first])
            assert torch.equal(p[first], pack.before[n][first]), n
            assert 0.4 < first.float().mean() < 0.6  # half the weights for each of two tasks
            assert not torch.equal(p[~first], pack.before[n][~first])  # task 2 trained its own
        else:
            assert torch.equal(p, pack.before[n]), n
    acts = pack.act(pack.probe, torch.zeros(32, dtype=torch.long), True)
    assert torch.equal(acts, pack.acts_before)


def test_cli_lists_every_baseline(capsys):
    from legion.cli import main

    assert main(["train", "--list-agents"]) == 0
    listed = capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    helped = capsys.readouterr().out
    for agent in AGENTS:
        assert f"  {agent} " in listed and f"  {agent} " in helped


def test_the_report_compares_every_baselines_run_folder(runs, tmp_path):
    folders = [runs(agent)[0] for agent in AGENTS]
    groups = group_runs(load_runs(folders))
    assert [g.label for g in groups] == AGENTS
    build_report(folders, tmp_path / "report")
    compared = report_rows(tmp_path / "report")
    for agent in AGENTS:
        assert agent in compared, agent
