"""The GPU path (marked ``cuda``: run where torch sees a CUDA device, e.g. by
``benchmarks/gpu_check.sh``; skipped elsewhere)."""

from dataclasses import fields

import pytest
import torch

import runtools
from legion.train.config import resolve_config
from legion.train.lifelong import Learner
from runtools import assert_resumes_exactly

pytestmark = pytest.mark.cuda

TINY = [*runtools.TINY, "eval_layouts=1", "device=cuda"]


def test_a_cuda_run_resumes_exactly(tmp_path, monkeypatch):
    """LEGION on the GPU, crashed after its checkpoint at step 600 and resumed: the same
    curves as a run never stopped (the CUDA generator is in the checkpoint)."""
    assert_resumes_exactly(tmp_path, monkeypatch, TINY)


def test_the_cuda_update_copies_batches_and_reaches_the_encoder(tmp_path):
    cfg = resolve_config("smoke", TINY + ["legion.detach_z=false"])
    learner = Learner(cfg, tmp_path / "r")
    assert learner.copy_batches and learner.sac.device.type == "cuda"
    import numpy as np

    rng = np.random.default_rng(0)
    for i in range(200):
        obs = rng.uniform(-0.3, 0.3, learner.obs_dim).astype(np.float32)
        learner.buffer.add(obs, rng.uniform(-1, 1, 4), rng.normal(), obs, False, i % 2)
    before = [p.detach().clone() for p in learner.method.model.encoder_parameters()]
    learner.method.on_task_start(learner.schedule[0])
    learner.pos.global_step = 1  # no upstream update at this step: only SAC's step moves it
    learner.method.schedule.upstream_block = 0
    learner._update()
    after = list(learner.method.model.encoder_parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))


@pytest.mark.parametrize("mode", ["default", "reduce-overhead"])
def test_the_compiled_cuda_update_matches_the_eager_one(mode):
    """``sac.compile`` on the GPU (``reduce-overhead``: CUDA graphs), with inductor drawing its
    noise from torch's generator: the eager update's statistics, parameters and context
    gradients over critic-only and full steps."""
    import torch._inductor.config as inductor

    from legion.agents.sac import SAC, SACConfig
    from legion.replay import TorchBatch
    from sactools import batch

    runs = {}
    with inductor.patch(fallback_random=True):
        for compile_mode in ("off", mode):
            torch.manual_seed(0)
            cfg = SACConfig(hidden=64, policy_delay=2, compile=compile_mode)
            sac = SAC(12, 4, 5, 2, cfg, device="cuda")
            stats, grads = [], []
            for step in range(6):
                ctx = torch.randn(32, 5, generator=torch.Generator().manual_seed(step)).cuda()
                ctx.requires_grad_(True)
                torch.manual_seed(100 + step)
                b = batch(seed=step)
                b = TorchBatch(**{f.name: getattr(b, f.name).cuda() for f in fields(b)})
                stats.append(sac.update(b, context=ctx, next_context=ctx.detach()).clone())
                grads.append(ctx.grad.clone())
            runs[compile_mode] = stats, grads, [p.detach() for p in sac.parameters()]
    for eager, compiled in zip(runs["off"], runs[mode]):
        for a, b in zip(eager, compiled):
            torch.testing.assert_close(b, a, rtol=1e-3, atol=1e-4)


def test_a_graphed_legion_run_resumes_exactly(tmp_path, monkeypatch):
    """LEGION on the GPU with the update compiled into CUDA graphs: crashed after its
    checkpoint and resumed, the curves of a run never stopped."""
    assert_resumes_exactly(tmp_path, monkeypatch, [*TINY, "sac.compile=reduce-overhead"])
