import os
import warnings

import pytest

# Tests must never reach a model hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
# Under pytest-xdist (`make test` runs one worker per core) every worker and every process it
# starts computes on one thread, so that the workers do not take each other's cores.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    """Tests marked ``cuda`` skip, saying why, where torch sees no CUDA device."""
    import torch

    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU (torch.cuda.is_available() is False)")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _quiet_expert_warnings():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
        yield


#: The smallest LEGION run an agent can be deployed from: the smoke stream (reach, then
#: drawer-close) at 400 steps a task, with a knowledge-space fit in each task and a checkpoint
#: at each task's end. About 15 s on one thread.
SMOKE_AGENT_ARGS = [
    "steps_per_task=400",
    "warmup_steps=100",
    "eval_every=400",
    "eval_layouts=1",
    "checkpoint_every=400",
    "log_every=100",
    "legion.first_fit_step=200",
    "legion.refit_every=200",
    "legion.compare_z_modes=false",
    "threads=1",
    "progress=false",
    "tensorboard=false",
]


@pytest.fixture(scope="session")
def smoke_agent_run(tmp_path_factory):
    """A run folder of a smoke-trained LEGION agent (`legion train`, in a subprocess), shared
    by every test of the session that deploys or composes with a trained agent."""
    from runtools import legion

    out = tmp_path_factory.mktemp("smoke-agent") / "run"
    legion(
        "train",
        "--preset",
        "smoke",
        "--out",
        str(out),
        *SMOKE_AGENT_ARGS,
        env={"OMP_NUM_THREADS": "1"},
    )
    return out
