"""``legion train``: lifelong runs from presets and overrides; resume."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: Keys that may differ between a run and its resumption (they do not change results).
RESUME_FREE_KEYS = {"progress", "threads", "tensorboard", "device"}


#: Placeholder in the epilog, replaced by the agent list only when the help is printed
#: (listing the agents imports torch, which ``legion --help`` should not pay for).
AGENTS_MARK = "@AGENTS@"


def _agents_help() -> str:
    """Every agent with its one-line description, lifelong agents first, then multi-task."""
    from legion.agents import METHODS
    from legion.train.lifelong import agents_for_mode

    heads = {
        "lifelong": "lifelong (tasks one after another; --agent NAME):",
        "multitask": "multi-task (all tasks at once; --mode multitask --agent NAME):",
    }
    lines = []
    for mode, head in heads.items():
        lines.append(head)
        lines += [f"  {name:<16}{METHODS[name].help}" for name in agents_for_mode(mode)]
    return "\n".join(lines)


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    def add_text(self, text: str | None) -> None:
        if text and AGENTS_MARK in text:
            text = text.replace(AGENTS_MARK, _agents_help())
        super().add_text(text)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a lifelong or multi-task run (or resume one)",
        description="Train an agent on a task stream, one task after another (lifelong) or "
        "all tasks at once (--mode multitask); every run writes a self-describing folder "
        "(config, logs, curves, success matrix, metrics, checkpoints, report).",
        epilog=f"agents (--agent NAME or agent=NAME):\n{AGENTS_MARK}\n\n"
        "overrides are key=value pairs, e.g. steps_per_task=20000 sac.batch_size=256 "
        "replay.policy=fifo; `legion train --help-config` lists every key.\n\n"
        "learner recipes (recipe=NAME, applied before the other overrides): plain (default), "
        "layernorm, simba, crossq, utd2-resets; docs/training.md, 'Recipes'.",
        formatter_class=_HelpFormatter,
    )
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    p.add_argument(
        "--preset", default="quick", help="paper, quick (default), cpu, table-stream or smoke"
    )
    p.add_argument("--agent", help="continual-learning method (see --list-agents)")
    p.add_argument(
        "--mode",
        choices=["lifelong", "multitask"],
        help="lifelong (default: tasks one after another) or multitask (all tasks at once)",
    )
    p.add_argument(
        "--out",
        help="run folder to create (default: runs/PRESET-AGENT-seedN; multi-task: "
        "runs/PRESET-mt-AGENT-seedN)",
    )
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR")
    p.add_argument("--seed", type=int, help="shorthand for seed=N")
    p.add_argument("--help-config", action="store_true", help="list every config key")
    p.add_argument("--list-agents", action="store_true", help="list the available agents")
    p.add_argument("--print-config", action="store_true", help="print the config and exit")
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    from legion.errors import LegionError
    from legion.train.config import PRESET_HELP, TrainConfig, all_keys, resolve_config

    if args.list_agents:
        print(_agents_help())
        return 0
    if args.help_config:
        keys = all_keys()
        width = max(map(len, keys)) + 2
        for key, (typ, doc) in keys.items():
            name = getattr(typ, "__name__", str(typ))
            print(f"{key:<{width}}{name:<14}{doc}")
        print("\npresets: " + "; ".join(f"{k}: {v}" for k, v in PRESET_HELP.items()))
        return 0
    overrides = list(args.overrides)
    if args.agent:
        overrides.append(f"agent={args.agent}")
    if args.mode:
        overrides.append(f"mode={args.mode}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")

    from legion.train.lifelong import make_learner

    if args.resume:
        from legion.train.rundir import read_run_config

        run_dir = Path(args.resume)
        cfg, _, _ = read_run_config(run_dir)
        if overrides:
            from legion.train.config import apply_overrides

            # compared with the loaded config, whose keys added since the run was written
            # hold their defaults
            have = cfg.to_dict()
            wanted = apply_overrides(have, overrides)
            conflicts = [
                k
                for k in all_keys()
                if k not in RESUME_FREE_KEYS and _get(wanted, k) != _get(have, k)
            ]
            if conflicts:
                raise LegionError(
                    f"cannot resume {run_dir} with different settings: "
                    + ", ".join(
                        f"{k} is {_get(have, k)!r}, asked {_get(wanted, k)!r}" for k in conflicts
                    )
                    + "; nothing was changed"
                )
            cfg = TrainConfig.from_dict(wanted)
        learner = make_learner(cfg, run_dir, resume=True)
    else:
        cfg = resolve_config(args.preset, overrides)
        if args.print_config:
            print(json.dumps(cfg.to_dict(), indent=2))
            return 0
        mode = "-mt" if cfg.mode == "multitask" else ""
        out = Path(args.out or f"runs/{args.preset}{mode}-{cfg.agent}-seed{cfg.seed}")
        learner = make_learner(cfg, out)
    from legion.train.lifelong import TrainingStopped

    try:
        summary = learner.train()
    except TrainingStopped as stop:
        print(
            f"legion: {stop}; continue with: legion train --resume {learner.run.path}",
            file=sys.stderr,
        )
        return 128 + stop.signum
    _print_summary(learner.run.path, summary)
    if not args.resume:
        _print_next(args.preset, learner.run.path)
    return 0


def _print_next(preset: str, run: Path) -> None:
    """The preset's follow-up command (e.g. ``legion compose`` for ``table-stream``)."""
    from legion.train.config import PRESET_NEXT

    if preset in PRESET_NEXT:
        print("next: " + PRESET_NEXT[preset].format(run=run))


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d.get(part, {}) if isinstance(d, dict) else {}
    return d


def _print_summary(path: Path, summary: dict) -> None:
    print((path / "report.md").read_text())
    m = summary["metrics"]
    rate = m.get("env_steps_per_s")
    print(f"run folder: {path}" + (f"  ({rate:.0f} env steps/s)" if rate else ""))
