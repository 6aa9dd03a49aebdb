"""``legion reproduce NAME [--scale cpu|paper] [--plan | --dry-run | --build-only | --gather]``."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from legion.sweep.cli import add_backend_arguments

    p = sub.add_parser(
        "reproduce",
        help="run one of the paper's experiments (a sweep) and build its tables and report",
        description="Run the experiment's sweep at the chosen scale (finished trials are "
        "skipped, interrupted ones resume), copy its summaries to results/reproduce/NAME-SCALE "
        "and build docs/results/NAME/ from them. --plan prints the CPU-hours first; "
        "--build-only rebuilds the report from committed summaries without training.",
    )
    p.add_argument(
        "name",
        nargs="?",
        help="main, orders, fewshot, loop-twice, ablations, remedies, multitask, long-horizon",
    )
    p.add_argument("--scale", choices=["cpu", "paper"], default="cpu")
    p.add_argument("--list", action="store_true", help="list the experiments")
    p.add_argument(
        "--overview",
        action="store_true",
        help="rewrite the opening table of docs/results.md from docs/results/*/headline.json",
    )
    p.add_argument("--plan", action="store_true", help="print every trial's cost, run nothing")
    p.add_argument("--dry-run", action="store_true", help="print the trials' commands")
    p.add_argument("--build-only", action="store_true", help="only rebuild the report")
    p.add_argument(
        "--gather",
        action="store_true",
        help="run nothing: gather the trials of the sweep folder (and of the sweeps it shares "
        "cells with) that have finished so far into the results folder, then build the report",
    )
    p.add_argument("--out", help="the sweep folder (default runs/reproduce/NAME-SCALE)")
    p.add_argument("--results", help="the summaries' folder (default results/reproduce/NAME-SCALE)")
    p.add_argument("--docs", help="the report's folder (default docs/results/NAME[-paper])")
    p.add_argument(
        "--page", default="docs/results.md", help="the results page whose opening table to update"
    )
    add_backend_arguments(p)
    p.set_defaults(func=_reproduce)


def _reproduce(args: argparse.Namespace) -> int:
    from legion.errors import LegionError
    from legion.reproduce.build import build, copy_results, lender_results, measure_after, plan
    from legion.reproduce.experiments import EXPERIMENTS, get_experiment
    from legion.sweep.cli import backend_from_args
    from legion.sweep.live import LiveLog
    from legion.sweep.run import run_sweep
    from legion.sweep.spec import parse_only, select
    from legion.sweep.trials import trial_argv

    if args.overview:
        from legion.reproduce.overview import update_page

        changed = update_page(Path(args.page), Path("docs/results"))
        print(f"{args.page}: {'rewritten' if changed else 'up to date'}")
        return 0
    if args.list or not args.name:
        for e in EXPERIMENTS.values():
            print(f"{e.name:<11} {e.title}: {e.paper}")
        return 0
    exp = get_experiment(args.name)
    spec = exp.spec(args.scale)
    tag = f"{exp.name}-{args.scale}"
    root = Path(args.out or f"runs/reproduce/{tag}")
    results = Path(args.results or f"results/reproduce/{tag}")
    docs = Path(args.docs or f"docs/results/{exp.name}" + ("" if args.scale == "cpu" else "-paper"))
    command = f"legion reproduce {exp.name} --scale {args.scale} --build-only"
    only = parse_only(args.only)
    if args.plan:
        rows, total = plan(exp, args.scale, ["results"], only)
        width = max(len(r[0]) for r in rows)
        print(f"{'trial':<{width}}  {'env steps':>12}  {'s/step':>12}  CPU-h")
        for r in rows:
            print(f"{r[0]:<{width}}  {r[1]:>12}  {r[2]:>12}  {r[3]}")
        print(total)
        if note := exp.budget(args.scale):
            print(note)
        return 0
    # the cells it shares with other experiments run in the lenders' sweeps (Borrow)
    parts = []
    for part, part_only in exp.parts(args.scale, only):
        if part is exp:
            select(spec.trials(root), part_only)  # a bad --only fails before any run
            parts.append((exp, root, results, part_only))
        else:
            part_root = root.parent / f"{part.name}-{args.scale}"
            part_results = lender_results(results, part.name, args.scale)
            parts.append((part, part_root, part_results, part_only))
    if args.dry_run:
        for part, part_root, _, part_only in parts:
            part_spec = part.spec(args.scale)
            for trial in select(part_spec.trials(part_root), part_only):
                print(" ".join(["legion", *trial_argv(part_spec, trial)[3:]]))
        return 0
    if args.gather:
        from legion.sweep.run import gather

        for part, part_root, part_results, _ in parts:
            part_spec = part.spec(args.scale)
            if (part_root / "spec.yaml").is_file():
                gather(part_spec, part_root, part_spec.trials(part_root))
                copy_results(part_root / "results", part_results)
                print(f"gathered {part_root} into {part_results}")
    elif not args.build_only:
        live = LiveLog()
        failed = False
        for part, part_root, part_results, part_only in parts:
            if part is not exp:
                live.line(f"{part.name}'s trials that {exp.name} shares, in {part_root}")
            backend = backend_from_args(args, part_root)
            outcome = run_sweep(
                part.spec(args.scale),
                part_root,
                backend,
                live.line,
                table=live.table,
                only=part_only,
            )
            measure_after(part, args.scale, part_root, live.line)
            copy_results(part_root / "results", part_results)
            failed |= not all(c == 0 for c in outcome["codes"].values())
        if failed:
            print("some trials failed; the report is built from the finished ones")
    gathered = [results, *(lender_results(results, b.experiment, args.scale) for b in exp.borrows)]
    if not any((g / "index.json").is_file() for g in gathered):
        raise LegionError(
            f"{results}: no gathered summaries; run `legion reproduce {exp.name}` first"
        )
    written = build(exp, args.scale, results, docs, command)
    print(f"report: {written['html']}")
    if args.docs is None:
        from legion.reproduce.overview import update_page

        # the reports built before of experiments that borrow this one's trials read its
        # summaries too: rebuilt, so that none is left behind the summaries it reads
        for other in EXPERIMENTS.values():
            other_docs = docs.parent / (other.name + docs.name[len(exp.name) :])
            if other is exp or not other.reads(exp.name):
                continue
            if (other_docs / "report.md").is_file():
                other_results = lender_results(results, other.name, args.scale)
                other_command = f"legion reproduce {other.name} --scale {args.scale} --build-only"
                done = build(other, args.scale, other_results, other_docs, other_command)
                print(f"report: {done['html']} (it reads {exp.name}'s trials)")
        if update_page(Path(args.page), docs.parent):
            print(f"{args.page}: its opening table now includes {exp.name} ({args.scale})")
    return 0
