"""Environment throughput: raw Meta-World vs LEGION's wrapper vs the vectorised evaluator.

Prints a table (median over --repeats runs) and the command that reproduces it.

    python benchmarks/env_throughput.py [--episodes 40] [--repeats 3]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
import warnings

import numpy as np

from legion.tasks import Evaluator, TaskEnv, paper_tasks


def interleaved_rates(env: TaskEnv, actions: np.ndarray, episodes: int) -> tuple[float, float]:
    """Steps/s of Meta-World's own ``env.step`` and of the wrapper's, measured in alternating
    150-step episodes on the same environment and actions, so that drifts in machine load
    hit both alike."""
    mw, horizon = env.mw, env.max_episode_steps
    raw_t = wrap_t = 0.0
    for ep in range(episodes):
        acts = actions[(ep * horizon) % len(actions) :][:horizon]
        for use_wrapper in (ep % 2 == 0, ep % 2 == 1):
            if use_wrapper:
                env.reset()
                t0 = time.perf_counter()
                for a in acts:
                    env.step(a)
                wrap_t += time.perf_counter() - t0
            else:
                mw.reset()
                t0 = time.perf_counter()
                for a in acts:
                    mw.step(a)
                raw_t += time.perf_counter() - t0
    n = episodes * horizon
    return n / raw_t, n / wrap_t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40, help="150-step episodes per variant")
    ap.add_argument("--repeats", type=int, default=3, help="evaluator rounds")
    ap.add_argument("--eval-episodes", type=int, default=10, help="evaluator episodes per task")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    tasks = paper_tasks()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (args.episodes * 150, 4)).astype(np.float32)

    print(f"{'task':<22}{'raw steps/s':>14}{'wrapper steps/s':>18}{'overhead':>10}")
    raw_all, wrap_all = [], []
    for task in tasks:
        env = TaskEnv(task, obs_layout="paper12", seed=0)
        r, w = interleaved_rates(env, actions, args.episodes)
        raw_all.append(r)
        wrap_all.append(w)
        print(f"{task:<22}{r:>14,.0f}{w:>18,.0f}{(r / w - 1) * 100:>9.1f}%")
    # time-weighted overall: total steps over total seconds
    r_tot = len(tasks) / sum(1 / r for r in raw_all)
    w_tot = len(tasks) / sum(1 / w for w in wrap_all)
    print(
        f"{'all ten (harmonic)':<22}{r_tot:>14,.0f}{w_tot:>18,.0f}"
        f"{(r_tot / w_tot - 1) * 100:>9.1f}%"
    )

    t0 = time.perf_counter()
    ev = Evaluator(tasks, episodes=args.eval_episodes, seed=0)
    build = time.perf_counter() - t0
    policy_rng = np.random.default_rng(1)

    def random_policy(obs, task_index):
        return policy_rng.uniform(-1, 1, (len(obs), 4)).astype(np.float32)

    rounds = [ev.run(random_policy) for _ in range(args.repeats)]
    secs = statistics.median(r.seconds for r in rounds)
    n_eps = len(tasks) * args.eval_episodes
    steps = rounds[0].env_steps
    print()
    n_ep = args.eval_episodes
    print(f"vectorised evaluator, {len(tasks)} tasks x {n_ep} episodes, random policy")
    print(f"  {n_eps / secs:,.1f} episodes/s, {steps / secs:,.0f} env steps/s, {secs:.2f} s/round")
    print(f"  (building the {n_eps} environments once: {build:.1f} s)")
    print()
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}"
    )
    print("reproduce: python " + " ".join(sys.argv))


if __name__ == "__main__":
    main()
