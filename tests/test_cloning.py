"""Behaviour cloning of earlier skills (``legion.agents.cloning``, LEGION's ``clone_*`` keys):
the KL against a hand computation and an independent implementation, zero at the snapshot,
which parameters each term reaches, which stored states it may use, the memory's round trip,
and a LEGION smoke stream with cloning that checkpoints and resumes bit for bit."""

import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

from legion.agents.cloning import CloneMemory, cloning_losses, gaussian_kl, snapshot_outputs
from legion.agents.legion import LegionConfig
from legion.agents.sac import SAC, SACConfig
from legion.errors import LegionError
from legion.train.config import resolve_config
from legion.train.lifelong import make_learner
from runtools import SMOKE_LEGION, assert_resumes_bit_for_bit, read_csv
from sactools import grads_of


def small_sac(seed=0, context_dim=3) -> SAC:
    torch.manual_seed(seed)
    return SAC(12, 4, context_dim=context_dim, n_tasks=2, config=SACConfig(hidden=16))


def ctx_of(obs: torch.Tensor) -> torch.Tensor:
    """A context that is a function of the state, so that sampled rows carry theirs."""
    return 0.5 * obs[:, :3]


def stored(sac: SAC, n=64, seed=1):
    """A memory holding ``n`` random states of task 0 with the networks' outputs now, and a
    minibatch of them."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 12, generator=g)
    action = torch.rand(n, 4, generator=g) * 2 - 1
    memory = CloneMemory(2, n, 12, 4)
    memory.store(0, obs, action, *snapshot_outputs(sac, obs, ctx_of(obs), action))
    return memory, memory.sample(n, exclude=1)


def test_gaussian_kl_matches_the_closed_form_by_hand_and_torch_distributions():
    # KL(N(0, 1) || N(1, e^0.5)) = 0.5 + (1 + 1) / (2 e) - 0.5 = 1 / e
    one = torch.tensor([[0.0]])
    value = gaussian_kl(one * 0, one * 0, one + 1, one + 0.5)
    assert value.item() == pytest.approx(1 / math.e, rel=1e-6)
    g = torch.Generator().manual_seed(0)
    mp, lp, mq, lq = (torch.randn(5, 4, generator=g) for _ in range(4))
    ref = kl_divergence(Normal(mp, lp.exp()), Normal(mq, lq.exp())).sum(-1)
    torch.testing.assert_close(gaussian_kl(mp, lp, mq, lq), ref, rtol=1e-5, atol=1e-6)


def test_the_cloning_term_is_zero_at_the_snapshot_and_hand_computed_after_a_change():
    sac = small_sac()
    _, rows = stored(sac)
    ctx = ctx_of(rows.obs)
    actor, critic = cloning_losses(sac, rows, ctx, critic=True)
    assert actor.item() == pytest.approx(0.0, abs=1e-6)
    assert critic.item() == pytest.approx(0.0, abs=1e-8)
    with torch.no_grad():  # move the networks: the term now has its closed-form value
        for p in list(sac.actor.parameters()) + list(sac.critic.parameters()):
            p.add_(0.05 * torch.randn_like(p))
    actor, critic = cloning_losses(sac, rows, ctx, critic=True)
    mu, log_std = sac.distribution(rows.obs, ctx)
    by_hand = kl_divergence(Normal(rows.mu, rows.log_std.exp()), Normal(mu, log_std.exp()))
    assert actor.item() == pytest.approx(by_hand.sum(-1).mean().item(), rel=1e-5)
    q = torch.cat([sac.inputs(rows.obs, ctx), rows.action], -1)
    q = sac.critic(q).squeeze(-1).T
    assert critic.item() == pytest.approx(((q - rows.q) ** 2).sum(-1).mean().item(), rel=1e-5)
    assert actor.item() > 0 and critic.item() > 0


def test_the_actor_term_touches_only_the_actor_and_the_critic_term_only_the_critics():
    sac = small_sac()
    _, rows = stored(sac)
    ctx = ctx_of(rows.obs)
    with torch.no_grad():
        for p in list(sac.actor.parameters()) + list(sac.critic.parameters()):
            p.add_(0.05 * torch.randn_like(p))
    actor, critic = cloning_losses(sac, rows, ctx, critic=True)
    assert grads_of(sac, actor) == {"actor": True, "critic": False, "alpha": False}
    assert grads_of(sac, critic) == {"actor": False, "critic": True, "alpha": False}


def test_weights_drop_rows_from_the_mean():
    sac = small_sac()
    _, rows = stored(sac)
    ctx = ctx_of(rows.obs)
    with torch.no_grad():
        for p in sac.actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    mu, log_std = sac.distribution(rows.obs, ctx)
    per_row = gaussian_kl(rows.mu, rows.log_std, mu, log_std)
    keep = torch.arange(len(per_row)) % 3 == 0
    actor, _ = cloning_losses(sac, rows, ctx, weight=keep)
    assert actor.item() == pytest.approx(per_row[keep].mean().item(), rel=1e-5)
    none, _ = cloning_losses(sac, rows, ctx, weight=torch.zeros_like(keep))
    assert none.item() == 0.0


def test_the_memory_samples_only_earlier_tasks_and_replaces_a_task_on_its_next_end():
    memory = CloneMemory(3, 10, 2, 1, seed=0)
    assert memory.sample(8, exclude=0) is None
    for t, n in ((0, 4), (1, 10)):
        obs = torch.full((n, 2), float(t))
        zeros = (torch.zeros(n, k) for k in (1, 1, 1, 2))
        memory.store(t, obs, *zeros)
    rows = memory.sample(500, exclude=1)
    assert set(rows.task.tolist()) == {0} and (rows.obs == 0).all()
    rows = memory.sample(2000, exclude=2)
    share = (rows.task == 0).float().mean().item()
    assert share == pytest.approx(4 / 14, abs=0.04)  # uniform over stored rows
    memory.store(0, torch.full((2, 2), 7.0), *(torch.zeros(2, k) for k in (1, 1, 1, 2)))
    assert memory.count.tolist() == [2, 10, 0]
    rows = memory.sample(200, exclude=1)
    assert (rows.obs == 7.0).all()


def test_the_memory_round_trips_with_its_random_stream():
    memory = CloneMemory(2, 6, 3, 2, seed=[4, 1])
    g = torch.Generator().manual_seed(0)
    memory.store(1, *(torch.randn(5, k, generator=g) for k in (3, 2, 2, 2, 2)))
    copy = CloneMemory(2, 6, 3, 2, seed=99)
    copy.load_state_dict(memory.state_dict())
    a, b = memory.sample(16, exclude=0), copy.sample(16, exclude=0)
    for name in ("obs", "action", "mu", "log_std", "q", "task"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    with pytest.raises(LegionError, match="cloning memory"):
        CloneMemory(3, 6, 3, 2).load_state_dict(memory.state_dict())


def test_clone_settings_are_checked():
    with pytest.raises(LegionError, match="clone_index"):
        LegionConfig(clone_index="skill")
    with pytest.raises(LegionError, match="clone_weight"):
        LegionConfig(clone_weight=-1.0)
    with pytest.raises(LegionError, match="clone_samples"):
        LegionConfig(clone_samples=0)
    assert not LegionConfig().cloning and LegionConfig(clone_critic_weight=1.0).cloning


# ---------------------------------------------------------------------- LEGION runs

SMOKE = SMOKE_LEGION + [
    "legion.clone_weight=1.0",
    "legion.clone_critic_weight=0.5",
    "legion.clone_samples=64",
    "legion.clone_batch_size=16",
]


@pytest.mark.parametrize("index", ["task", "component"])
def test_a_cloning_run_adds_the_term_only_after_the_first_task(tmp_path, index):
    cfg = resolve_config("smoke", SMOKE + [f"legion.clone_index={index}"])
    learner = make_learner(cfg, tmp_path / "run")
    learner.train()
    method = learner.method
    assert method.memory.count.tolist() == [64, 64]
    rows = read_csv(tmp_path / "run" / "train.csv")
    col = rows[0].index("aux_loss")
    task_col = rows[0].index("task")
    aux = {r[task_col]: [] for r in rows[1:]}
    for r in rows[1:]:
        aux[r[task_col]].append(float(r[col]))
    assert all(v == 0.0 for v in aux["reach"])
    assert any(v > 0.0 for v in aux["drawer-close"])
    described = (tmp_path / "run" / "config.json").read_text()
    assert '"clone_index": "' + index + '"' in described


def test_the_component_rule_releases_stored_states_in_the_current_tasks_component(tmp_path):
    cfg = resolve_config("smoke", SMOKE)
    learner = make_learner(cfg, tmp_path / "run")
    learner.train()
    method = learner.method
    rows = method.memory.sample(256, exclude=1)
    z = method.latent(rows.obs, rows.task, "mean")
    components = method.component_index(z)
    # pretend the current task occupies the component most stored reach states fall in
    method._current_components = torch.bincount(components).argmax().view(1)
    inside = torch.isin(components, method._current_components)
    assert inside.any()
    method.memory.rng = np.random.default_rng(0)
    full = LegionConfig(**{**method.cfg.to_dict(), "clone_index": "task"})
    with torch.no_grad():
        # the component rule: the same draws, with the rows inside the component dropped
        method.memory.rng = np.random.default_rng(0)
        drop = method.auxiliary_loss(None)
        method.cfg, keep_cfg = full, method.cfg
        method.memory.rng = np.random.default_rng(0)
        keep = method.auxiliary_loss(None)
        method.cfg = keep_cfg
    assert drop.item() != keep.item()


def test_a_cloning_run_stopped_by_sigterm_resumes_bit_for_bit(tmp_path, monkeypatch):
    resumed = assert_resumes_bit_for_bit(resolve_config("smoke", SMOKE), tmp_path, monkeypatch)
    assert resumed.method.memory.count.tolist() == [64, 64]
