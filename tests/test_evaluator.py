"""The vectorised evaluator on real tasks."""

import numpy as np
import pytest

from legion.errors import LegionError
from legion.tasks import Evaluator, expert_policy


def expert_batch_policy(evaluator):
    experts = [expert_policy(t) for t in evaluator.tasks]
    calls = []

    def policy(obs, task_index):
        calls.append(len(obs))
        return np.stack([experts[t].get_action(o) for o, t in zip(obs, task_index)])

    return policy, calls


def test_expert_scores_high_and_policy_is_batched():
    ev = Evaluator(["reach", "drawer-close", "window-close"], episodes=4, obs_layout="full39")
    policy, calls = expert_batch_policy(ev)
    res = ev.run(policy)
    assert res.successes.shape == (3, 4)
    assert res.mean_success >= 0.9
    assert set(res.success_rate) == {"reach", "drawer-close", "window-close"}
    # one call per step for all episodes in flight: the first call sees all 12 episodes
    assert calls[0] == 12
    assert len(calls) <= 150
    assert sum(calls) == res.env_steps == res.lengths.sum()


def test_random_policy_scores_low_and_rounds_are_repeatable():
    ev = Evaluator(["push", "pick-place"], episodes=3, seed=4)
    rng = np.random.default_rng(0)
    layouts = []

    def policy(obs, task_index):
        return rng.uniform(-1, 1, (len(obs), 4)).astype(np.float32)

    res = ev.run(policy)
    layouts.append([e.layout for e in ev.envs])
    ev.run(policy)
    layouts.append([e.layout for e in ev.envs])
    assert res.mean_success <= 0.34
    np.testing.assert_array_equal(np.array(layouts[0]), np.array(layouts[1]))
    assert res.lengths.max() == 150


def test_fixed_mode_evaluates_the_training_layout():
    from legion.tasks import TaskEnv

    ev = Evaluator(["push"], episodes=2, layout_mode="fixed", seed=8)
    ev.run(lambda o, t: np.zeros((len(o), 4), np.float32))
    train = TaskEnv("push", layout_mode="fixed", seed=8)
    train.reset()
    for env in ev.envs:
        np.testing.assert_array_equal(env.layout, train.layout)


def test_policy_with_wrong_action_shape_is_reported():
    ev = Evaluator(["reach"], episodes=2)
    with pytest.raises(LegionError, match=r"policy returned actions of shape \(2, 3\)"):
        ev.run(lambda o, t: np.zeros((len(o), 3)))
