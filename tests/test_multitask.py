"""Multi-task mode: FiLM and CARE networks exactly, and every multi-task method on real
Meta-World — a smoke task set to completion, a run folder the metrics read, equal data per
task, and a resume after SIGKILL that continues bit for bit."""

import json
import signal

import numpy as np
import pytest
import torch

from legion.agents.multitask import CARENetwork, FiLMNetwork
from legion.agents.sac import SAC, SACConfig
from legion.cli import main
from legion.errors import LegionError
from legion.replay import TorchBatch
from legion.report.build import build_report
from legion.report.runs import group_runs, load_runs
from legion.train.config import resolve_config
from legion.train.lifelong import TrainingStopped, make_learner
from legion.train.multitask import ALL_TASKS, MultitaskLearner
from runtools import (
    assert_same_curves,
    legion,
    read_csv,
    report_rows,
    signal_at_step,
    slow_but,
)

OBS, N_TASKS, EMB, ACT = 5, 3, 8, 4
AGENTS = ["mtsac", "film", "care", "legion"]
#: Two tasks of 200 rounds, 100-step episodes: checkpoints at env steps 200 and 400 (the end).
SMALL = [
    "mode=multitask",
    "steps_per_task=200",
    "episode_steps=100",
    "warmup_steps=50",
    "eval_every=200",
    "eval_layouts=1",
    "checkpoint_every=100",
    "log_every=100",
    "threads=1",
    "progress=false",
    "tensorboard=false",
    "sac.hidden=32",
    "sac.batch_size=32",
    "replay.record_every=50",
]


def _table() -> torch.Tensor:
    return torch.randn(N_TASKS, EMB, generator=torch.Generator().manual_seed(1))


def _inputs(batch: int = 6, rest: int = ACT) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(2)
    task = torch.arange(batch) % N_TASKS
    onehot = torch.nn.functional.one_hot(task, N_TASKS).float()
    x = torch.cat([torch.randn(batch, OBS, generator=gen), onehot], -1)
    return torch.cat([x, torch.randn(batch, rest, generator=gen)], -1), task


def _film(style: str = "relu", ensemble: int = 2) -> FiLMNetwork:
    torch.manual_seed(0)
    return FiLMNetwork(
        OBS + N_TASKS + ACT, 1, obs_dim=OBS, table=_table(), hidden=16, layers=2,
        ensemble=ensemble, style=style, gen_hidden=8, gen_layers=1,
    )  # fmt: skip


# ---------------------------------------------------------------------------- FiLM


@pytest.mark.parametrize("style", ["relu", "paper"])
def test_film_with_unit_gamma_and_zero_beta_equals_the_plain_network(style):
    net = _film(style)
    x, _ = _inputs()
    gamma, beta = net.coefficients(x[:, OBS : OBS + N_TASKS].expand(2, -1, -1).contiguous())
    assert torch.equal(gamma, torch.ones_like(gamma)) and torch.equal(beta, torch.zeros_like(beta))
    plain = net.trunk(torch.cat([x[:, :OBS], x[:, OBS + N_TASKS :]], -1))
    assert torch.equal(net(x), plain)


def test_film_modulates_each_hidden_feature_with_its_tasks_gamma_and_beta():
    net = _film(ensemble=1)
    with torch.no_grad():
        net.generator.net[-1].weight.normal_()
        net.generator.net[-1].bias.normal_()
    x, task = _inputs()
    gamma, beta = net.coefficients(x[None, :, OBS : OBS + N_TASKS])
    # the same coefficients for every sample of a task, different ones across tasks
    assert torch.equal(gamma[:, 0, 0], gamma[:, 0, 3]) and not torch.equal(
        gamma[0, 0, 0], gamma[0, 0, 1]
    )
    lin1, _, lin2, _, out = net.trunk.net
    h = torch.cat([x[:, :OBS], x[:, OBS + N_TASKS :]], -1)[None]
    h = torch.relu(gamma[0] * lin1(h) + beta[0])
    h = torch.relu(gamma[1] * lin2(h) + beta[1])
    torch.testing.assert_close(net(x), out(h))


