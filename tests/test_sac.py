"""SAC: the batched ensemble, gradient isolation of its losses, temperatures, targets."""

import math

import pytest
import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

from legion.agents.networks import EnsembleLayerNorm, EnsembleLinear, EnsembleMLP, weight_copies
from legion.agents.sac import SAC, SACConfig
from sactools import batch, grads_of


@pytest.mark.parametrize("style", ["relu", "paper"])
def test_ensemble_equals_a_loop_of_separate_networks(style):
    torch.manual_seed(0)
    ens = EnsembleMLP(10, 3, hidden=16, layers=3, ensemble=2, style=style)
    x = torch.randn(5, 10)
    out = ens(x)
    assert out.shape == (2, 5, 3)
    for e in range(2):
        layers = []
        for mod in ens.net:
            if isinstance(mod, EnsembleLinear):
                lin = nn.Linear(mod.weight.shape[1], mod.weight.shape[2])
                lin.weight.data = mod.weight[e].T.clone()
                lin.bias.data = mod.bias[e, 0].clone()
                layers.append(lin)
            elif isinstance(mod, EnsembleLayerNorm):
                ln = nn.LayerNorm(mod.weight.shape[-1])
                ln.weight.data = mod.weight[e, 0].clone()
                ln.bias.data = mod.bias[e, 0].clone()
                layers.append(ln)
            else:
                layers.append(mod)
        torch.testing.assert_close(nn.Sequential(*layers)(x), out[e], rtol=1e-5, atol=1e-6)


def test_each_loss_only_reaches_its_own_parameters():
    torch.manual_seed(0)
    sac = SAC(12, 4, 0, 2, SACConfig(hidden=32))
    losses = sac.losses(batch())
    assert grads_of(sac, losses["critic_loss"]) == {"actor": False, "critic": True, "alpha": False}
    assert grads_of(sac, losses["actor_loss"]) == {"actor": True, "critic": False, "alpha": False}
    assert grads_of(sac, losses["alpha_loss"]) == {"actor": False, "critic": False, "alpha": True}


def test_per_task_temperatures_are_independent():
    torch.manual_seed(0)
    sac = SAC(12, 4, 0, 3, SACConfig(hidden=32, alpha_init=0.5))
    b = batch(n_tasks=1)  # every transition of task 0
    for _ in range(20):
        sac.update(b)
    log_alpha = sac.log_alpha.detach()
    assert log_alpha[0] != pytest.approx(math.log(0.5))
    init = torch.tensor(math.log(0.5)).item()  # as stored in float32
    assert log_alpha[1].item() == log_alpha[2].item() == init


def test_shared_temperature():
    sac = SAC(12, 4, 0, 3, SACConfig(hidden=32, alpha_per_task=False))
    assert sac.log_alpha.shape == (1,)
    sac.update(batch(n_tasks=3))


def test_target_update_is_polyak_average():
    torch.manual_seed(0)
    sac = SAC(12, 4, 0, 1, SACConfig(hidden=16, tau=0.1))
    before = [p.clone() for p in sac.critic_target.parameters()]
    with torch.no_grad():
        for p in sac.critic.parameters():
            p.add_(1.0)
    sac.update_targets()
    for b, t, p in zip(before, sac.critic_target.parameters(), sac.critic.parameters()):
        torch.testing.assert_close(t, b + 0.1 * (p - b))


def test_update_returns_finite_statistics_without_host_sync():
    sac = SAC(12, 4, 5, 2, SACConfig(hidden=32))
    b = batch()
    ctx = torch.randn(32, 5)
    stats = sac.update(b, context=ctx, next_context=ctx)
    assert stats.shape == (7,) and torch.isfinite(stats).all()


def test_actions_are_squashed_and_deterministic_mode_is_repeatable():
    sac = SAC(12, 4, 0, 1, SACConfig(hidden=32))
    obs = torch.randn(64, 12) * 10
    a = sac.act(obs, None, deterministic=False)
    assert a.shape == (64, 4) and a.abs().max() <= 1.0
    torch.testing.assert_close(sac.act(obs, None, True), sac.act(obs, None, True))


def test_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    sac = SAC(12, 4, 0, 1, SACConfig(hidden=32))
    x = torch.randn(16, 12)
    torch.manual_seed(1)
    a, logp = sac.sample_action(x)
    mu, log_std = sac._dist(x)
    base = torch.distributions.Normal(mu, log_std.exp())
    dist = torch.distributions.TransformedDistribution(
        base, [torch.distributions.transforms.TanhTransform(cache_size=1)]
    )
    torch.testing.assert_close(
        logp, dist.log_prob(a.clamp(-0.999999, 0.999999)).sum(-1), rtol=1e-3, atol=1e-3
    )


