"""Which learner recipe learns most per CPU-hour on random layouts? (How the CPU default is chosen.)

Trains each recipe (``legion.train.recipes``) on each task alone, with a new layout every
training episode (``layout_mode=random``) and evaluation on the 20 held-out layouts of every
run (``eval_protocol=heldout``, the same layouts for every recipe and seed), one process per
core at one thread each. Each cell is an ordinary run folder
``RUNS/RECIPE/TASK/seedS``: a finished one is read, not rerun; an interrupted one resumes
from its checkpoint (``legion train --resume``), so the screen can be stopped and started
again at any time and loses at most one checkpoint interval per running cell.

Then it gathers every finished cell into ``RESULTS`` (committed), keeping each cell's
``summary.json`` as ``RESULTS/cells/RECIPE/TASK/seedS.json``, so that a later screen (another
machine, a fresh clone) counts the cell as done without its run folder:

* ``curves.csv`` — recipe, task, seed, env step, held-out success, training seconds so far;
* ``summary.csv`` — per cell: final success, success at each evaluation step, first env
  step reaching ``--threshold``, one-thread training seconds per 1,000 env steps, and final
  held-out success per CPU-hour (training and evaluation seconds, one thread);
* ``screen.json`` — per recipe and task, mean with a 95 % bootstrap interval over seeds
  (``legion.metrics.statistics``), and the machine, commit and command;
* ``success.png`` — held-out success against env steps and against CPU time, per task.

    python benchmarks/recipe_screen.py --recipes plain layernorm simba crossq utd2-resets \\
        --tasks drawer-close handle-press reach --seeds 0 1 --steps 20000 \\
        [--runs runs/recipe-screen] [--results results/recipe-screen] [--jobs 2]
    python benchmarks/recipe_screen.py ... --gather-only   # the tables from finished cells
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from legion.train.provenance import cpu_model, git_state, now
from legion.train.recipes import RECIPES


def cell_dir(runs: Path, recipe: str, task: str, seed: int) -> Path:
    return runs / recipe / task / f"seed{seed}"


def command(args: argparse.Namespace, recipe: str, task: str, seed: int) -> list[str]:
    """The ``legion train`` command of one cell (or its resume)."""
    out = cell_dir(args.runs, recipe, task, seed)
    base = [sys.executable, "-m", "legion.cli", "train"]
    if (out / "checkpoints" / "LATEST").exists():
        return base + ["--resume", str(out)]
    return base + [
        "--preset",
        args.preset,
        "--agent",
        "sac",
        "--out",
        str(out),
        f"recipe={recipe}",
        f"stream={task}",
        f"seed={seed}",
        f"steps_per_task={args.steps}",
        f"eval_every={args.eval_every}",
        f"checkpoint_every={args.eval_every}",
        "layout_mode=random",
        "eval_protocol=heldout",
        "threads=1",
        "progress=false",
        "tensorboard=false",
        *args.overrides,
    ]


def kept(args: argparse.Namespace, recipe: str, task: str, seed: int) -> Path:
    """Where the gathered results keep a finished cell's summary (committed with them)."""
    return args.results / "cells" / recipe / task / f"seed{seed}.json"


def cell_summary(args: argparse.Namespace, cell: tuple[str, str, int]) -> Path | None:
    """The finished cell's summary: its run folder's, or the one kept in the results."""
    for path in (cell_dir(args.runs, *cell) / "summary.json", kept(args, *cell)):
        if path.is_file():
            return path
    return None


