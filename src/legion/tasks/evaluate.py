"""Vectorised evaluation: N episodes of every task of a stream, one policy call per step.

All episodes of all tasks run in lock-step; at each step the policy is called once on the
stacked observations of every episode still in flight (an episode leaves the batch when it
succeeds, since success at any step is the episode's success, or when it times out). The
environments are built once and reused by every evaluation round.

The policy is any callable ``policy(obs, task_index) -> actions`` taking ``obs`` of shape
``(B, obs_dim)`` (float32) and ``task_index`` of shape ``(B,)`` (int64, an index into
``Evaluator.tasks``), returning actions of shape ``(B, 4)`` in ``[-1, 1]``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from legion.errors import LegionError
from legion.tasks.catalogue import Catalogue, load_catalogue
from legion.tasks.env import DEFAULT_EPISODE_STEPS, TaskEnv

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: Offset between a run's seed and its evaluation seed, so that evaluation layouts (in
#: ``random`` mode) are never the training layouts.
EVAL_SEED_OFFSET = 1_000_003


@dataclass
class EvalResult:
    """Per-task outcome of one evaluation round."""

    tasks: tuple[str, ...]
    successes: np.ndarray  # (n_tasks, episodes) bool: episode succeeded at some step
    returns: np.ndarray  # (n_tasks, episodes) float: undiscounted episode return
    lengths: np.ndarray  # (n_tasks, episodes) int: steps taken
    env_steps: int
    seconds: float

    @property
    def success_rate(self) -> dict[str, float]:
        return {t: float(s) for t, s in zip(self.tasks, self.successes.mean(axis=1))}

    @property
    def mean_success(self) -> float:
        return float(self.successes.mean())


class Evaluator:
    """Runs ``episodes`` episodes of each task with one batched policy call per step.

    In ``random`` layout mode episode ``k`` of every round uses the layout of seed
    ``eval_seed + k``, so successive rounds are scored on the same layouts. In ``fixed`` mode
    every episode uses the task's fixed layout for ``seed`` (the one training sees).
    """

    def __init__(
        self,
        tasks: Sequence[str],
        *,
        episodes: int = 10,
        obs_layout: str = "paper12",
        layout_mode: str = "random",
        seed: int = 0,
        max_episode_steps: int = DEFAULT_EPISODE_STEPS,
        stop_on_success: bool = True,
        catalogue: Catalogue | None = None,
    ) -> None:
        if episodes < 1:
            raise LegionError(f"evaluation episodes must be >= 1, got {episodes}")
        cat = catalogue or load_catalogue()
        self.tasks = tuple(cat.get(t).name for t in tasks)
        self.episodes = int(episodes)
        self.layout_mode = layout_mode
        self.seed = int(seed)
        self.eval_seed = self.seed + EVAL_SEED_OFFSET
        self.max_episode_steps = int(max_episode_steps)
        self.stop_on_success = stop_on_success
        self.envs: list[TaskEnv] = []
        self.task_index = np.repeat(np.arange(len(self.tasks)), self.episodes)
        for name in self.tasks:
            spec = cat.get(name)
            for _ in range(self.episodes):
                self.envs.append(
                    TaskEnv(
                        spec,
                        obs_layout=obs_layout,
                        layout_mode=layout_mode,
                        seed=self.seed,
                        max_episode_steps=max_episode_steps,
                    )
                )
        self.obs_dim = self.envs[0].observation_space.shape[0]

    def run(self, policy: Policy) -> EvalResult:
        t0 = time.perf_counter()
        n = len(self.envs)
        obs = np.empty((n, self.obs_dim), dtype=np.float32)
        for i, env in enumerate(self.envs):
            k = i % self.episodes
            seed = self.eval_seed + k if self.layout_mode == "random" else None
            obs[i], _ = env.reset(seed=seed)
        success = np.zeros(n, dtype=bool)
        returns = np.zeros(n)
        lengths = np.zeros(n, dtype=np.int64)
        active = np.arange(n)
        env_steps = 0
        for _ in range(self.max_episode_steps):
            if active.size == 0:
                break
            actions = np.asarray(policy(obs[active], self.task_index[active]))
            if actions.shape != (active.size, 4):
                raise LegionError(
                    f"policy returned actions of shape {actions.shape}, expected ({active.size}, 4)"
                )
            keep = np.ones(active.size, dtype=bool)
            for j, i in enumerate(active):
                o, r, _, trunc, info = self.envs[i].step(actions[j])
                obs[i] = o
                returns[i] += r
                lengths[i] += 1
                if info["success"]:
                    success[i] = True
                if trunc or (self.stop_on_success and success[i]):
                    keep[j] = False
            env_steps += active.size
            active = active[keep]
        shape = (len(self.tasks), self.episodes)
        return EvalResult(
            tasks=self.tasks,
            successes=success.reshape(shape),
            returns=returns.reshape(shape),
            lengths=lengths.reshape(shape),
            env_steps=env_steps,
            seconds=time.perf_counter() - t0,
        )

    def close(self) -> None:
        for env in self.envs:
            env.close()