def test_bf16_autocast_runs():
    sac = SAC(12, 4, 0, 1, SACConfig(hidden=32, bf16=True))
    stats = sac.update(batch(n_tasks=1))
    assert torch.isfinite(stats).all()
    assert sac.critic.net[0].weight.dtype == torch.float32  # master weights stay fp32


class _CountCasts(TorchDispatchMode):
    """Counts the casts of float32 tensors of the given shapes to bfloat16."""

    def __init__(self, shapes):
        super().__init__()
        self.shapes, self.n = {tuple(s) for s in shapes}, 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is torch.ops.aten._to_copy.default and kwargs.get("dtype") == torch.bfloat16:
            self.n += args[0].dtype == torch.float32 and tuple(args[0].shape) in self.shapes
        return func(*args, **kwargs)


@pytest.mark.parametrize("style", ["paper", "simba", "layernorm"])
def test_bf16_weight_copies_give_autocasts_numbers(style):
    """Casting each weight once per update and reusing the copy (the critics' frozen pass
    included) gives the same statistics and parameters as autocast's casts, bit for bit."""
    runs = {}
    for copies in (True, False):
        torch.manual_seed(0)
        cfg = SACConfig(hidden=32, layers=2, style=style, bf16=True, bf16_weight_copies=copies)
        sac = SAC(12, 4, 3, 2, cfg)
        ctx = torch.randn(32, 3, generator=torch.Generator().manual_seed(1))
        stats = [sac.update(batch(seed=i), ctx, ctx) for i in range(6)]
        runs[copies] = (torch.stack(stats), [p.detach().clone() for p in sac.parameters()])
    assert torch.equal(runs[True][0], runs[False][0])
    assert all(torch.equal(a, b) for a, b in zip(runs[True][1], runs[False][1]))


def test_bf16_weight_copies_cast_each_weight_once_per_update():
    def shapes(net):
        return [m.weight.shape for m in net.modules() if isinstance(m, EnsembleLinear)]

    counts = {}
    for copies in (True, False):
        torch.manual_seed(0)
        sac = SAC(12, 4, 0, 2, SACConfig(hidden=32, bf16=True, bf16_weight_copies=copies))
        sac.update(batch())
        with _CountCasts(shapes(sac.critic)) as critic, _CountCasts(shapes(sac.actor)) as actor:
            sac.losses(batch())  # the forward passes of one update
        counts[copies] = critic.n, actor.n
    layers = len(shapes(sac.critic))
    # online critics once (copies) or twice (the frozen pass in the actor loss), targets once;
    # the actor once either way (π(s′) without gradients, then π(s) with them)
    assert counts == {True: (2 * layers, layers), False: (3 * layers, layers)}


def test_a_weight_copy_is_made_again_after_the_weight_changes():
    torch.manual_seed(0)
    lin, x = EnsembleLinear(2, 8, 4), torch.randn(2, 5, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16), weight_copies():
        before = lin(x)
        with torch.no_grad():
            lin.weight.add_(1.0)
        after = lin(x)
        with weight_copies(False):
            plain = lin(x)
    torch.testing.assert_close(after, plain, rtol=0, atol=0)
    assert not torch.equal(before, after)


def test_an_unknown_compile_mode_is_refused():
    with pytest.raises(ValueError, match="compile"):
        SAC(12, 4, 0, 2, SACConfig(hidden=32, compile="graphs"))


@pytest.mark.slow
def test_a_compiled_update_matches_the_eager_one():
    """``compile=default`` (with inductor drawing its noise from torch's generator, as eager
    does): the same statistics, parameters and context gradients as the eager update, over
    critic-only and full steps (``policy_delay`` 2)."""
    import torch._inductor.config as inductor

    runs = {}
    with inductor.patch(fallback_random=True):
        for mode in ("off", "default"):
            torch.manual_seed(0)
            sac = SAC(12, 4, 5, 2, SACConfig(hidden=32, policy_delay=2, compile=mode))
            stats, grads = [], []
            for step in range(3):
                ctx = torch.randn(32, 5, generator=torch.Generator().manual_seed(step))
                ctx.requires_grad_(True)
                torch.manual_seed(100 + step)
                stats.append(sac.update(batch(seed=step), context=ctx, next_context=ctx.detach()))
                grads.append(ctx.grad)
            runs[mode] = stats, grads, [p.detach() for p in sac.parameters()]
    for eager, compiled in zip(runs["off"], runs["default"]):
        for a, b in zip(eager, compiled):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