def run_cells(args: argparse.Namespace, cells: list[tuple[str, str, int]]) -> None:
    """Every unfinished cell, ``--jobs`` at a time; prints one line per start and end."""
    pending = [c for c in cells if cell_summary(args, c) is None]
    print(f"{len(cells) - len(pending)} of {len(cells)} cells finished; {len(pending)} to run")
    running: dict[tuple[str, str, int], tuple[subprocess.Popen, float]] = {}
    while pending or running:
        while pending and len(running) < args.jobs:
            cell = pending.pop(0)
            out = cell_dir(args.runs, *cell)
            out.parent.mkdir(parents=True, exist_ok=True)
            with open(out.parent / f"{out.name}.log", "a") as log:  # the child keeps its copy
                proc = subprocess.Popen(command(args, *cell), stdout=log, stderr=subprocess.STDOUT)
            running[cell] = (proc, time.time())
            print(f"{now()} start {'/'.join(map(str, cell))}", flush=True)
        time.sleep(2)
        for cell, (proc, t0) in list(running.items()):
            if proc.poll() is None:
                continue
            del running[cell]
            state = "done" if proc.returncode == 0 else f"exit {proc.returncode}"
            print(f"{now()} {state} {'/'.join(map(str, cell))} ({time.time() - t0:.0f} s)")
            if proc.returncode != 0:
                print(f"  see {cell_dir(args.runs, *cell).parent}/seed{cell[2]}.log")


def read_cell(path: Path, task: str) -> tuple[list[tuple[int, float]], dict]:
    """The cell's held-out success at every evaluation, and its summary."""
    summary = json.loads(path.read_text())
    return [(int(e["step"]), float(e["success"][task])) for e in summary["evals"]], summary


def gather(args: argparse.Namespace, cells: list[tuple[str, str, int]]) -> list[dict]:
    from legion.metrics.statistics import interval_estimates, paired_difference

    args.results.mkdir(parents=True, exist_ok=True)
    rows, curves = [], []
    for recipe, task, seed in cells:
        path = cell_summary(args, (recipe, task, seed))
        if path is None:
            continue
        copy = kept(args, recipe, task, seed)
        if path != copy:
            copy.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, copy)
        curve, summary = read_cell(path, task)
        steps = summary["global_step"]
        train_s, eval_s = summary["train_seconds"], summary["eval_seconds"]
        first = next((s for s, v in curve if v >= args.threshold), None)
        final = curve[-1][1]
        rows.append(
            {
                "recipe": recipe,
                "task": task,
                "seed": seed,
                "env_steps": steps,
                "final_success": final,
                **{f"success_at_{s}": v for s, v in curve},
                "steps_to_threshold": first if first is not None else "",
                "train_s_per_1k_steps": round(1000 * train_s / steps, 2),
                "success_per_cpu_hour": round(final / ((train_s + eval_s) / 3600), 3),
                "cpu_model": summary["provenance"]["stretches"][0]["cpu_model"],
            }
        )
        for s, v in curve:
            frac = s / steps
            curves.append([recipe, task, seed, s, v, round(frac * train_s, 1)])
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(args.results / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)
    with open(args.results / "curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["recipe", "task", "seed", "step", "success", "train_seconds"])
        w.writerows(curves)
    table: dict = {}
    scores = {}
    for recipe in args.recipes:
        per_task = {}
        for task in args.tasks:
            mine = [r for r in rows if r["recipe"] == recipe and r["task"] == task]
            if not mine:
                continue
            per_task[task] = {
                "seeds": [r["seed"] for r in mine],
                "final_success": [r["final_success"] for r in mine],
                "mean_final_success": float(np.mean([r["final_success"] for r in mine])),
                "success_per_cpu_hour": float(np.mean([r["success_per_cpu_hour"] for r in mine])),
                "train_s_per_1k_steps": float(np.mean([r["train_s_per_1k_steps"] for r in mine])),
                "steps_to_threshold": [r["steps_to_threshold"] or None for r in mine],
            }
        if not per_task:
            continue
        table[recipe] = {"tasks": per_task}
        seeds = [set(v["seeds"]) for v in per_task.values()]
        if len(per_task) == len(args.tasks) and all(x == seeds[0] for x in seeds):
            # (seeds, tasks) scores: rliable's stratified bootstrap over seeds within tasks
            order = sorted(seeds[0])
            scores[recipe] = np.array(
                [
                    [dict(zip(v["seeds"], v["final_success"]))[s] for v in per_task.values()]
                    for s in order
                ]
            )
    if scores:
        for recipe, est in interval_estimates(scores).items():
            table[recipe]["all_tasks"] = {k: e.to_dict() for k, e in est.items()}
        # every recipe against plain on the same (task, seed) cells: layouts and seeds shared
        if "plain" in scores:
            for recipe, sc in scores.items():
                if recipe != "plain" and sc.shape == scores["plain"].shape:
                    d = paired_difference(sc.ravel(), scores["plain"].ravel())
                    table[recipe]["vs_plain"] = d.to_dict()
    record = {
        "command": "python " + " ".join(sys.argv),
        "date": now(),
        "cpu_model": cpu_model(),
        "code": git_state(),
        "threshold": args.threshold,
        "steps": args.steps,
        "table": table,
    }
    (args.results / "screen.json").write_text(json.dumps(record, indent=1) + "\n")
    plot(args, curves)
    return rows


def plot(args: argparse.Namespace, curves: list[list]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in args.tasks if any(c[1] == t for c in curves)]
    if not tasks:
        return
    fig, axes = plt.subplots(2, len(tasks), figsize=(4 * len(tasks), 6), squeeze=False)
    for j, task in enumerate(tasks):
        for recipe in args.recipes:
            mine = [c for c in curves if c[0] == recipe and c[1] == task]
            if not mine:
                continue
            steps = sorted({c[3] for c in mine})
            mean = [np.mean([c[4] for c in mine if c[3] == s]) for s in steps]
            secs = [np.mean([c[5] for c in mine if c[3] == s]) / 3600 for s in steps]
            axes[0, j].plot(steps, mean, marker="o", label=recipe)
            axes[1, j].plot(secs, mean, marker="o", label=recipe)
        axes[0, j].set_title(task)
        axes[0, j].set_xlabel("env steps")
        axes[1, j].set_xlabel("training CPU-hours (one thread)")
        for ax in axes[:, j]:
            ax.set_ylim(-0.05, 1.05)
            ax.set_ylabel("held-out success")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.results / "success.png", dpi=100)
    plt.close(fig)


