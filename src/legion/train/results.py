"""A finished run's results: success matrices, curves, data ratio, metrics, summary, report."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from legion.metrics import SuccessMatrix, lifelong_metrics, loop_improvements, visit_curves


def _matrix_name(loop: int) -> str:
    return "success_matrix.csv" if loop == 0 else f"success_matrix_loop{loop + 1}.csv"


def loop_curves(summary: dict[str, Any], task: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Success of ``task`` during each of its own visits (:func:`legion.metrics.visit_curves`
    on the summary's evaluations)."""
    evals = summary["evals"]
    return visit_curves(
        [r["step"] for r in evals],
        [r["step_in_task"] for r in evals],
        [r["loop"] for r in evals],
        [r["trained_task"] for r in evals],
        [r["success"][task] for r in evals],
        task,
        summary["stream"]["loops"],
    )


def matrix_columns(summary: dict[str, Any]) -> list[str]:
    """The success matrix's columns: the stream's tasks (lifelong: "after training on …") or
    the single ``all-tasks`` column of a multi-task run."""
    return list(summary.get("matrix_columns") or summary["stream"]["tasks"])


def compute_metrics(summary: dict[str, Any]) -> dict[str, Any]:
    tasks = summary["tasks"]
    stream = summary["stream"]
    metrics: dict[str, Any] = {"loops": []}
    metrics["mode"] = summary.get("mode", "lifelong")
    for loop, m in enumerate(summary["matrices"]):
        arr = np.array(m, dtype=float)
        entry: dict[str, Any] = {"loop": loop + 1}
        square = arr.shape == (len(tasks), len(tasks)) == (len(tasks), len(stream["tasks"]))
        if square and np.isfinite(arr).all():
            entry.update(lifelong_metrics(SuccessMatrix.from_array(arr, tasks=tasks)).to_dict())
        entry["final_average_success"] = float(np.nanmean(arr[:, -1])) if arr.size else None
        metrics["loops"].append(entry)
    if stream["loops"] > 1:
        improvement: dict[str, dict[str, float]] = {}
        for task in tasks:
            pairs = loop_improvements(loop_curves(summary, task), stream["steps_per_task"])
            improvement[task] = {f"{a + 1}->{b + 1}": f for (a, b), f in pairs.items()}
        metrics["fewshot_improvement"] = improvement
    evals = summary["evals"]
    if evals:
        metrics["final_success"] = evals[-1]["success"]
        metrics["final_average_success"] = float(np.mean(list(evals[-1]["success"].values())))
    metrics["train_seconds"] = summary["train_seconds"]
    metrics["eval_seconds"] = summary["eval_seconds"]
    total = summary["train_seconds"]
    metrics["env_steps_per_s"] = summary["global_step"] / total if total > 0 else None
    return metrics


def write_results(path: Path, summary: dict[str, Any]) -> dict[str, Any]:
    from legion.train.rundir import write_json

    tasks = summary["tasks"]
    stream_tasks = matrix_columns(summary)
    for loop, m in enumerate(summary["matrices"]):
        with open(path / _matrix_name(loop), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["task"] + list(stream_tasks))
            for t, row in zip(tasks, m):
                w.writerow([t] + ["" if not np.isfinite(v) else f"{v:.4f}" for v in row])
    with open(path / "curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "loop", "trained_task", "step_in_task", "average"] + tasks)
        for r in summary["evals"]:
            vals = [r["success"][t] for t in tasks]
            w.writerow(
                [r["step"], r["loop"], r["trained_task"], r["step_in_task"], f"{np.mean(vals):.4f}"]
                + [f"{v:.4f}" for v in vals]
            )
    header = summary["data_ratio_header"]
    with open(path / "data_ratio.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(summary["data_ratio"])
    metrics = compute_metrics(summary)
    write_json(path / "metrics.json", metrics)
    config = json.loads((path / "config.json").read_text())
    full = {"config": config, "metrics": metrics} | {
        k: v for k, v in summary.items() if k not in ("data_ratio",)
    }
    full["data_ratio"] = {"header": header, "rows": summary["data_ratio"]}
    write_json(path / "summary.json", full)
    (path / "report.md").write_text(render_report(config, summary, metrics))
    return full


def render_report(config: dict[str, Any], summary: dict[str, Any], metrics: dict) -> str:
    cfg = config["config"]
    tasks = summary["tasks"]
    multitask = summary.get("mode") == "multitask"
    if multitask:
        order = f"- tasks, all at once (multi-task): {', '.join(summary['stream']['tasks'])}"
    else:
        order = (
            f"- stream: {' → '.join(summary['stream']['tasks'])}"
            f" × {summary['stream']['loops']} loop(s)"
        )
    lines = [
        f"# Run report: {cfg['agent']}{' (multi-task)' if multitask else ''} on "
        f"{summary['stream']['name']}",
        "",
        f"{order}, {cfg['steps_per_task']:,} steps per task",
        f"- seed {cfg['seed']}, layouts `{cfg['layout_mode']}`, observation `{cfg['obs_layout']}`",
        f"- SAC {cfg['sac']['layers']}×{cfg['sac']['hidden']} ({cfg['sac']['style']}), "
        f"batch {cfg['sac']['batch_size']}, replay `{cfg['replay']['policy']}`",
        f"- {summary['global_step']:,} env steps, {summary['updates']:,} updates, "
        f"training {summary['train_seconds']:.0f} s (evaluation {summary['eval_seconds']:.0f} s)",
        "",
    ]
    for loop, m in enumerate(summary["matrices"]):
        entry = metrics["loops"][loop]
        lines += [
            f"## Success matrix{'' if len(summary['matrices']) == 1 else f', loop {loop + 1}'}",
            "",
            "Row: evaluated task; column: after training on all tasks at once."
            if multitask
            else "Row: evaluated task; column: after training on that task.",
            "",
        ]
        cols = matrix_columns(summary)
        has_ff = "forgetting" in entry
        head = ["evaluation"] + list(cols) + (["forgetting", "forward transfer"] if has_ff else [])
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))

        def fmt(v):
            return "NA" if v is None or not np.isfinite(v) else f"{v:.2f}"

        for i, t in enumerate(tasks):
            row = [t] + [fmt(v) for v in m[i]]
            if has_ff:
                row += [fmt(entry["forgetting"][i]), fmt(entry["forward_transfer"][i])]
            lines.append("| " + " | ".join(row) + " |")
        avg = ["Average"] + [fmt(v) for v in np.nanmean(np.array(m, float), axis=0)]
        if has_ff:
            avg += [fmt(entry["mean_forgetting"]), fmt(entry["mean_forward_transfer"])]
        lines.append("| " + " | ".join(avg) + " |")
        lines.append("")
    if "fewshot_improvement" in metrics:
        lines += ["## Few-shot improvement (eq. (4))", ""]
        for task, pairs in metrics["fewshot_improvement"].items():
            txt = ", ".join(f"{k}: {100 * v:+.2f} %" for k, v in pairs.items())
            lines.append(f"- {task}: {txt}")
        lines.append("")
    return "\n".join(lines)
