"""The knowledge-space material of the report: snapshots of a LEGION run's latents after
selected tasks (the paper's Fig. 3), their t-SNE projections, and the component count over
time.

Reads ``RUN_DIR/knowledge/`` as :mod:`legion.agents.legion.record` writes it:
``refit-<step>.json`` (step, visit, loop, task of every refit), ``latents-<step>.npz``
(``z``, ``task``, ``component``, ``component_id``, ``tasks``) and ``history.csv``.
scikit-learn is imported only when a projection is computed.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from legion.errors import LegionError

__all__ = [
    "ComponentHistory",
    "Snapshot",
    "component_history",
    "embed_snapshots",
    "end_of_visit_refits",
    "has_refits",
    "load_snapshot",
    "select_visits",
    "tsne_2d",
]


@dataclass(frozen=True)
class Snapshot:
    """The latents recorded at one refit.

    ``task`` indexes ``tasks``; ``order`` is, for every point, the position in the stream
    at which its task was first trained (0 = the first task), the "order in time" that the
    report maps to opacity; ``loop`` (0-based) is the loop of the refit.
    """

    step: int
    visit: int
    loop: int
    trained_task: str
    tasks: tuple[str, ...]
    z: np.ndarray
    task: np.ndarray
    component_id: np.ndarray
    order: np.ndarray

    @property
    def n_points(self) -> int:
        return int(self.z.shape[0])


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise LegionError(f"{path}: cannot be read as JSON ({err})") from None
    if not isinstance(data, dict):
        raise LegionError(f"{path}: expected a JSON object")
    return data


#: The refit files of a knowledge record (``refit-<step>.json``).
REFIT_FILES = "refit-*.json"


def has_refits(knowledge_dir: Path) -> bool:
    """Whether the knowledge record holds a refit (a run that ended before its first refit,
    e.g. before ``legion.first_fit_step``, has a record without one)."""
    return any(knowledge_dir.glob(REFIT_FILES))


def end_of_visit_refits(knowledge_dir: Path) -> list[dict]:
    """The last refit of every task visit, in stream order: dicts with ``step``, ``visit``,
    ``loop``, ``task`` and ``latents`` (the path of its latents file)."""
    last: dict[int, dict] = {}
    for path in sorted(knowledge_dir.glob(REFIT_FILES)):
        data = _read_json(path)
        for key in ("step", "visit", "loop", "task"):
            if key not in data:
                raise LegionError(f"{path}: missing field '{key}'")
        name = data.get("files", {}).get("latents", f"latents-{path.stem.split('-', 1)[1]}.npz")
        entry = {k: data[k] for k in ("step", "visit", "loop", "task")}
        entry["latents"] = knowledge_dir / name
        if data["visit"] not in last or data["step"] >= last[data["visit"]]["step"]:
            last[data["visit"]] = entry
    return [last[v] for v in sorted(last)]


def select_visits(n_visits: int, count: int) -> list[int]:
    """``count`` visits (0-based) spread evenly over ``n_visits``, always including the last
    one, as Fig. 3 shows the space after 2, 4, 6, 8 and 10 of ten tasks."""
    if n_visits <= 0 or count <= 0:
        return []
    if count >= n_visits:
        return list(range(n_visits))
    picks = np.round(np.linspace(n_visits / count, n_visits, count)).astype(int) - 1
    return sorted({int(p) for p in np.clip(picks, 0, n_visits - 1)})


def load_snapshot(entry: dict, stream_tasks: Sequence[str]) -> Snapshot:
    """Read the latents of one refit (an entry of :func:`end_of_visit_refits`)."""
    path = Path(entry["latents"])
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise LegionError(f"{path}: cannot be read as a latents record ({err})") from None
    for key in ("z", "task", "component_id", "tasks"):
        if key not in arrays:
            raise LegionError(f"{path}: missing array '{key}'")
    z = np.asarray(arrays["z"], dtype=float)
    if z.ndim != 2 or z.shape[0] != arrays["task"].shape[0]:
        raise LegionError(f"{path}: 'z' must be (n, D) with one 'task' per row")
    tasks = tuple(str(t) for t in arrays["tasks"])
    first = {t: i for i, t in reversed(list(enumerate(stream_tasks)))}
    order = np.array([first.get(tasks[int(t)], len(stream_tasks)) for t in arrays["task"]])
    return Snapshot(
        step=int(entry["step"]),
        visit=int(entry["visit"]),
        loop=int(entry["loop"]),
        trained_task=str(entry["task"]),
        tasks=tasks,
        z=z,
        task=np.asarray(arrays["task"], dtype=int),
        component_id=np.asarray(arrays["component_id"], dtype=int),
        order=order,
    )


def tsne_2d(z: np.ndarray, seed: int = 0) -> np.ndarray:
    """A 2-D t-SNE projection of ``z`` (scikit-learn; PCA initialisation, perplexity
    ``min(30, (n − 1)/3)``), deterministic for a given ``seed``."""
    from sklearn.manifold import TSNE

    n = z.shape[0]
    if n < 4:
        return np.zeros((n, 2)) if n else np.zeros((0, 2))
    perplexity = float(min(30.0, (n - 1) / 3.0))
    return TSNE(
        n_components=2, perplexity=perplexity, init="pca", random_state=seed, n_jobs=1
    ).fit_transform(z)


def embed_snapshots(
    groups: Sequence[Sequence[Snapshot]], progress: bool = True, desc: str = "t-SNE"
) -> list[np.ndarray]:
    """One t-SNE projection per group of snapshots (a group's latents are embedded jointly,
    e.g. the end of every loop for Fig. 3f), with a tqdm progress bar."""
    from tqdm import tqdm

    out = []
    for group in tqdm(groups, desc=desc, unit="projection", disable=not progress, leave=False):
        z = np.concatenate([s.z for s in group]) if group else np.zeros((0, 2))
        out.append(tsne_2d(z))
    return out


@dataclass(frozen=True)
class ComponentHistory:
    """Number of knowledge-space components K after every refit of one run."""

    steps: np.ndarray
    n_components: np.ndarray


def component_history(knowledge_dir: Path) -> ComponentHistory:
    """Read ``knowledge/history.csv`` (columns ``step`` and ``n_components``)."""
    path = knowledge_dir / "history.csv"
    if not path.is_file():
        raise LegionError(f"{path}: missing (the knowledge record has no history)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    steps, counts = [], []
    for line, row in enumerate(rows, start=2):
        for key in ("step", "n_components"):
            if row.get(key) in (None, ""):
                raise LegionError(f"{path}, line {line}: missing field '{key}'")
        try:
            steps.append(int(row["step"]))
            counts.append(int(row["n_components"]))
        except ValueError:
            raise LegionError(
                f"{path}, line {line}: 'step' and 'n_components' must be integers"
            ) from None
    return ComponentHistory(np.array(steps, dtype=float), np.array(counts, dtype=int))
