"""Vectorised evaluation: N episodes of every task of a stream, one policy call per step.

All episodes of all tasks run in lock-step; at each step the policy is called once on the
stacked observations of every episode still in flight (an episode leaves the batch when it
succeeds, since success at any step is the episode's success, or when it times out). The
environments are built once and reused by every evaluation round.

The policy is any callable ``policy(obs, task_index) -> actions`` taking ``obs`` of shape
``(B, obs_dim)`` (float32) and ``task_index`` of shape ``(B,)`` (int64, an index into
``Evaluator.tasks``), returning actions of shape ``(B, 4)`` in ``[-1, 1]``.

Which layouts an episode plays: given ``layouts`` (the held-out layouts of
:mod:`legion.tasks.layouts`), one episode per layout vector; otherwise ``episodes`` episodes
of the training layout (``fixed``) or of seeded random layouts (``random``).

A policy that samples (LEGION's z in ``sample`` mode) asks :meth:`Evaluator.run` for
``noise_dim`` standard-normal numbers per row and step: ``policy(obs, task_index, noise)``.
The noise of an episode comes from a generator seeded by the episode's task, its layout
index and ``noise_seed`` alone, so two agents evaluated on the same layouts see the same
draws (common random numbers) and a round is repeatable.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from legion.errors import LegionError
from legion.tasks.catalogue import Catalogue, load_catalogue
from legion.tasks.env import DEFAULT_EPISODE_STEPS, TaskEnv

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: Offset between a run's seed and its evaluation seed, so that evaluation layouts (in
#: ``random`` mode) are never the training layouts.
EVAL_SEED_OFFSET = 1_000_003
#: Last word of the seed sequence of an evaluation episode's policy noise ("NOIS").
NOISE_SALT = 0x4E4F4953


@dataclass
class EvalResult:
    """Per-task outcome of one evaluation round."""

    tasks: tuple[str, ...]
    successes: np.ndarray  # (n_tasks, episodes) bool: episode succeeded at some step
    returns: np.ndarray  # (n_tasks, episodes) float: undiscounted episode return
    lengths: np.ndarray  # (n_tasks, episodes) int: steps taken
    env_steps: int
    seconds: float
    discounted: np.ndarray | None = None
    """(n_tasks, episodes): Σ_t γ^t r_t, with the evaluator's ``discount`` γ (else None)."""
    first_obs: np.ndarray | None = None
    """(n_tasks, episodes, obs_dim): each episode's first and last observation (with a
    ``discount``)."""
    last_obs: np.ndarray | None = None

    @property
    def success_rate(self) -> dict[str, float]:
        return {t: float(s) for t, s in zip(self.tasks, self.successes.mean(axis=1))}

    @property
    def mean_success(self) -> float:
        return float(self.successes.mean())


