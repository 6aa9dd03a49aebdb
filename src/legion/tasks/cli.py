"""``legion tasks`` and ``legion check-env``."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tasks",
        help="list the task catalogue or a stream with its descriptions",
        description="Print the task catalogue, or the tasks of a stream, with descriptions.",
    )
    p.add_argument(
        "--stream",
        help="a named stream (easy-to-hard, reverse, random, few-shot), a comma-separated "
        "list of tasks, or a TOML/YAML stream file",
    )
    p.add_argument("--steps-per-task", type=int, default=1_000_000, help="env steps per task")
    p.add_argument("--loops", type=int, default=None, help="repetitions of the stream")
    p.add_argument("--seed", type=int, default=0, help="seed of the `random` ordering")
    p.add_argument("--catalogue", help="a TOML/YAML file of extra tasks and descriptions")
    p.add_argument("--format", choices=("table", "json"), default="table")
    p.set_defaults(func=cmd_tasks)

    c = sub.add_parser(
        "check-env",
        help="run Meta-World's scripted expert on a task through LEGION's wrapper",
        description="Run Meta-World's scripted expert policy through LEGION's environment "
        "wrapper and print success and steps/s: a check that MuJoCo, Meta-World and the "
        "wrapper work on this machine.",
    )
    c.add_argument("task", help="task name, with or without -v3")
    c.add_argument("--episodes", type=int, default=10)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--layout-mode", default="random", help="random or fixed")
    c.add_argument("--catalogue", help="a TOML/YAML file of extra tasks and descriptions")
    c.set_defaults(func=cmd_check_env)


def cmd_tasks(args: argparse.Namespace) -> int:
    from legion.tasks.catalogue import load_catalogue
    from legion.tasks.streams import parse_stream

    cat = load_catalogue(args.catalogue)
    if args.stream:
        stream = parse_stream(
            args.stream,
            steps_per_task=args.steps_per_task,
            loops=args.loops,
            seed=args.seed,
            catalogue=cat,
        )
        specs = [cat.get(t) for t in stream.unique_tasks]
        if args.format == "json":
            out = stream.to_dict() | {"descriptions": {s.name: list(s.descriptions) for s in specs}}
            print(json.dumps(out, indent=2))
            return 0
        print(stream.describe())
        print()
        _print_specs(specs, numbered=True)
        return 0
    specs = list(cat)
    if args.format == "json":
        print(
            json.dumps({"paper": list(cat.paper), "tasks": [s.to_dict() for s in specs]}, indent=2)
        )
        return 0
    print(f"{len(specs)} tasks ({len(cat.paper)} from the paper, marked *)\n")
    _print_specs(specs, paper=set(cat.paper))
    return 0


def _print_specs(specs, numbered: bool = False, paper: set[str] | None = None) -> None:
    width = max(len(s.name) for s in specs) + 2
    for i, s in enumerate(specs, 1):
        mark = f"{i:>2}. " if numbered else ("* " if paper and s.name in paper else "  ")
        print(f"{mark}{s.name:<{width}}{s.descriptions[0]}")
        for d in s.descriptions[1:]:
            print(f"{' ' * len(mark)}{'':<{width}}{d}")


def cmd_check_env(args: argparse.Namespace) -> int:
    import time
    import warnings

    import numpy as np

    from legion.errors import LegionError
    from legion.tasks.catalogue import load_catalogue
    from legion.tasks.env import TaskEnv, expert_policy

    if args.episodes < 1:
        raise LegionError(f"--episodes must be >= 1, got {args.episodes}")
    cat = load_catalogue(args.catalogue)
    spec = cat.get(args.task)
    env = TaskEnv(spec, obs_layout="full39", layout_mode=args.layout_mode, seed=args.seed)
    policy = expert_policy(spec)
    wins, steps = [], 0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for _ in range(args.episodes):
            obs, _ = env.reset()
            info, trunc, length = {}, False, 0
            while not (trunc or info.get("success")):
                obs, _, _, trunc, info = env.step(policy.get_action(obs))
                length += 1
            steps += length
            wins.append(info["episode_success"])
            outcome = "success" if wins[-1] else "failure"
            print(f"  episode {len(wins):>3}: {outcome} at step {length}")
    dt = time.perf_counter() - t0
    rate = float(np.mean(wins))
    print(
        f"{spec.name} ({spec.env_id}): expert success {rate:.2f} over {args.episodes} episodes, "
        f"{steps / dt:,.0f} env steps/s"
    )
    return 0
