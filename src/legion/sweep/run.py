"""A sweep from its spec to its gathered results.

The sweep folder holds ``spec.yaml`` (the spec as run), ``sweep.json`` (spec, backend, code,
machine), ``trials/NAME/`` (one ordinary run folder per cell, with ``trials/NAME.log``) and
``results/`` (each finished trial's ``summary.json`` as ``NAME.json``, its measurement
records where the run wrote them (:data:`RECORDS`: ``NAME.diagnostics.csv``,
``NAME.probe.csv``, ``NAME.knowledge.json``), and ``index.json``: every trial's settings, state
and files) — the input of ``legion report``.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import yaml

from legion.atomic import atomic_write_json, atomic_write_text
from legion.errors import LegionError
from legion.sweep.backends import Backend
from legion.sweep.spec import SweepSpec, Trial, parse_spec, select
from legion.sweep.trials import status_table, trial_status
from legion.train.provenance import cpu_model, git_state, now


def prepare(spec: SweepSpec, root: Path, backend: str, log=print) -> list[Trial]:
    """Create (or reopen) the sweep folder. A spec that only grows the folder's grid (more
    seeds, another variant: :meth:`SweepSpec.extends`) replaces it in ``spec.yaml``; a folder
    of another spec is refused."""
    root.mkdir(parents=True, exist_ok=True)
    spec_file = root / "spec.yaml"
    old = (
        parse_spec(yaml.safe_load(spec_file.read_text()), str(spec_file))
        if spec_file.exists()
        else None
    )
    if old is not None and old.to_dict() != spec.to_dict():
        if not spec.extends(old):
            raise LegionError(
                f"{root} holds a sweep of another spec ({spec_file}); use a new --out "
                "folder, the same spec, or one that only adds cells to its grid"
            )
        added = len(spec.trials(root)) - len(old.trials(root))
        log(f"{spec_file}: the grid grows by {added} trial(s); its trials so far are kept")
    if old is None or old.to_dict() != spec.to_dict():
        atomic_write_text(spec_file, yaml.safe_dump(spec.to_dict(), sort_keys=False))
    record = {
        "spec": spec.to_dict(),
        "backend": backend,
        "code": git_state(),
        "cpu_model": cpu_model(),
        "started": now(),
    }
    atomic_write_json(root / "sweep.json", record)
    return spec.trials(root)


def run_sweep(
    spec: SweepSpec,
    root: Path,
    backend: Backend,
    log=print,
    every_s: float = 300.0,
    table=None,
    only: dict[str, set[str]] | None = None,
) -> dict[str, Any]:
    """Run every trial (or those matching ``only``, :func:`legion.sweep.spec.select`) on
    ``backend``; ``log`` each event, and ``table`` (default ``log``) the status table at the
    start, every ``every_s`` seconds while trials run, and at the end; then gather every
    finished trial of the sweep, selected or not."""
    table = table or log
    backend.check(spec)  # a trial that cannot fit fails here, before the folder is touched
    trials = prepare(spec, root, backend.name, log)
    chosen = select(trials, only or {})
    part = f" ({len(chosen)} selected by --only)" if only else ""
    log(f"sweep {spec.name}: {len(trials)} trials{part} on {backend.name}, folder {root}")
    table(status_table([trial_status(t) for t in trials]))
    t0 = last = time.time()
    running: set[str] = set()

    def on_event(trial: Trial | None, event: str, detail: str) -> None:
        nonlocal last
        if trial is None:  # a backend's periodic tick
            if time.time() - last >= every_s:
                last = time.time()
                table(status_table([trial_status(t, t.name in running) for t in trials]))
            return
        if event == "start":
            running.add(trial.name)
        elif event in ("done", "failed"):
            running.discard(trial.name)
        log(f"{now()} {event:<6} {trial.name} {detail}".rstrip())

    codes = backend.run(spec, chosen, on_event)
    index = gather(spec, root, trials)
    table(status_table([trial_status(t) for t in trials]))
    results = root / "results"
    log(f"{time.time() - t0:.0f} s; results in {results} (legion report {results}/*.json)")
    return {"codes": codes, "index": index}


#: A run's measurement records that are gathered beside its summary as ``NAME.KIND.EXT``,
#: where it wrote them: kind -> file in the run folder (``diagnostics=true``:
#: :mod:`legion.train.diagnostics`; LEGION's probe at every task end; LEGION's knowledge space
#: at the end of every loop, :mod:`legion.agents.legion.record`).
RECORDS = {
    "diagnostics": "diagnostics.csv",
    "probe": "probe.csv",
    "knowledge": "knowledge/loops.json",
}


def gather(spec: SweepSpec, root: Path, trials: list[Trial]) -> dict[str, Any]:
    """Copy each finished trial's summary and records into ``results/`` and write
    ``index.json``."""
    out = root / "results"
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for trial in trials:
        status = trial_status(trial)
        entry: dict[str, Any] = {
            "trial": trial.name,
            "settings": dict(trial.settings),
            "state": status.state,
            "step": status.step,
            "summary": None,
        }
        if status.state == "done":
            shutil.copyfile(trial.out / "summary.json", out / f"{trial.name}.json")
            entry["summary"] = f"{trial.name}.json"
            for kind, rel in RECORDS.items():
                if (trial.out / rel).is_file():
                    name = f"{trial.name}.{kind}{Path(rel).suffix}"
                    shutil.copyfile(trial.out / rel, out / name)
                    entry.setdefault("records", {})[kind] = name
        entries.append(entry)
    index = {"sweep": spec.name, "preset": spec.preset, "gathered": now(), "trials": entries}
    atomic_write_json(out / "index.json", index)
    return index


def sweep_status(root: Path) -> str:
    """The status table of the sweep in ``root`` (from its folders alone)."""
    spec_file = Path(root) / "spec.yaml"
    if not spec_file.is_file():
        raise LegionError(f"{root}: not a sweep folder (no spec.yaml)")
    spec = parse_spec(yaml.safe_load(spec_file.read_text()), str(spec_file))
    return status_table([trial_status(t) for t in spec.trials(Path(root))])


def load_index(root: Path) -> dict[str, Any]:
    return json.loads((Path(root) / "results" / "index.json").read_text())