def test_film_gradients_reach_trunk_and_generator_of_their_member_only():
    net = _film()
    with torch.no_grad():
        net.generator.net[-1].weight.normal_()
    x, _ = _inputs()
    net(x)[0].sum().backward()  # member 0 only
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert p.grad[0].abs().sum() > 0, name
        assert torch.equal(p.grad[1], torch.zeros_like(p.grad[1])), name


# ---------------------------------------------------------------------------- CARE


def _care(ensemble: int = 2, experts: int = 3) -> CARENetwork:
    torch.manual_seed(0)
    return CARENetwork(
        OBS + N_TASKS + ACT, 1, obs_dim=OBS, table=_table(), hidden=16, layers=2,
        ensemble=ensemble, experts=experts, encoder_hidden=8, feature_dim=6, task_dim=5,
        task_hidden=8,
    )  # fmt: skip


def test_care_attention_weights_are_a_distribution_per_task():
    net = _care()
    x, task = _inputs(9)
    w = net.attention_weights(x)
    assert w.shape == (2, 9, 3)
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 9))
    assert torch.equal(w[:, 0], w[:, 3]) and not torch.equal(w[:, 0], w[:, 1])


def test_care_output_is_the_attention_weighted_mixture_of_its_encoders():
    net = _care()
    x, _ = _inputs(7)
    w = net.attention_weights(x)  # (E, B, k)
    c = net.pick(x[:, OBS : OBS + N_TASKS].expand(2, -1, -1).contiguous(), net.task_tables()[0])
    weights = {n: p for n, p in net.encoders.named_parameters()}
    expected = []
    for e in range(2):  # a Python loop over members and encoders as the reference
        mixed = 0
        for j in range(3):
            h = x[:, :OBS]
            for idx in range(0, len(net.encoders.net) - 1, 2):
                wgt = weights[f"net.{idx}.weight"][e * 3 + j]
                h = torch.relu(h @ wgt + weights[f"net.{idx}.bias"][e * 3 + j, 0])
            last = len(net.encoders.net) - 1
            enc = (
                h @ weights[f"net.{last}.weight"][e * 3 + j]
                + weights[f"net.{last}.bias"][e * 3 + j, 0]
            )
            mixed = mixed + w[e, :, j : j + 1] * enc
        expected.append(torch.cat([mixed, c[e], x[:, OBS + N_TASKS :]], -1))
    torch.testing.assert_close(net(x), net.trunk(torch.stack(expected)))


def test_care_gradients_reach_every_part_and_the_attention_reads_a_detached_encoding():
    net = _care()
    x, _ = _inputs()
    net(x).sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    net.zero_grad()
    net.attention_weights(x)[..., 0].sum().backward()
    assert all(p.grad is None for p in net.task_encoder.parameters())
    assert any(p.grad is not None for p in net.attention.parameters())


@pytest.mark.parametrize("kind", ["film", "care"])
def test_each_sac_loss_reaches_only_its_own_conditioned_network(kind):
    torch.manual_seed(0)
    sac = SAC(OBS, ACT, N_TASKS, N_TASKS, SACConfig(hidden=16, layers=2))
    make = _film if kind == "film" else _care
    actor = (FiLMNetwork if kind == "film" else CARENetwork)(
        OBS + N_TASKS, 2 * ACT, obs_dim=OBS, table=_table(), hidden=16, layers=2, ensemble=1
    )
    sac.replace_networks(actor, make())
    x, task = _inputs(8, rest=0)
    obs, ctx = x[:, :OBS], x[:, OBS:]
    b = TorchBatch(obs, torch.rand(8, ACT) * 2 - 1, torch.randn(8), obs + 0.1,
                   torch.zeros(8, dtype=torch.bool), task)  # fmt: skip
    losses = sac.losses(b, ctx, ctx)
    losses["critic_loss"].backward(retain_graph=True)
    assert all(p.grad is None for p in sac.actor.parameters())
    assert all(p.grad is not None for p in sac.critic.parameters())
    sac.critic.zero_grad(set_to_none=True)
    losses["actor_loss"].backward()
    assert all(p.grad is None for p in sac.critic.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in sac.actor.parameters())
    assert all(p.grad is None for p in sac.critic_target.parameters())


