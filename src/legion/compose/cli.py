"""``legion compose``: long-horizon commands — plans from language, executed in one scene."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compose",
        help="turn a command ('clean the table') into subtasks and run them in one scene",
        description="Match a command to a plan of the plan library (paraphrases included), "
        "order its subtasks, and run them one after another in one simulated scene with a "
        "policy; or list plans and scenes.",
    )
    p.add_argument("command", nargs="?", help="what to do, e.g. 'clean the table'")
    p.add_argument(
        "--order",
        default="given",
        help="'given' (the plan's order), 'random' (any order its constraints allow; "
        "strict plans refuse), or a comma-separated list of step ids",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the layout and random order")
    p.add_argument(
        "--policy",
        default="expert",
        help="'expert' (Meta-World's scripted experts), a trained agent's run folder, or "
        "package.module:factory",
    )
    p.add_argument(
        "--mode",
        default="sample",
        choices=("sample", "mean", "recall"),
        help="how a trained agent forms z: sampled, posterior mean, or recalled from its "
        "knowledge component",
    )
    p.add_argument("--plans", help="a YAML file of extra plans")
    p.add_argument("--scenes", help="a YAML file of extra scenes")
    p.add_argument("--encoder", default="minilm", help="sentence encoder for plan matching")
    p.add_argument("--plan-only", action="store_true", help="print the plan, do not run it")
    p.add_argument("--format", choices=("table", "json"), default="table")
    p.add_argument("--out", help="run folder for record.json, timeline.png and the video")
    p.add_argument(
        "--video",
        nargs="?",
        const="video.gif",
        help="render a video (default name video.gif in the run folder; .mp4 needs imageio-ffmpeg)",
    )
    p.add_argument("--no-timeline", action="store_true", help="do not plot the timeline")
    p.add_argument("--max-steps", type=int, default=150, help="step limit of one subtask")
    p.add_argument(
        "--orders",
        type=int,
        default=1,
        metavar="N",
        help="run the command N times, repetition i with seed SEED+i (its layout and, with "
        "--order random, its order); writes per-subtask and whole-command success",
    )
    p.add_argument(
        "--with-expert",
        action="store_true",
        help="also run the scripted experts on the same seeds and orders (the upper bound) "
        "and put them beside the policy in the summary",
    )
    p.add_argument(
        "--experts-for",
        default="",
        metavar="TASKS",
        help="comma-separated subtasks (e.g. push,drawer-open) that Meta-World's scripted "
        "experts do instead of the policy: a command measured with an agent that learned "
        "only some of its subtasks",
    )
    p.add_argument("--list", action="store_true", help="list the plans")
    p.add_argument("--list-scenes", action="store_true", help="list scenes and their subtasks")
    p.add_argument(
        "--check-scenes", action="store_true", help="run the physics checks of every scene"
    )
    p.add_argument(
        "--build-plan-cache",
        action="store_true",
        help="re-embed the built-in plan phrases into the package's cache",
    )
    p.set_defaults(func=cmd_compose)


def _note(args: argparse.Namespace, text: str) -> None:
    print(text, file=sys.stderr if args.format == "json" else sys.stdout)


def cmd_compose(args: argparse.Namespace) -> int:
    from legion.compose.scenes import load_scenes
    from legion.errors import LegionError

    scenes = load_scenes(args.scenes)
    if args.build_plan_cache:
        return _build_cache()
    if args.list_scenes:
        return _list_scenes(args, scenes)
    if args.check_scenes:
        return _check_scenes(args, scenes)
    from legion.compose.plans import load_plans

    library = load_plans(args.plans, encoder=args.encoder)
    if args.list:
        return _list_plans(args, library)
    if not args.command:
        raise LegionError(
            "say what to do, e.g. legion compose 'clean the table' (--list shows the plans)"
        )
    match = library.match(args.command)
    plan = match.plan
    order = args.order if args.order in ("given", "random") else _ids(args.order)
    steps = plan.ordered(order, seed=args.seed)
    planned = {
        "command": args.command,
        "plan": plan.name,
        "matched_phrase": match.phrase,
        "similarity": round(match.similarity, 4),
        "scene": plan.scene,
        "order": args.order,
        "strict": plan.strict,
        "seed": args.seed,
        "subtasks": [
            {
                "index": i,
                "id": s.id,
                "task": f"{plan.scene}/{s.task}",
                "instruction": plan.instruction(s),
            }
            for i, s in enumerate(steps)
        ],
    }
    if args.plan_only:
        if args.format == "json":
            print(json.dumps(planned, indent=2))
        else:
            _print_plan(planned)
        return 0
    if args.orders < 1:
        raise LegionError(f"--orders must be at least 1, got {args.orders}")
    _check_experts_for(args, plan)
    if args.orders > 1 or args.with_expert:
        return _execute_orders(args, plan, order)
    return _execute(args, plan, steps, planned)


def _ids(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def _check_experts_for(args: argparse.Namespace, plan) -> None:
    """``--experts-for`` names subtasks of this plan, for a policy other than the experts."""
    from legion.errors import LegionError

    names = _ids(args.experts_for)
    if not names:
        return
    if args.policy == "expert":
        raise LegionError(
            "--experts-for hands subtasks from a trained policy to the experts; "
            "with --policy expert they already do every subtask"
        )
    tasks = [s.task for s in plan.steps]
    unknown = [n for n in names if n.split("/", 1)[-1] not in tasks]
    if unknown:
        raise LegionError(
            f"--experts-for: {', '.join(unknown)} not a subtask of plan {plan.name}; "
            f"its subtasks: {', '.join(tasks)}"
        )


def _print_plan(planned: dict) -> None:
    how = "exact" if planned["similarity"] == 1.0 else f"similarity {planned['similarity']:.2f}"
    print(
        f"{planned['command']!r} -> plan {planned['plan']} "
        f"(matched {planned['matched_phrase']!r}, {how})"
    )
    strict = ", strict" if planned["strict"] else ""
    print(f"scene {planned['scene']}, order {planned['order']}{strict}, seed {planned['seed']}")
    width = max(len(s["task"]) for s in planned["subtasks"]) + 2
    for s in planned["subtasks"]:
        print(f"{s['index'] + 1:>2}. {s['task']:<{width}}{s['instruction']}")


def _out_dir(args: argparse.Namespace, plan) -> Path:
    """``--out``, else ``RUN_DIR/compose/STAMP-PLAN`` for a run folder, else
    ``runs/compose/STAMP-PLAN``."""
    import time

    if args.out:
        return Path(args.out)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    policy_dir = Path(args.policy)
    base = policy_dir / "compose" if policy_dir.is_dir() else Path("runs") / "compose"
    return base / f"{stamp}-{plan.name}"


def _timeline(args: argparse.Namespace, record, out: Path) -> None:
    from legion.compose.render import plot_timeline
    from legion.errors import LegionError

    if args.no_timeline:
        return
    try:
        record.files["timeline"] = str(plot_timeline(record, out / "timeline.png"))
    except LegionError as err:
        _note(args, f"legion: timeline skipped: {err}")


def _execute(args: argparse.Namespace, plan, steps, planned: dict) -> int:
    from legion.compose.executor import Executor, write_record
    from legion.compose.measure import instruction_embeddings
    from legion.compose.policies import load_policy
    from legion.compose.render import RenderUnavailable, VideoRecorder

    policy = load_policy(args.policy, mode=args.mode, experts_for=_ids(args.experts_for))
    out = _out_dir(args, plan)
    recorder = None
    if args.video:
        video = Path(args.video)
        recorder = VideoRecorder(video if video.is_absolute() else out / video)
    tasks = [s.task for s in steps]
    executor = Executor(
        plan.scene, tasks, policy, seed=args.seed, max_steps=args.max_steps, recorder=recorder
    )
    pairs = [(s.task, plan.instruction(s)) for s in steps]
    embeddings = instruction_embeddings(policy, pairs, args.encoder)
    if recorder is not None:
        try:
            recorder.open(executor.session.model)
        except RenderUnavailable as err:
            _note(args, f"legion: video skipped: {err}")
            executor.recorder = recorder = None
    record = executor.run(pairs, command=args.command, plan=plan.name, embeddings=embeddings)
    if recorder is not None:
        path = recorder.close()
        if path is not None:
            record.files["video"] = str(path)
    _timeline(args, record, out)
    write_record(record, out)
    if args.format == "json":
        print(json.dumps(record.to_dict(), indent=2))
    else:
        _print_record(record, planned)
    return 0 if record.success else 1


def _execute_orders(args: argparse.Namespace, plan, order: str | list[str]) -> int:
    """The command ``--orders`` times (repetition i with seed ``--seed + i``), by the policy
    and, with ``--with-expert``, by the scripted experts on the same seeds and orders; the
    per-order records and the summary go to the run folder."""
    from legion.compose.measure import markdown_table, write_summaries
    from legion.compose.policies import ExpertPolicy, load_policy
    from legion.errors import LegionError

    if args.video:
        raise LegionError("--video records one command; leave out --orders and --with-expert")
    seeds = [args.seed + i for i in range(args.orders)]
    runs = [plan.ordered(order, seed=seed) for seed in seeds]
    out = _out_dir(args, plan)
    experts_for = _ids(args.experts_for)
    policies = [("orders", load_policy(args.policy, mode=args.mode, experts_for=experts_for))]
    if args.with_expert and args.policy != "expert":
        policies.append(("expert-orders", ExpertPolicy()))
    summaries = [
        _measure(args, plan, policy, seeds, runs, out / folder) for folder, policy in policies
    ]
    files = write_summaries(summaries, out)
    if args.format == "json":
        print(json.dumps({"policies": [s.to_dict() for s in summaries]}, indent=2))
    else:
        print()
        print(markdown_table(summaries), end="")
        for name, path in files.items():
            print(f"summary ({name}): {path}")
    return 0 if summaries[0].command_successes == summaries[0].commands else 1


def _measure(args: argparse.Namespace, plan, policy, seeds: list[int], runs: list, out: Path):
    """One policy over every repetition: ``out/NN/record.json`` each, and their summary."""
    from legion.compose.measure import measure_orders

    def on_record(i: int, record, folder: Path, ids: list[str]) -> None:
        _timeline(args, record, folder)
        _note(args, _order_line(i, record, ids))

    return measure_orders(
        plan,
        policy,
        seeds,
        runs,
        out,
        command=args.command,
        max_steps=args.max_steps,
        encoder=args.encoder,
        on_record=on_record,
    )


def _order_line(i: int, record, ids: list[str]) -> str:
    """One line per repetition: its seed, order and outcome."""
    done = sum(s.success for s in record.subtasks)
    verdict = "SUCCESS" if record.success else "FAILURE"
    return (
        f"{i:>2}. {record.policy}, seed {record.seed}: {' -> '.join(ids)}: {verdict}, "
        f"{done}/{len(record.subtasks)} subtasks, end state "
        f"{'ok' if record.end_state_ok else 'failed'}"
    )


def _print_record(record, planned: dict) -> None:
    print(
        f"{planned['command']!r} -> plan {record.plan} on scene {record.scene} "
        f"(policy {record.policy}, seed {record.seed})"
    )
    width = max(len(s.task) for s in record.subtasks) + 2
    for s in record.subtasks:
        result = f"success at step {s.success_step}" if s.success else f"failed ({s.steps} steps)"
        end = {None: "superseded", True: "end ok", False: "END FAILED"}[s.end_state]
        home = f"home in {s.return_steps}" if s.returned_home else "NOT HOME"
        k = "" if s.knowledge_component is None else f", component {s.knowledge_component}"
        k += ", by the expert" if s.by_expert else ""
        note = f" ({s.note})" if s.note else ""
        print(f"{s.index + 1:>2}. {s.task:<{width}}{result}, {home}, {end}{k}{note}")
    done = sum(s.success for s in record.subtasks)
    verdict = "SUCCESS" if record.success else "FAILURE"
    print(
        f"{verdict}: {done}/{len(record.subtasks)} subtasks, end state "
        f"{'ok' if record.end_state_ok else 'failed'}, {record.env_steps} env steps, "
        f"{record.seconds:.1f} s"
    )
    for name, path in record.files.items():
        print(f"{name}: {path}")


def _list_plans(args: argparse.Namespace, library) -> int:
    if args.format == "json":
        print(json.dumps([p.to_dict() for p in library.plans.values()], indent=2))
        return 0
    for plan in library.plans.values():
        order = "strict order" if plan.strict else "any order"
        print(f"{plan.name} (scene {plan.scene}, {order})")
        if plan.description:
            print(f"  {plan.description}")
        print(f"  phrases: {'; '.join(plan.phrases)}")
        for i, s in enumerate(plan.steps, 1):
            after = f" (after {', '.join(s.after)})" if s.after else ""
            print(f"  {i:>2}. {s.task}{after}")
    return 0


def _list_scenes(args: argparse.Namespace, scenes) -> int:
    from legion.compose.subtasks import scene_subtasks

    if args.format == "json":
        out = {
            name: scene.to_dict() | {"subtasks": list(scene_subtasks(scene))}
            for name, scene in scenes.items()
        }
        print(json.dumps(out, indent=2))
        return 0
    for name, scene in scenes.items():
        print(f"{name}: {scene.description}")
        print(f"  home {list(scene.home)}")
        for o in scene.objects:
            state = f", starts {o.start_state}" if o.start_state else ""
            print(f"  {o.kind:<15} at {list(o.pos)} ± {list(o.jitter)}{state}")
        for g in scene.goals:
            print(f"  goal of {g.task:<7} at {list(g.pos)} ± {list(g.jitter)}")
        print(f"  subtasks: {', '.join(f'{name}/{t}' for t in scene_subtasks(scene))}")
    return 0


def _check_scenes(args: argparse.Namespace, scenes) -> int:
    from legion.compose.physics import check_scene

    reports = [check_scene(scene) for scene in scenes.values()]
    if args.format == "json":
        out = [
            {"scene": r.scene, "layouts": r.layouts, "states": r.states, "problems": r.problems}
            for r in reports
        ]
        print(json.dumps(out, indent=2))
    else:
        for r in reports:
            print(
                f"{r.scene}: {'ok' if r.ok else 'FAILED'} ({r.layouts} layouts in "
                f"{len(r.states)} start state{'s' if len(r.states) != 1 else ''}: "
                f"{'; '.join(r.states)})"
            )
            for problem in r.problems:
                print(f"  {problem}")
    return 0 if all(r.ok for r in reports) else 1


def _build_cache() -> int:
    from legion.compose.plans import build_phrase_cache, default_phrase_cache_path

    cache = build_phrase_cache()
    path = default_phrase_cache_path()
    cache.save(path)
    print(f"wrote {len(cache.vectors)} phrase embeddings ({cache.model}) to {path}")
    return 0
