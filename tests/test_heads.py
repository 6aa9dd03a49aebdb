"""Knowledge-indexed heads (``legion.agents.legion.heads``, ``legion.heads``): one component is
the single-head network exactly, the mixture equals a loop over heads, a new component adds a
head without changing the others, and a LEGION smoke stream with heads resumes bit for bit."""

import pytest
import torch

from legion.agents.legion import LegionConfig
from legion.agents.legion.heads import HeadRouter, KnowledgeHeads
from legion.agents.legion.model import gaussian_log_scores
from legion.agents.networks import EnsembleMLP
from legion.errors import LegionError
from legion.train.config import resolve_config
from legion.train.lifelong import make_learner
from runtools import SMOKE_LEGION, assert_resumes_bit_for_bit

OBS, Z = 5, 2
Z_SLICE = slice(OBS, OBS + Z)


def components(means, var=0.05):
    m = torch.tensor(means, dtype=torch.float32)
    return m, torch.full_like(m, var), torch.log(torch.full((len(m),), 1.0 / len(m)))


def inputs(n=16, seed=0, z=None):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, OBS + Z + 3, generator=g)  # obs, z, then an action (the critics' input)
    if z is not None:
        x[:, Z_SLICE] = torch.as_tensor(z, dtype=torch.float32)
    return x


def network(slots=4, ensemble=2, seed=0):
    torch.manual_seed(seed)
    base = EnsembleMLP(OBS + Z + 3, 3, hidden=8, layers=2, ensemble=ensemble)
    return base, KnowledgeHeads(base, HeadRouter(slots, Z_SLICE))


def test_with_one_component_the_heads_are_the_single_head_network():
    base, heads = network()
    x = inputs()
    torch.testing.assert_close(heads(x), base(x))  # before any fit: slot 0 only
    heads.router.assign([7], components([[0.0, 0.0]]))
    torch.testing.assert_close(heads(x), base(x))  # one component: weight 1 on its slot
    assert heads.router.owner == {7: 0}


def test_the_output_is_the_responsibility_weighted_sum_over_heads():
    _, heads = network()
    with torch.no_grad():
        heads.weight.normal_()
        heads.bias.normal_()
    comps = components([[0.0, 0.0], [1.0, 1.0]], var=0.5)
    heads.router.assign([3, 9], comps)
    x = inputs(z=torch.rand(16, Z))
    p = torch.softmax(gaussian_log_scores(x[:, Z_SLICE], *comps), dim=1)
    h = heads.trunk(x.unsqueeze(0).expand(2, *x.shape))
    by_loop = sum(
        p[:, k].view(1, -1, 1) * (h @ heads.weight[slot] + heads.bias[slot])
        for k, slot in enumerate(heads.router.slots.tolist())
    )
    torch.testing.assert_close(heads(x), by_loop)
    heads.router.hard = True
    hard = heads(x)
    k = p.argmax(1)
    for i in range(len(x)):
        slot = heads.router.slots[k[i]]
        torch.testing.assert_close(
            hard[:, i],
            torch.einsum("ei,eio->eo", h[:, i], heads.weight[slot]) + heads.bias[slot][:, 0],
        )


def test_a_new_component_adds_a_head_and_leaves_the_others_unchanged():
    _, heads = network()
    with torch.no_grad():
        heads.weight.normal_()
    heads.router.assign([3], components([[0.0, 0.0]]))
    near_a = inputs(z=torch.zeros(16, Z))
    before = heads(near_a).detach().clone()
    slot0 = heads.weight[0].detach().clone()
    copies = heads.router.assign([3, 9], components([[0.0, 0.0], [5.0, 5.0]]))
    assert copies == [(1, 0)] and heads.router.owner == {3: 0, 9: 1}
    for dst, src in copies:
        heads.copy_slot(dst, src)
    torch.testing.assert_close(heads.weight[0], slot0)
    torch.testing.assert_close(heads.weight[1], slot0)  # starts where its mean was routed
    torch.testing.assert_close(heads(near_a), before)  # rows of the old component: unchanged
    # a component that disappears keeps its slot; a returning id finds it again
    heads.router.assign([9], components([[5.0, 5.0]]))
    assert heads.router.assign([9, 3], components([[5.0, 5.0], [0.0, 0.0]])) == []


def test_heads_need_the_knowledge_space():
    with pytest.raises(LegionError, match="heads"):
        LegionConfig(heads=4, knowledge_space=False)
    with pytest.raises(LegionError, match="heads"):
        LegionConfig(heads=-1)


SMOKE = SMOKE_LEGION + ["legion.heads=4"]


def test_a_run_with_heads_gives_components_slots_and_resumes_bit_for_bit(tmp_path, monkeypatch):
    cfg = resolve_config("smoke", SMOKE)
    learner = make_learner(cfg, tmp_path / "first")
    learner.train()
    router = learner.method.router
    assert isinstance(learner.sac.actor, KnowledgeHeads) and router.owner
    assert set(router.owner.values()) <= set(range(4))
    resumed = assert_resumes_bit_for_bit(cfg, tmp_path, monkeypatch)
    assert resumed.method.router.owner == router.owner
