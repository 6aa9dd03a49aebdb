"""SAC learns real Meta-World tasks (the learner's end-to-end check).

Measured on this project's 2-core CPUs (docs/training.md, "Learning checks"): a fresh SAC of
the `quick` preset's shape (2x256, batch 128), the paper's 12-d observation, random layouts,
evaluated every 5,000 steps on 20 seeded random layouts, reached 0.75 (seed 0) and 1.00
(seed 1) at 15,000 steps and oscillated between 0.45 and 0.75 afterwards (AMD EPYC,
2026-12-13). On the 20 held-out layouts of ``legion.tasks.layouts`` (the protocol every run is
now evaluated with) seed 1 scored 0.05, 0.65 and 0.70 at 5k, 10k and 15k steps (Intel Xeon
@ 2.00GHz, one thread, 2026-12-18), and 0.05, 0.35 and 0.90 on an AMD EPYC (one thread,
2026-12-21; ``results/learning-checks/``). A run is deterministic on a given CPU and thread
count but not across CPU models, so the threshold leaves room: at least half of the held-out
layouts solved within 15k steps, from a policy that solves almost none at 5k.
"""

import pytest

from legion.train.config import resolve_config
from legion.train.lifelong import Learner

#: Env steps within which an evaluation must reach the threshold (measured, see module doc).
REACH_BUDGET = 15_000
THRESHOLD = 0.5
EPISODES = 20


@pytest.mark.slow  # a 15k-step learning check, about 4 min
def test_sac_learns_reach(tmp_path):
    cfg = resolve_config(
        "quick",
        [
            "agent=sac",
            "stream=reach",
            f"steps_per_task={REACH_BUDGET}",
            "layout_mode=random",
            "eval_every=5000",
            f"eval_layouts={EPISODES}",
            "checkpoint_every=0",
            "progress=false",
            "tensorboard=false",
            "seed=1",
            "threads=1",
        ],
    )
    summary = Learner(cfg, tmp_path / "reach").train()
    curve = [(e["step"], e["success"]["reach"]) for e in summary["evals"]]
    assert max(s for _, s in curve) >= THRESHOLD, curve
    assert curve[0][1] < THRESHOLD, "an untrained policy must not pass already"


@pytest.mark.slow
def test_finetuning_forgets_and_learns_each_task(tmp_path):
    """Plain fine-tuning learns each task of the `quick` stream and forgets the first.

    Measured (docs/results.md): seed 0, one thread, the `quick` preset (reach, drawer-close,
    handle-press, 40k steps each) learns every task (diagonal 1.0, 1.0, 1.0) and reach falls
    to 0 by the end of the stream; about 19 min on one core of the 2-core CPU.
    """
    cfg = resolve_config(
        "quick",
        [
            "agent=finetune",
            "seed=0",
            "threads=1",
            "progress=false",
            "tensorboard=false",
            "checkpoint_every=0",
        ],
    )
    summary = Learner(cfg, tmp_path / "quick").train()
    m = summary["matrices"][0]
    n = len(m)
    learned = [m[i][i] for i in range(n)]
    assert min(learned) >= 0.8, m
    assert m[0][0] - m[0][n - 1] >= 0.5, m  # the first task is forgotten
