"""The GPU path (marked ``cuda``: run where torch sees a CUDA device, e.g. by
``benchmarks/gpu_check.sh``; skipped elsewhere)."""

import pytest
import torch

import runtools
from legion.train.config import resolve_config
from legion.train.lifelong import Learner
from runtools import Crash, crash_after_checkpoint, read_csv

pytestmark = pytest.mark.cuda

TINY = [*runtools.TINY, "eval_layouts=1", "device=cuda"]


def test_a_cuda_run_resumes_exactly(tmp_path, monkeypatch):
    """LEGION on the GPU, crashed after its checkpoint at step 600 and resumed: the same
    curves as a run never stopped (the CUDA generator is in the checkpoint)."""
    ref = Learner(resolve_config("smoke", TINY), tmp_path / "ref")
    ref.train()
    undo = crash_after_checkpoint(monkeypatch, 600)
    with pytest.raises(Crash):
        Learner(resolve_config("smoke", TINY), tmp_path / "run").train()
    undo()
    Learner(resolve_config("smoke", TINY), tmp_path / "run", resume=True).train()
    for name in ("eval.csv", "train.csv", "episodes.csv"):
        assert read_csv(tmp_path / "run" / name) == read_csv(tmp_path / "ref" / name), name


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
