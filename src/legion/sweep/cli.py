"""``legion sweep SPEC.yaml`` and ``legion sweep status DIR``."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a grid of training runs (methods x seeds x settings) locally, on Ray or Slurm",
        description="Run every cell of a sweep spec as a training run; finished cells are "
        "skipped and interrupted ones resume from their checkpoint. `legion sweep status DIR` "
        "prints where each trial stands.",
    )
    p.add_argument("spec", metavar="SPEC.yaml|status", help="a sweep spec, or 'status'")
    p.add_argument("folder", nargs="?", help="with status: the sweep folder")
    p.add_argument("--out", help="the sweep folder (default runs/sweeps/NAME)")
    add_backend_arguments(p)
    p.add_argument("--dry-run", action="store_true", help="print the trials, run nothing")
    p.set_defaults(func=_sweep)


def add_backend_arguments(p: argparse.ArgumentParser) -> None:
    """The engine options of every command that runs a sweep."""
    p.add_argument("--backend", choices=["local", "ray", "slurm"], default="local")
    p.add_argument("--jobs", type=int, help="local: trials at a time (default cores/threads)")
    p.add_argument("--address", help="ray: an existing cluster's address (default: local)")
    p.add_argument("--retries", type=int, default=2, help="ray: retries of a failed trial")
    p.add_argument("--partition", help="slurm: the partition")
    p.add_argument("--timeout-min", type=int, default=24 * 60, help="slurm: time limit")
    p.add_argument("--cluster", help="slurm: submitit's cluster ('local' runs on this machine)")
    p.add_argument(
        "--only",
        action="append",
        metavar="KEY=V1,V2",
        help="run only the trials with one of these values of a setting (repeatable: every "
        "key must match), e.g. --only agent=legion,finetune --only seed=0; the rest of the "
        "grid stays for a later call, and every finished trial is gathered",
    )


def _sweep(args: argparse.Namespace) -> int:
    from legion.errors import LegionError
    from legion.sweep.live import LiveLog
    from legion.sweep.run import run_sweep, sweep_status
    from legion.sweep.spec import load_spec, parse_only, select
    from legion.sweep.trials import trial_argv

    if args.spec == "status":
        if not args.folder:
            raise LegionError("legion sweep status DIR: name the sweep folder")
        print(sweep_status(Path(args.folder)))
        return 0
    spec = load_spec(args.spec)
    root = Path(args.out or f"runs/sweeps/{spec.name}")
    only = parse_only(args.only)
    if args.dry_run:
        for trial in select(spec.trials(root), only):
            print(" ".join(["legion", *trial_argv(spec, trial)[3:]]))
        return 0
    live = LiveLog()
    backend = backend_from_args(args, root)
    result = run_sweep(spec, root, backend, live.line, table=live.table, only=only)
    return 0 if all(c == 0 for c in result["codes"].values()) else 1


def backend_from_args(args: argparse.Namespace, root: Path):
    """The backend the engine options name."""
    from legion.sweep.backends import LocalBackend, RayBackend, SlurmBackend

    if args.backend == "ray":
        return RayBackend(args.address, retries=args.retries)
    if args.backend == "slurm":
        return SlurmBackend(
            root / "slurm",
            cluster=args.cluster,
            timeout_min=args.timeout_min,
            partition=args.partition,
        )
    return LocalBackend(args.jobs)
