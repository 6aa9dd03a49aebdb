"""The learner's recipes (LayerNorm + weight decay, SimBa, CrossQ, resets): their networks
exactly, the gradient isolation of their losses, save/load to the bit, and a smoke stream
under every lifelong and multi-task method, resumed bit for bit after SIGTERM."""

import io
import math

import pytest
import torch
import torch.nn.functional as F

from legion.agents import METHODS
from legion.agents.multitask import FiLMNetwork
from legion.agents.networks import (
    STYLES,
    EnsembleBatchRenorm,
    EnsembleMLP,
    ResidualBlock,
)
from legion.agents.sac import SAC, SACConfig
from legion.errors import LegionError
from legion.train.config import resolve_config
from legion.train.lifelong import make_learner
from legion.train.recipes import RECIPES as NAMED
from legion.train.recipes import override_text
from runtools import SMOKE_STREAM, assert_resumes_bit_for_bit, read_csv, slow_but
from sactools import batch, grads_of

#: Each recipe as ``sac.`` settings; every one of them is exercised below.
RECIPES = {
    "layernorm": dict(style="layernorm", weight_decay=0.01),
    "simba": dict(
        style="simba", actor_hidden=16, actor_layers=1, running_obs_norm=True, weight_decay=0.01
    ),
    "crossq": dict(style="batchrenorm", target_network=False, policy_delay=3, adam_beta1=0.5),
    "resets": dict(reset_every=4),
}


def sac_for(recipe: str, **extra) -> SAC:
    torch.manual_seed(0)
    return SAC(12, 4, 0, 2, SACConfig(hidden=32, **RECIPES[recipe], **extra))


# ---------------------------------------------------------------------- networks


@pytest.mark.parametrize("style", STYLES)
def test_every_style_maps_shared_or_per_member_inputs(style):
    torch.manual_seed(0)
    net = EnsembleMLP(10, 3, hidden=16, layers=2, ensemble=2, style=style)
    net.eval()
    x = torch.randn(5, 10)
    out = net(x)
    assert out.shape == (2, 5, 3) and torch.isfinite(out).all()
    torch.testing.assert_close(net(x.expand(2, 5, 10)), out)


def test_simba_is_embedding_residual_blocks_final_norm_output():
    torch.manual_seed(0)
    net = EnsembleMLP(10, 3, hidden=8, layers=2, ensemble=1, style="simba")
    blocks = [m for m in net.net if isinstance(m, ResidualBlock)]
    assert len(blocks) == 2
    x = torch.randn(4, 10)
    embed, b1, b2, norm, head = net.net
    h = embed(x.unsqueeze(0))
    for b in (b1, b2):  # x + W2 relu(W1 LN(x)), 4x wide inside
        assert b.up.weight.shape == (1, 8, 32) and b.down.weight.shape == (1, 32, 8)
        h = h + b.down(torch.relu(b.up(F.layer_norm(h, (8,)) * b.norm.weight + b.norm.bias)))
    expected = head(F.layer_norm(h, (8,)) * norm.weight + norm.bias)
    torch.testing.assert_close(net(x), expected)


def test_batch_renorm_is_batch_norm_in_warmup_and_running_statistics_in_eval():
    torch.manual_seed(0)
    bn = EnsembleBatchRenorm(2, 5, momentum=0.9, warmup=3)
    x = torch.randn(2, 64, 5) * 3 + 1
    out = bn(x)  # training mode, inside the warmup: plain batch normalisation per member
    for e in range(2):
        ref = F.batch_norm(x[e], None, None, training=True, eps=bn.eps)
        torch.testing.assert_close(out[e], ref, rtol=1e-5, atol=1e-5)
    mean, var = x.mean(1, keepdim=True), x.var(1, keepdim=True, unbiased=False)
    torch.testing.assert_close(bn.running_mean, 0.1 * mean)
    torch.testing.assert_close(bn.running_var, 0.9 + 0.1 * var)
    bn.eval()
    steps = int(bn.steps)
    out = bn(x)
    assert int(bn.steps) == steps, "evaluation moves no statistics"
    ref = (x - bn.running_mean) / (bn.running_var + bn.eps).sqrt()
    torch.testing.assert_close(out, ref)


def test_batch_renorm_after_warmup_corrects_towards_the_running_statistics():
    bn = EnsembleBatchRenorm(1, 3, momentum=0.5, warmup=0, r_max=2.0, d_max=0.5)
    x = torch.randn(1, 256, 3) * 10 + 5  # far from the running N(0, 1): r and d clip
    running_std = (bn.running_var + bn.eps).sqrt()
    mean, std = x.mean(1, keepdim=True), (x.var(1, keepdim=True, unbiased=False) + bn.eps).sqrt()
    r = (std / running_std).clamp(0.5, 2.0)
    d = ((mean - bn.running_mean) / running_std).clamp(-0.5, 0.5)
    torch.testing.assert_close(bn(x), (x - mean) / std * r + d)
    assert (r == 2.0).all() and (d == 0.5).all()


