"""The forgetting diagnostics (``legion.train.diagnostics``): each measurement against hand
computations on tiny fixed problems, the evaluator's discounted returns, and a smoke stream
with ``diagnostics=true`` that writes its rows, trains exactly as without, and resumes."""

import math

import numpy as np
import pytest
import torch

from legion.errors import LegionError
from legion.tasks.evaluate import Evaluator
from legion.train.config import resolve_config
from legion.train.diagnostics import (
    FIELDS,
    action_drift,
    flat_gradient,
    gradient_cosine,
    implied_return,
)
from legion.train.lifelong import make_learner
from runtools import SMOKE_LEGION, assert_resumes_bit_for_bit, read_csv, training_rows


def test_the_implied_return_of_an_exact_critic_is_the_discounted_return():
    # constant reward r: an exact critic has Q = r / (1 - γ) everywhere
    r, gamma, steps = 0.7, 0.9, 12
    q = r / (1 - gamma)
    realised = sum(gamma**t * r for t in range(steps))
    assert implied_return(np.array([q]), np.array([q]), gamma, steps)[0] == pytest.approx(realised)
    # by hand: 10 - 0.9^2 * 5 = 5.95
    assert implied_return(np.array([10.0]), np.array([5.0]), 0.9, 2)[0] == pytest.approx(5.95)


def test_gradient_cosine_and_flat_gradient_by_hand():
    assert gradient_cosine(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 1.0])) == pytest.approx(
        1 / math.sqrt(2)
    )
    assert gradient_cosine(torch.tensor([1.0, 2.0]), torch.tensor([-2.0, -4.0])) == pytest.approx(
        -1.0
    )
    assert math.isnan(gradient_cosine(torch.zeros(2), torch.ones(2)))
    # L1 = (w·x1)^2, L2 = (w·x2)^2 at w = (1, 1): ∇L = 2 (w·x) x
    w = torch.nn.Parameter(torch.ones(2))
    unused = torch.nn.Parameter(torch.ones(3))
    x1, x2 = torch.tensor([1.0, 0.0]), torch.tensor([1.0, -2.0])
    g1 = flat_gradient((w @ x1) ** 2, [w, unused])
    g2 = flat_gradient((w @ x2) ** 2, [w, unused])
    assert g1.tolist() == [2.0, 0.0, 0.0, 0.0, 0.0]
    assert g2.tolist() == [-2.0, 4.0, 0.0, 0.0, 0.0]
    assert gradient_cosine(g1, g2) == pytest.approx(-4.0 / (2.0 * math.sqrt(20.0)))


def test_action_drift_is_the_mean_absolute_difference():
    a = np.array([[0.0, 1.0], [0.5, -0.5]])
    b = np.array([[0.5, 1.0], [0.5, 0.5]])
    assert action_drift(a, b) == pytest.approx((0.5 + 0 + 0 + 1.0) / 4)
    assert action_drift(a, a) == 0.0


def test_the_evaluator_records_discounted_returns_and_first_and_last_states():
    kw = dict(episodes=2, layout_mode="random", max_episode_steps=20, stop_on_success=False)
    ev = Evaluator(["reach"], discount=1.0, **kw)
    zero = lambda o, t: np.zeros((len(o), 4))  # noqa: E731
    res = ev.run(zero)
    np.testing.assert_allclose(res.discounted, res.returns)
    assert (res.lengths == 20).all()
    assert res.first_obs.shape == (1, 2, ev.obs_dim) and res.last_obs.shape == (1, 2, ev.obs_dim)
    again = Evaluator(["reach"], discount=0.5, **kw).run(zero)
    assert (again.discounted < again.returns).all()
    np.testing.assert_array_equal(again.first_obs, res.first_obs)
    assert Evaluator(["reach"], **kw).run(zero).discounted is None


SMOKE = SMOKE_LEGION + [
    "eval_layouts=2",
    "diagnostic_episodes=2",
    "diagnostic_states=32",
    "diagnostic_batch=32",
]


def test_diagnostics_write_a_row_per_seen_task_and_leave_training_unchanged(tmp_path):
    plain = make_learner(resolve_config("smoke", SMOKE), tmp_path / "plain")
    plain.train()
    cfg = resolve_config("smoke", SMOKE + ["diagnostics=true", "legion.probe_every_task=true"])
    make_learner(cfg, tmp_path / "diag").train()
    rows = read_csv(tmp_path / "diag" / "diagnostics.csv")
    assert rows[0] == list(FIELDS)
    table = [dict(zip(rows[0], r)) for r in rows[1:]]
    assert [(r["trained_task"], r["task"]) for r in table] == [
        ("reach", "reach"),
        ("drawer-close", "reach"),
        ("drawer-close", "drawer-close"),
    ]
    first, old, current = table
    assert first["action_drift"] == "nan" and first["cos_actor"] == "nan"
    assert math.isfinite(float(old["action_drift"])) and float(old["action_drift"]) > 0
    assert -1.0 <= float(old["cos_actor"]) <= 1.0 and -1.0 <= float(old["cos_critic"]) <= 1.0
    assert current["cos_actor"] == "nan"  # no earlier task to compare with itself
    for r in table:
        assert float(r["value_error"]) == pytest.approx(
            float(r["implied_return"]) - float(r["realised_return"]), rel=1e-4, abs=1e-4
        )
    # the probe: every task under every seen task's latent; its diagonal is the evaluation
    probe = read_csv(tmp_path / "diag" / "probe.csv")
    table = [dict(zip(probe[0], r)) for r in probe[1:]]
    assert [(r["trained_task"], r["latent_task"]) for r in table] == [
        ("reach", "reach"),
        ("reach", "reach"),
        ("drawer-close", "reach"),
        ("drawer-close", "reach"),
        ("drawer-close", "drawer-close"),
        ("drawer-close", "drawer-close"),
    ]
    eval_rows = read_csv(tmp_path / "diag" / "eval.csv")
    ends = [dict(zip(eval_rows[0], r)) for r in eval_rows[1:]]
    ends = [e for e in ends if e["end_of_task"] == "1"]
    for r in table:
        if r["latent_task"] == r["eval_task"]:
            same = [e for e in ends if (e["step"], e["eval_task"]) == (r["step"], r["eval_task"])]
            assert same and float(same[0]["success"]) == float(r["success"])
    # the measurements leave no trace on training
    assert read_csv(tmp_path / "diag" / "eval.csv") == read_csv(tmp_path / "plain" / "eval.csv")
    assert training_rows(tmp_path / "diag") == training_rows(tmp_path / "plain")


def test_a_run_with_diagnostics_resumes_bit_for_bit(tmp_path, monkeypatch):
    cfg = resolve_config("smoke", SMOKE + ["diagnostics=true", "legion.probe_every_task=true"])
    files = ("eval.csv", "diagnostics.csv", "probe.csv")
    assert_resumes_bit_for_bit(cfg, tmp_path, monkeypatch, files=files)


def test_diagnostics_settings_are_checked():
    with pytest.raises(LegionError, match="mode=multitask"):
        resolve_config("smoke", ["diagnostics=true", "mode=multitask", "agent=mtsac"])
    with pytest.raises(LegionError, match="diagnostic_episodes"):
        resolve_config("smoke", ["diagnostics=true", "eval_layouts=2", "diagnostic_episodes=3"])
