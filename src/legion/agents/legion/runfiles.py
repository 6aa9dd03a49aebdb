"""The LEGION agent's own files in the run folder, beside the knowledge record
(:mod:`legion.agents.legion.record`):

* ``upstream.csv`` — one row every ``log_every`` env steps: the averages of the eq. (12)
  terms over the upstream updates since the previous row;
* ``z_modes.csv`` — at every task end, each task's success under every z mode, and
  ``z_modes.json``, its summary (:func:`z_mode_summary`).

A resumed run rewrites what it wrote after its checkpoint, so :func:`trim_run_files` first
drops it.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from legion.agents.legion.record import KnowledgeRecord
from legion.atomic import atomic_open, atomic_write_json, trim_csv

#: Columns of ``upstream.csv`` (averages over the upstream updates since the previous row).
UPSTREAM_FIELDS = ["step", "task", "loss", "dyn", "embed", "kl", "z_std", "mu_norm", "updates"]
ZMODE_FIELDS = ["step", "loop", "position", "trained_task", "z_mode", "eval_task", "success"]


def append_upstream_row(run_dir: Path, step: int, task: str, mean: list[float], n: int) -> None:
    """One row of ``upstream.csv`` (the header first, in a new file)."""
    path = Path(run_dir) / "upstream.csv"
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(UPSTREAM_FIELDS)
        w.writerow([step, task] + [f"{v:.6g}" for v in mean] + [n])


def write_z_modes(run_dir: Path, rows: list[dict[str, Any]]) -> None:
    """``z_modes.csv`` (every comparison row) and ``z_modes.json`` (their summary)."""
    path = Path(run_dir) / "z_modes.csv"
    _write_rows(path, ZMODE_FIELDS, rows)
    atomic_write_json(path.with_name("z_modes.json"), z_mode_summary(rows))


def _write_rows(path: Path, fields: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    """A whole CSV of ``rows`` under ``fields`` (success to 6 significant digits), atomically."""
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for r in rows:
            w.writerow([r[k] if k != "success" else f"{r[k]:.6g}" for k in fields])


PROBE_FIELDS = (
    "step",
    "loop",
    "position",
    "trained_task",
    "latent_task",
    "eval_task",
    "success",
)


def write_probe(run_dir: Path, rows: list[dict[str, Any]]) -> None:
    """``probe.csv``: every task's success under every seen task's latent, at every task end."""
    _write_rows(Path(run_dir) / "probe.csv", PROBE_FIELDS, rows)


def z_mode_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Average success of each z mode over all comparisons and at the last one; the best."""
    if not rows:
        return {"modes": {}, "best": None}
    last_step = max(r["step"] for r in rows)
    modes: dict[str, dict[str, float]] = {}
    for mode in sorted({r["z_mode"] for r in rows}):
        mine = [r for r in rows if r["z_mode"] == mode]
        final = [r["success"] for r in mine if r["step"] == last_step]
        modes[mode] = {
            "mean_success": float(np.mean([r["success"] for r in mine])),
            "final_success": float(np.mean(final)) if final else float("nan"),
            "comparisons": len({r["step"] for r in mine}),
        }
    complete = {
        m: v
        for m, v in modes.items()
        if v["comparisons"] == max(x["comparisons"] for x in modes.values())
    }
    best = max(sorted(complete), key=lambda m: complete[m]["mean_success"])
    return {"modes": modes, "best": best, "last_step": last_step}


def trim_run_files(
    run_dir: Path,
    step: int,
    loops: list[dict[str, Any]],
    z_mode_rows: list[dict[str, Any]],
    probe_rows: list[dict[str, Any]] = (),
) -> None:
    """Bring the agent's files back to the checkpoint at ``step``: rows and refits after it
    go; ``loops.json``, the z-mode files and the probe are rewritten from the checkpoint's
    records."""
    path = Path(run_dir)
    if (path / "upstream.csv").exists():
        trim_csv(path / "upstream.csv", step)
    record = KnowledgeRecord(path)
    record.trim(step)
    if loops:
        record.write_loops(loops)
    elif (record.path / "loops.json").exists():
        (record.path / "loops.json").unlink()
    if z_mode_rows or (path / "z_modes.csv").exists():
        write_z_modes(path, z_mode_rows)
    if probe_rows or (path / "probe.csv").exists():
        write_probe(path, probe_rows)