@pytest.mark.parametrize("style", ["layernorm", "simba", "batchrenorm"])
def test_film_modulates_each_hidden_layer_of_every_style(style):
    """FiLM's generator starts at zero, so the network equals its trunk; modulated, it
    differs, and the number of modulated places is ``layers``."""
    torch.manual_seed(0)
    table = torch.randn(3, 6)
    net = FiLMNetwork(10 + 3, 4, obs_dim=10, table=table, hidden=8, layers=2, style=style)
    net.eval()
    x = torch.cat([torch.randn(5, 10), F.one_hot(torch.arange(5) % 3, 3).float()], -1)
    torch.testing.assert_close(net(x), net.trunk(x[:, :10]))
    with torch.no_grad():
        net.generator.net[-1].bias.normal_()
    assert not torch.allclose(net(x), net.trunk(x[:, :10]))
    net.reset_parameters()
    assert net.generator.net[-1].bias.abs().sum() == 0, "a reset keeps the generator at zero"


# ---------------------------------------------------------------------- the learner


@pytest.mark.parametrize("recipe", RECIPES)
def test_each_loss_of_every_recipe_only_reaches_its_own_parameters(recipe):
    sac = sac_for(recipe)
    losses = sac.losses(batch())
    assert grads_of(sac, losses["critic_loss"]) == {"actor": False, "critic": True, "alpha": False}
    assert grads_of(sac, losses["actor_loss"]) == {"actor": True, "critic": False, "alpha": False}
    assert grads_of(sac, losses["alpha_loss"]) == {"actor": False, "critic": False, "alpha": True}
    act = sac.act(batch().obs, None, deterministic=True)
    assert act.shape == (32, 4) and (act.abs() <= 1).all()


@pytest.mark.parametrize("recipe", RECIPES)
def test_every_recipe_saves_and_loads_to_the_bit(recipe):
    a = sac_for(recipe)
    for i in range(6):
        a.update(batch(seed=i))
    blob = io.BytesIO()
    torch.save(a.state_dict(), blob)
    blob.seek(0)
    b = sac_for(recipe)
    b.load_state_dict(torch.load(blob, weights_only=True))
    rng = torch.get_rng_state()
    sa = torch.stack([a.update(batch(seed=10 + i)) for i in range(6)])
    torch.set_rng_state(rng)
    sb = torch.stack([b.update(batch(seed=10 + i)) for i in range(6)])
    assert torch.equal(sa, sb)
    for p, q in zip(a.parameters(), b.parameters()):
        assert torch.equal(p, q)
    assert a.updates == b.updates == 12


def test_weight_decay_is_decoupled_and_spares_the_temperatures():
    sac = sac_for("layernorm")
    assert isinstance(sac.optimizer, torch.optim.AdamW)
    decay = {id(p): g["weight_decay"] for g in sac.optimizer.param_groups for p in g["params"]}
    assert decay[id(sac.log_alpha)] == 0.0
    assert all(decay[id(p)] == 0.01 for p in sac.actor.parameters())
    assert all(decay[id(p)] == 0.01 for p in sac.critic.parameters())
    assert isinstance(SAC(12, 4, config=SACConfig(hidden=8)).optimizer, torch.optim.Adam)


def test_running_observation_statistics_follow_the_sampled_batches():
    sac = sac_for("simba")
    b = batch(n=50)
    sac.update(b)
    sac.update(b)
    assert int(sac.obs_norm.count) == 100
    torch.testing.assert_close(sac.obs_norm.mean, b.obs.mean(0))
    x = sac.inputs(b.obs, None)
    torch.testing.assert_close(x.mean(0), torch.zeros(12), atol=1e-5, rtol=0)


def test_crossq_has_no_targets_and_updates_the_actor_every_third_step():
    sac = sac_for("crossq")
    assert sac.critic_target is None and "critic_target" not in sac.state_dict()
    assert sac.optimizer.defaults["betas"] == (0.5, 0.999)
    changed = []
    for i in range(7):
        before = [p.detach().clone() for p in sac.actor.parameters()]
        sac.update(batch(seed=i))
        changed.append(any(not torch.equal(p, q) for p, q in zip(before, sac.actor.parameters())))
    assert changed == [True, False, False, True, False, False, True]
    assert not sac.actor.training and not sac.critic.training, "acting uses running statistics"


