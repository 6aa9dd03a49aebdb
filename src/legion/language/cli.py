"""``legion language``: inspect task embeddings; rebuild the shipped cache."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("language", help="task-description embeddings: cosines, cache")
    lsub = p.add_subparsers(dest="language_command", metavar="SUBCOMMAND", required=True)

    c = lsub.add_parser("cosines", help="pairwise cosines of the task vectors of a stream")
    c.add_argument("--stream", default="easy-to-hard", help="stream or task list")
    c.add_argument("--mode", choices=("canonical", "mean"), default="canonical")
    c.add_argument("--raw", action="store_true", help="without centring over the catalogue")
    c.add_argument("--encoder", default="minilm", help="'minilm' or a local model folder")
    c.add_argument("--catalogue", help="a TOML/YAML file of extra tasks and descriptions")
    c.add_argument("--format", choices=("table", "json"), default="table")
    c.set_defaults(func=cmd_cosines)

    b = lsub.add_parser("build-cache", help="re-embed every built-in description")
    b.add_argument("--out", help="output .npz (default: the package's shipped cache)")
    b.set_defaults(func=cmd_build_cache)


def cmd_cosines(args: argparse.Namespace) -> int:
    import numpy as np

    from legion.language.embeddings import cosine_matrix, task_vectors
    from legion.tasks.catalogue import load_catalogue
    from legion.tasks.streams import parse_stream

    cat = load_catalogue(args.catalogue)
    tasks = parse_stream(args.stream, catalogue=cat).unique_tasks
    vecs = task_vectors(tasks, cat, encoder=args.encoder, mode=args.mode, centred=not args.raw)
    cos = cosine_matrix(vecs)
    off = cos[~np.eye(len(tasks), dtype=bool)]
    if args.format == "json":
        print(json.dumps({"tasks": list(tasks), "cosine": np.round(cos, 4).tolist()}, indent=2))
        return 0
    w = max(len(t) for t in tasks)
    print(" " * (w + 1) + " ".join(f"{i + 1:>5}" for i in range(len(tasks))))
    for i, t in enumerate(tasks):
        print(f"{t:>{w}} " + " ".join(f"{v:5.2f}" for v in cos[i]) + f"  ({i + 1})")
    kind = "raw" if args.raw else "centred"
    if off.size:
        i, j = np.unravel_index(
            np.argmax(np.where(np.eye(len(tasks), dtype=bool), -2, cos)), cos.shape
        )
        print(
            f"\n{kind} cosines between different tasks: max {off.max():.3f} "
            f"({tasks[i]} / {tasks[j]}), mean {off.mean():.3f}"
        )
    return 0


def cmd_build_cache(args: argparse.Namespace) -> int:
    from legion.language.embeddings import build_cache, default_cache_path

    cache = build_cache()
    out = args.out or default_cache_path()
    cache.save(out)
    print(f"wrote {len(cache.vectors)} embeddings ({cache.dim}-d, {cache.model}) to {out}")
    return 0