def print_table(args: argparse.Namespace, rows: list[dict]) -> None:
    print()
    print(f"{'recipe':<12} {'task':<22} {'seeds':>5} {'final':>6} {'s/1k steps':>10} "
          f"{'succ/CPU-h':>10} {'steps to ' + str(args.threshold):>14}")  # fmt: skip
    for recipe in args.recipes:
        for task in args.tasks:
            mine = [r for r in rows if r["recipe"] == recipe and r["task"] == task]
            if not mine:
                continue
            first = [str(r["steps_to_threshold"] or "-") for r in mine]
            print(
                f"{recipe:<12} {task:<22} {len(mine):>5} "
                f"{np.mean([r['final_success'] for r in mine]):>6.2f} "
                f"{np.mean([r['train_s_per_1k_steps'] for r in mine]):>10.1f} "
                f"{np.mean([r['success_per_cpu_hour'] for r in mine]):>10.2f} "
                f"{','.join(first):>14}"
            )
    print()
    print(f"machine: {cpu_model()}; results in {args.results}")
    print("reproduce: python " + " ".join(sys.argv))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    ap.add_argument("--tasks", nargs="+", default=["drawer-close", "handle-press", "reach"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--eval-every", type=int, default=5_000)
    ap.add_argument("--threshold", type=float, default=0.8)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--runs", type=Path, default=Path("runs/recipe-screen"))
    ap.add_argument("--results", type=Path, default=Path("results/recipe-screen"))
    ap.add_argument("--gather-only", action="store_true")
    ap.add_argument("overrides", nargs="*", help="extra key=value overrides for every cell")
    args = ap.parse_args()
    # seeds outermost: a stopped screen has every recipe on the same seeds
    cells = [(r, t, s) for s in args.seeds for t in args.tasks for r in args.recipes]
    if not args.gather_only:
        run_cells(args, cells)
    print_table(args, gather(args, cells))


if __name__ == "__main__":
    main()
