"""The SAC update through the device-copy path (every batch copied, as off the CPU) and through
the storage mirrored on the device equals the CPU path, and the methods' contract with the
loop has no import circle."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from legion.train.config import resolve_config
from legion.train.lifelong import Learner

TINY = [
    "sac.hidden=32",
    "sac.batch_size=32",
    "legion.encoder_hidden=32",
    "legion.decoder_hidden=32",
    "legion.upstream_every=2",
    "eval_layouts=1",
    "threads=1",
    "progress=false",
    "tensorboard=false",
]


def learner_with_data(tmp_path, name: str, copy: bool, *extra: str) -> Learner:
    cfg = resolve_config("smoke", TINY + list(extra))
    learner = Learner(cfg, tmp_path / name)
    learner.copy_batches = copy
    rng = np.random.default_rng(0)
    for i in range(200):
        obs = rng.uniform(-0.3, 0.3, learner.obs_dim).astype(np.float32)
        nxt = obs + rng.normal(0, 0.01, learner.obs_dim).astype(np.float32)
        learner.buffer.add(obs, rng.uniform(-1, 1, 4), rng.normal(), nxt, False, i % 2)
    learner.method.on_task_start(learner.schedule[0])
    return learner


def encoder_of(learner):
    return [p.detach().clone() for p in learner.method.model.encoder_parameters()]


#: The update's three ways to its batch: the host's arrays shared with torch (the CPU path),
#: a copy of every sampled batch (the host path off the CPU), and a mirror of the storage on
#: the device gathered there (replay.gather=device, the default off the CPU).
PATHS = {"host": (False, "host"), "copy": (True, "host"), "device": (False, "device")}


@pytest.mark.parametrize("detach", ["true", "false"])
def test_every_batch_path_gives_the_cpu_paths_losses_and_parameters(tmp_path, detach):
    runs = {}
    for path, (copy, gather) in PATHS.items():
        torch.manual_seed(0)
        learner = learner_with_data(
            tmp_path, path, copy, f"legion.detach_z={detach}", f"replay.gather={gather}"
        )
        assert (learner.device_replay is not None) == (gather == "device")
        before = encoder_of(learner)
        for step in range(6):
            learner.pos.global_step = learner.pos.step = step
            learner._update()
        runs[path] = (learner, before)
    cpu, cpu_before = runs["host"]
    cpu_moved = [not torch.equal(a, b) for a, b in zip(cpu_before, encoder_of(cpu))]
    # the encoder always moves by its own (upstream) updates; with detach_z=false SAC's
    # gradient reaches it too, on every path alike
    assert any(cpu_moved)
    for path in ("copy", "device"):
        other, other_before = runs[path]
        torch.testing.assert_close(cpu.stats.state()[0], other.stats.state()[0])
        for a, b in zip(cpu.sac.parameters(), other.sac.parameters()):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        moved = [not torch.equal(a, b) for a, b in zip(other_before, encoder_of(other))]
        assert moved == cpu_moved, path
        for a, b in zip(encoder_of(cpu), encoder_of(other)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        assert np.array_equal(cpu.buffer.data_ratio()[1], other.buffer.data_ratio()[1])


def test_with_detach_off_the_sac_loss_reaches_the_encoder_on_the_copy_path(tmp_path):
    learner = learner_with_data(tmp_path, "r", True, "legion.detach_z=false")
    learner.buffer.sample(learner.cfg.sac.batch_size, out=learner._batch)
    b = learner._batch.to_torch(learner.device)  # a fresh batch, as off the CPU
    ctx, next_ctx = learner.method.contexts(b)
    out = learner.sac.losses(b, ctx, next_ctx)
    (out["critic_loss"] + out["actor_loss"]).backward()
    grads = [p.grad for p in learner.method.model.encoder_parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_importing_the_agents_imports_nothing_of_the_training_package():
    """No import circle: methods know the loop only through legion.agents.contract."""
    code = (
        "import sys, legion.agents, legion.agents.legion, legion.agents.baselines, "
        "legion.agents.multitask; "
        "print(sorted(m for m in sys.modules if m.startswith('legion.train')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_methods_get_the_contracts_view_and_nothing_else(tmp_path):
    from legion.agents.contract import LearnerView
    from legion.train.lifelong import LoopView

    def public(cls):
        return {n for n in vars(cls) if not n.startswith("_")}

    assert public(LoopView) == public(LearnerView)
    learner = learner_with_data(tmp_path, "r", False)
    view = learner.method.learner
    assert isinstance(view, LoopView) and view is not learner
    with pytest.raises(AttributeError):
        view._tbatch  # noqa: B018 (the loop's internals are out of reach)
    with pytest.raises(AttributeError):
        view.anything = 1
    assert view.pos is learner.pos and view.sac is learner.sac


def test_a_run_gathering_on_the_device_trains_and_resumes_as_the_host_path(tmp_path, monkeypatch):
    """LEGION (its own draws from the buffer included) with the storage mirrored on the
    CPU "device": the host path's curves, also when it crashes after a checkpoint and resumes
    (the mirror is copied again from the reloaded buffer)."""
    import runtools
    from runtools import Crash, assert_same_curves, crash_after_checkpoint

    tiny = [*runtools.TINY, "eval_layouts=1"]
    Learner(resolve_config("smoke", tiny), tmp_path / "host").train()
    device = [*tiny, "replay.gather=device"]
    undo = crash_after_checkpoint(monkeypatch, 300)
    with pytest.raises(Crash):
        Learner(resolve_config("smoke", device), tmp_path / "device").train()
    undo()
    resumed = Learner(resolve_config("smoke", device), tmp_path / "device", resume=True)
    assert resumed.device_replay is not None
    resumed.train()
    assert_same_curves(tmp_path / "device", tmp_path / "host")


@pytest.mark.slow
def test_a_compiled_legion_run_resumes_exactly(tmp_path, monkeypatch):
    """LEGION with its SAC update through ``torch.compile``: crashed after its checkpoint and
    resumed, the curves of a run never stopped (the compiled kernels' noise comes from torch's
    generator, which the checkpoint holds)."""
    from runtools import TINY as RUN
    from runtools import assert_resumes_exactly

    assert_resumes_exactly(tmp_path, monkeypatch, [*RUN, "eval_layouts=1", "sac.compile=default"])