def test_crossq_critics_see_both_halves_of_the_joint_batch():
    sac = sac_for("crossq")
    first = sac.critic.net[0]
    assert isinstance(first, EnsembleBatchRenorm)
    b = batch(n=16)
    sac.losses(b)
    seen = first.running_mean / (1 - first.momentum)  # one step from zero
    obs_half = sac.inputs(b.obs, None).mean(0)
    next_half = sac.inputs(b.next_obs, None).mean(0)
    joint = (obs_half + next_half) / 2
    torch.testing.assert_close(seen[0, 0, :12], joint, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(joint, obs_half)


def test_a_reset_draws_new_networks_and_keeps_the_methods_parameters():
    sac = sac_for("resets", alpha_init=0.3)
    extra = torch.nn.Parameter(torch.ones(3))
    sac.add_parameters([extra])
    for i in range(3):
        sac.update(batch(seed=i))
    assert sac.optimizer.state
    before = [p.detach().clone() for p in sac.actor.parameters()]
    sac.reset()
    assert all(not torch.equal(p, q) for p, q in zip(before, sac.actor.parameters()))
    assert torch.equal(sac.critic_target.net[0].weight, sac.critic.net[0].weight)
    assert sac.log_alpha.detach().tolist() == pytest.approx([math.log(0.3)] * 2)
    assert not sac.optimizer.state, "a fresh optimiser"
    assert any(p is extra for p in sac.parameters()) and torch.equal(extra, torch.ones(3))


def test_resets_come_every_reset_every_updates(monkeypatch):
    sac = sac_for("resets")
    calls = []
    monkeypatch.setattr(sac, "reset", lambda: calls.append(sac.updates))
    for i in range(13):
        sac.update(batch(seed=i))
    assert calls == [4, 8, 12]


# ---------------------------------------------------------------------- every method

#: Two tasks of 100 steps: each recipe's smoke stream under a method, in about 3 s.
SMOKE = SMOKE_STREAM
#: The methods every recipe runs under in the default suite (FiLM on every style: above);
#: the rest are marked slow.
QUICK_METHODS = {"legion", "packnet"}


def overrides(recipe: str) -> list[str]:
    out = [f"sac.{k}={override_text(v)}" for k, v in RECIPES[recipe].items()]
    return out + (["updates_per_step=2"] if recipe == "resets" else [])


def cases():
    for recipe in RECIPES:
        for agent in sorted(METHODS):
            marks = () if agent in QUICK_METHODS else (pytest.mark.slow,)
            yield pytest.param(recipe, agent, marks=marks, id=f"{recipe}-{agent}")


@pytest.mark.parametrize("recipe, agent", list(cases()))
def test_every_recipe_runs_a_smoke_stream_under_every_method(tmp_path, recipe, agent):
    mode = METHODS[agent].modes[0]
    cfg = resolve_config("smoke", SMOKE + overrides(recipe) + [f"agent={agent}", f"mode={mode}"])
    learner = make_learner(cfg, tmp_path / "run")
    summary = learner.train()
    assert summary["global_step"] == 200
    for key, value in RECIPES[recipe].items():
        assert getattr(learner.sac.cfg, key) == value
    rows = read_csv(tmp_path / "run" / "train.csv")
    assert len(rows) > 1


@pytest.mark.parametrize("recipe", slow_but(["simba", "crossq", "resets"], "crossq"))
def test_a_recipe_run_stopped_by_sigterm_resumes_bit_for_bit(tmp_path, monkeypatch, recipe):
    cfg = resolve_config("smoke", SMOKE + overrides(recipe) + ["agent=legion"])
    assert_resumes_bit_for_bit(cfg, tmp_path, monkeypatch, at=120)


# ---------------------------------------------------------------------- named recipes


@pytest.mark.parametrize("name", NAMED)
def test_every_named_recipe_resolves_builds_and_updates(name):
    cfg = resolve_config("quick", [f"recipe={name}"])
    assert cfg.recipe == name
    for key, value in NAMED[name].items():
        node = cfg
        for part in key.split("."):
            node = getattr(node, part)
        assert node == value, key
    torch.manual_seed(0)
    sac = SAC(12, 4, 0, 2, cfg.sac)
    stats = sac.update(batch(n=cfg.sac.batch_size))
    assert torch.isfinite(stats).all()


def test_overrides_after_a_recipe_win_and_unknown_recipes_are_named():
    cfg = resolve_config("quick", ["sac.lr=3e-4", "recipe=crossq"])
    assert cfg.sac.lr == 3e-4 and cfg.sac.policy_delay == 3
    with pytest.raises(LegionError, match="unknown recipe 'crosq'.*closest: crossq"):
        resolve_config("quick", ["recipe=crosq"])