class Evaluator:
    """Runs every task's evaluation episodes with one batched policy call per step.

    With ``layouts`` (task name -> ``(n, d)`` layout vectors, the same ``n`` for every task),
    episode ``k`` of a task plays its ``k``-th layout in every round. Without, each task runs
    ``episodes`` episodes: in ``random`` layout mode episode ``k`` uses the layout of seed
    ``seed + EVAL_SEED_OFFSET + k``; in ``fixed`` mode every episode uses the task's fixed
    layout for ``seed`` (the one training sees).
    """

    def __init__(
        self,
        tasks: Sequence[str],
        *,
        episodes: int = 10,
        layouts: Mapping[str, np.ndarray] | None = None,
        obs_layout: str = "paper12",
        layout_mode: str = "random",
        seed: int = 0,
        noise_seed: int | None = None,
        max_episode_steps: int = DEFAULT_EPISODE_STEPS,
        stop_on_success: bool = True,
        discount: float | None = None,
        catalogue: Catalogue | None = None,
    ) -> None:
        """``discount``: also record each episode's discounted return and its first and last
        observations (for comparing a critic's values with the returns it predicts)."""
        cat = catalogue or load_catalogue()
        self.tasks = tuple(cat.get(t).name for t in tasks)
        self.layouts: dict[str, np.ndarray] | None = None
        if layouts is not None:
            self.layouts = {cat.get(t).name: np.asarray(v, np.float64) for t, v in layouts.items()}
            missing = [t for t in self.tasks if t not in self.layouts]
            sizes = {len(self.layouts[t]) for t in self.tasks if t in self.layouts}
            if missing or len(sizes) != 1:
                raise LegionError(
                    "evaluation layouts must give every task the same number of layouts"
                    + (f"; missing: {', '.join(missing)}" if missing else f"; got {sorted(sizes)}")
                )
            episodes = sizes.pop()
        if episodes < 1:
            raise LegionError(f"evaluation episodes must be >= 1, got {episodes}")
        self.episodes = int(episodes)
        self.layout_mode = layout_mode
        self.seed = int(seed)
        self.eval_seed = self.seed + EVAL_SEED_OFFSET
        self.noise_seed = self.eval_seed if noise_seed is None else int(noise_seed)
        self.max_episode_steps = int(max_episode_steps)
        self.stop_on_success = stop_on_success
        self.discount = discount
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

    def _reset(self, i: int) -> np.ndarray:
        env, k = self.envs[i], i % self.episodes
        if self.layouts is not None:
            obs, _ = env.reset(options={"layout": self.layouts[env.task][k]})
        elif self.layout_mode == "random":
            obs, _ = env.reset(seed=self.eval_seed + k)
        else:
            obs, _ = env.reset()
        return obs

    def episode_noise(self) -> list[np.random.Generator]:
        """One generator per episode, seeded by (``noise_seed``, task, layout index)."""
        return [
            np.random.default_rng(
                [
                    self.noise_seed & 0xFFFFFFFF,
                    zlib.crc32(env.task.encode()),
                    i % self.episodes,
                    NOISE_SALT,
                ]
            )
            for i, env in enumerate(self.envs)
        ]

    def run(self, policy: Callable[..., np.ndarray], noise_dim: int = 0) -> EvalResult:
        """One round: every episode to its end (success or time-out). With ``noise_dim`` the
        policy is called as ``policy(obs, task_index, noise)`` (see the module doc)."""
        t0 = time.perf_counter()
        n = len(self.envs)
        obs = np.empty((n, self.obs_dim), dtype=np.float32)
        for i in range(n):
            obs[i] = self._reset(i)
        rngs = self.episode_noise() if noise_dim > 0 else None
        first = obs.copy()
        success = np.zeros(n, dtype=bool)
        returns = np.zeros(n)
        discounted = np.zeros(n)
        lengths = np.zeros(n, dtype=np.int64)
        active = np.arange(n)
        env_steps = 0
        for _ in range(self.max_episode_steps):
            if active.size == 0:
                break
            if rngs is None:
                actions = np.asarray(policy(obs[active], self.task_index[active]))
            else:
                noise = np.stack([rngs[i].standard_normal(noise_dim) for i in active])
                actions = np.asarray(
                    policy(obs[active], self.task_index[active], noise.astype(np.float32))
                )
            if actions.shape != (active.size, 4):
                raise LegionError(
                    f"policy returned actions of shape {actions.shape}, expected ({active.size}, 4)"
                )
            keep = np.ones(active.size, dtype=bool)
            for j, i in enumerate(active):
                o, r, _, trunc, info = self.envs[i].step(actions[j])
                obs[i] = o
                returns[i] += r
                if self.discount is not None:
                    discounted[i] += self.discount ** lengths[i] * r
                lengths[i] += 1
                if info["success"]:
                    success[i] = True
                if trunc or (self.stop_on_success and success[i]):
                    keep[j] = False
            env_steps += active.size
            active = active[keep]
        shape = (len(self.tasks), self.episodes)
        extra = {}
        if self.discount is not None:
            extra = dict(
                discounted=discounted.reshape(shape),
                first_obs=first.reshape(*shape, -1),
                last_obs=obs.reshape(*shape, -1),
            )
        return EvalResult(
            tasks=self.tasks,
            successes=success.reshape(shape),
            returns=returns.reshape(shape),
            lengths=lengths.reshape(shape),
            env_steps=env_steps,
            seconds=time.perf_counter() - t0,
            **extra,
        )

    def close(self) -> None:
        for env in self.envs:
            env.close()