# ---------------------------------------------------------------------------- runs


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``runs(agent)``: the agent's multi-task smoke run, trained in this process once."""
    root = tmp_path_factory.mktemp("multitask")
    done = {}

    def get(agent):
        if agent not in done:
            learner = make_learner(
                resolve_config("smoke", SMALL + [f"agent={agent}"]), root / agent
            )
            done[agent] = (root / agent, learner.train(), learner)
        return done[agent]

    return get


@pytest.mark.parametrize("agent", AGENTS)
def test_every_multitask_method_trains_all_tasks_at_once_and_writes_a_run_folder(
    runs, agent, capsys
):
    out, summary, learner = runs(agent)
    assert isinstance(learner, MultitaskLearner)
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["mode"] == "multitask" and config["method"]["name"] == agent
    assert summary["global_step"] == 400 and summary["updates"] == 300
    # equal data per task: one transition per task every round
    assert learner.buffer.task_counts() == {0: 200, 1: 200}
    episodes = read_csv(out / "episodes.csv")
    assert [r[1] for r in episodes[1:]] == ["reach", "drawer-close"] * 2
    assert [int(r[0]) for r in episodes[1:]] == [200, 200, 400, 400]
    matrix = read_csv(out / "success_matrix.csv")
    assert matrix[0] == ["task", ALL_TASKS] and [r[0] for r in matrix[1:]] == [
        "reach",
        "drawer-close",
    ]
    curves = read_csv(out / "curves.csv")
    assert curves[0][-2:] == ["reach", "drawer-close"]
    assert [int(r[0]) for r in curves[1:]] == [200, 400]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["mode"] == "multitask" and "mean_forgetting" not in metrics["loops"][0]
    assert 0.0 <= metrics["final_average_success"] <= 1.0
    assert "multi-task" in (out / "report.md").read_text()
    assert main(["metrics", str(out / "success_matrix.csv"), "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out)["tasks"] == ["reach", "drawer-close"]


def test_multitask_batches_draw_both_tasks_about_equally(runs):
    out, _, _ = runs("mtsac")
    rows = read_csv(out / "data_ratio.csv")
    shares = np.array([[float(v) for v in r[2:]] for r in rows[1:]])
    assert shares.shape[1] == 2 and abs(shares.mean(0)[0] - 0.5) < 0.05


@pytest.mark.parametrize("agent", slow_but(AGENTS, "legion"))
def test_multitask_resume_after_sigkill_continues_bit_for_bit(tmp_path, runs, agent):
    reference, _, _ = runs(agent)
    out = tmp_path / agent
    args = ["train", "--preset", "smoke", "--agent", agent, "--out", str(out), *SMALL]
    # killed while writing the 2nd checkpoint (step 400): resumes from step 200, mid-run
    proc = legion(*args, env={"LEGION_CRASH_IN_CHECKPOINT": "2"}, check=False)
    assert proc.returncode == -9, proc.stderr
    assert (out / "checkpoints" / "LATEST").read_text().strip() == "step-000000000200"
    assert main(["train", "--resume", str(out)]) == 0
    assert_same_curves(out, reference)
    assert read_csv(out / "episodes.csv") == read_csv(reference / "episodes.csv")
    name = "step-000000000400"
    ref = torch.load(reference / "checkpoints" / name / "model.pt", weights_only=True)
    got = torch.load(out / "checkpoints" / name / "model.pt", weights_only=True)
    for key in ("actor", "critic"):
        for param, t in ref["sac"][key].items():
            assert torch.equal(got["sac"][key][param], t), (key, param)


def test_multitask_stops_on_sigterm_at_the_end_of_the_episode_and_resumes_exactly(
    tmp_path, runs, monkeypatch
):
    reference, _, _ = runs("mtsac")
    # no regular checkpoint mid-run: the stop's checkpoint at step 200 is the only one
    cfg = resolve_config("smoke", SMALL + ["agent=mtsac", "checkpoint_every=1000"])
    learner = make_learner(cfg, tmp_path / "run")
    signal_at_step(monkeypatch, learner, 150)  # mid-episode
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingStopped, match="stopped by SIGTERM at env step 200") as stop:
        learner.train()
    assert stop.value.checkpoint.name == "step-000000000200"
    assert signal.getsignal(signal.SIGTERM) is before, "the handler is removed"
    make_learner(cfg, tmp_path / "run", resume=True).train()
    assert_same_curves(tmp_path / "run", reference)
    assert read_csv(tmp_path / "run" / "episodes.csv") == read_csv(reference / "episodes.csv")


def test_agents_refuse_the_mode_they_do_not_run_in(tmp_path):
    with pytest.raises(LegionError, match=r"'ewc' does not run in multitask mode.*care, film"):
        make_learner(resolve_config("smoke", SMALL + ["agent=ewc"]), tmp_path / "a")
    lifelong = [s for s in SMALL if s != "mode=multitask"] + ["agent=film"]
    with pytest.raises(LegionError, match=r"'film' does not run in lifelong mode.*finetune"):
        make_learner(resolve_config("smoke", lifelong), tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_multitask_mode_refuses_repeated_streams_from_the_config_or_a_stream_file(tmp_path):
    with pytest.raises(LegionError, match="trains each task once: loops must be 0 or 1, got 2"):
        make_learner(resolve_config("smoke", SMALL + ["loops=2"]), tmp_path / "a")
    stream = tmp_path / "looped.toml"
    stream.write_text('tasks = ["reach", "drawer-close"]\nloops = 3\n')
    with pytest.raises(LegionError, match="got 3"):
        make_learner(resolve_config("smoke", SMALL + [f"stream={stream}"]), tmp_path / "b")


def test_method_options_shape_the_conditioned_networks(tmp_path):
    cfg = resolve_config("smoke", SMALL + ["agent=care", "method.care.experts=2"])
    learner = make_learner(cfg, tmp_path / "r")
    assert learner.method.options.experts == 2
    assert learner.sac.actor.experts == 2 and learner.sac.critic.encoders.ensemble == 4
    cfg = resolve_config("smoke", SMALL + ["agent=film", "method.film.task_hidden=7"])
    learner = make_learner(cfg, tmp_path / "f")
    assert learner.sac.actor.generator.net[0].weight.shape[-1] == 7
    recorded = json.loads((tmp_path / "f" / "config.json").read_text())
    assert recorded["config"]["method"]["film"]["task_hidden"] == 7
    assert recorded["method"]["task_hidden"] == 7


def test_cli_help_lists_multitask_agents(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    helped = capsys.readouterr().out
    assert "--mode" in helped and "multi-task (all tasks at once" in helped
    tail = helped.split("multi-task (all tasks at once")[1]
    for agent in AGENTS:
        assert f"  {agent} " in tail


def test_the_report_compares_every_multitask_run_folder(runs, tmp_path):
    folders = [runs(agent)[0] for agent in AGENTS]
    records = load_runs(folders)
    assert all(r.mode == "multitask" for r in records)
    labels = [g.label for g in group_runs(records)]
    assert len(labels) == len(AGENTS) and all(a in label for a, label in zip(AGENTS, labels))
    build_report(folders, tmp_path / "report")
    compared = report_rows(tmp_path / "report")
    for label in labels:
        assert label in compared, label
    # LEGION's 400 steps end before its first refit: a knowledge record without one
    assert "No refit of the knowledge space" in (tmp_path / "report" / "report.md").read_text()
