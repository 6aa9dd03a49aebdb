"""Reading runs for the report: run folders and committed run summaries.

A *run folder* is what ``legion train`` writes (``config.json``, ``summary.json``, and for
LEGION runs ``knowledge/``); a *run summary* is the ``summary.json`` of a run, copied e.g.
to ``results/<preset>/<name>.json``. Both are read into a :class:`RunRecord`; every field
the report needs is checked on the way in, and a missing or malformed one raises
:class:`~legion.errors.LegionError` naming the file and the field.

Runs are grouped by method and setting (:func:`group_runs`): runs that differ only in the
seed (and in settings that do not change what is learned, such as threads or logging) are
seeds of one group.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from legion.errors import LegionError

__all__ = [
    "GENERAL_SECTIONS",
    "IGNORED_CONFIG_KEYS",
    "LABEL_PRIORITY",
    "METHOD_SECTION",
    "RunGroup",
    "RunRecord",
    "group_runs",
    "load_run",
    "load_runs",
    "mixing_warnings",
    "protocol_key",
    "run_protocol",
]

#: Config keys that do not change what a run learns; runs differing only in these (and in
#: the seed) are seeds of one group.
IGNORED_CONFIG_KEYS = frozenset(
    {"seed", "device", "threads", "progress", "tensorboard", "checkpoint_every", "log_every"}
)

#: Config sections every method uses; any other section belongs to the method it is named
#: after and only counts for that method's runs.
GENERAL_SECTIONS = frozenset({"sac", "replay"})

#: The config section holding every method's hyperparameters (``method.<agent>.<key>``);
#: only the run's own method's part counts.
METHOD_SECTION = "method"

#: Config keys named first when labels must tell groups of one method apart.
LABEL_PRIORITY = (
    "stream",
    "steps_per_task",
    "loops",
    "replay.policy",
    "obs_layout",
    "layout_mode",
)


def _get(data: Any, path: str, source: str, kind: type | tuple[type, ...] | None = None) -> Any:
    """The value at dotted ``path`` of ``data``; a clear error naming ``source`` and the field
    when it is missing or (with ``kind``) of the wrong type."""
    value = data
    for part in path.split("."):
        if not isinstance(value, dict) or part not in value:
            raise LegionError(f"{source}: missing field '{path}'")
        value = value[part]
    if kind is not None and (not isinstance(value, kind) or isinstance(value, bool)):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise LegionError(
            f"{source}: field '{path}' must be {names}, got {type(value).__name__} {value!r:.60}"
        )
    return value


def _number(value: Any, source: str, what: str) -> float:
    """A float from a JSON number (``None`` and NaN become NaN)."""
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise LegionError(f"{source}: field '{what}' must be a number, got {value!r:.60}")
    return float(value)


@dataclass(frozen=True)
class RunRecord:
    """One run, as the report needs it.

    Attributes:
        source: the run folder or summary file it was read from.
        agent: the method (``config.agent``).
        seed: the run's seed.
        config: the resolved training config (``config.json`` → ``config``).
        stream_tasks: the tasks of one loop, in stream order.
        mode: ``lifelong`` (tasks one after another) or ``multitask`` (all at once).
        matrix_columns: the columns of the success matrices: the stream's tasks ("after
            training on …"), or one ``all-tasks`` column for a multi-task run.
        loops: how many times the stream was run.
        steps_per_task: Δ, env steps per task visit.
        tasks: the evaluated tasks (rows of the success matrices).
        matrices: one success matrix per loop, shape (n_tasks, n_stream_tasks), NaN = NA.
        eval_steps: global step of every evaluation, shape (n_evals,).
        eval_success: success of every task at every evaluation, shape (n_evals, n_tasks).
        eval_loops: the loop (0-based) each evaluation was made in, shape (n_evals,).
        eval_trained: the task being trained at each evaluation.
        eval_step_in_task: steps into that task's visit at each evaluation, (n_evals,).
        ratio_steps: env steps of the data-ratio records, shape (n_records,).
        ratio_shares: each task's share of the sampled batches, shape (n_records, n_tasks).
        global_step: env steps trained.
        train_seconds: wall time of training.
        eval_seconds: wall time of the evaluations.
        knowledge_dir: the run's ``knowledge/`` record (run folders of LEGION runs only).
        protocol: how the run was evaluated (:func:`run_protocol`).
        provenance: commit, clock version and stretches (``None`` for runs written before
            summaries recorded them).
        eval_train_layout: the training layout's own success at every evaluation,
            ``(n_evals, n_tasks)``, or ``None`` where it was not measured.
    """

    source: Path
    agent: str
    seed: int
    config: dict[str, Any]
    stream_tasks: tuple[str, ...]
    mode: str
    matrix_columns: tuple[str, ...]
    loops: int
    steps_per_task: int
    tasks: tuple[str, ...]
    matrices: tuple[np.ndarray, ...]
    eval_steps: np.ndarray
    eval_success: np.ndarray
    eval_loops: np.ndarray
    eval_trained: tuple[str, ...]
    eval_step_in_task: np.ndarray
    ratio_steps: np.ndarray
    ratio_shares: np.ndarray
    global_step: int
    train_seconds: float
    eval_seconds: float
    knowledge_dir: Path | None = None
    cpu_seconds: float | None = None
    """Process CPU time of the whole run (training and evaluation; None: not recorded)."""
    protocol: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] | None = None
    eval_train_layout: np.ndarray | None = None

    @property
    def clock_version(self) -> int | None:
        """The definition version of ``train_seconds`` (None: not recorded)."""
        return (self.provenance or {}).get("train_clock_version")

    @property
    def episodes_per_task(self) -> int:
        return int(self.protocol.get("episodes_per_task") or 0)

    @property
    def stream_steps(self) -> int:
        """Length of the whole stream in env steps (all loops; a multi-task run: its steps)."""
        if self.mode == "multitask":
            return self.global_step
        return self.steps_per_task * len(self.stream_tasks) * self.loops

    @property
    def setting(self) -> dict[str, Any]:
        """The config that decides what the run learns: without the seed and the keys of
        :data:`IGNORED_CONFIG_KEYS`, and without the settings sections of other methods
        (a fine-tuning run's config still carries the ``legion`` section's defaults)."""
        own = self.agent.replace("-", "_")
        out: dict[str, Any] = {}
        for key, value in self.config.items():
            if key in IGNORED_CONFIG_KEYS:
                continue
            if key == METHOD_SECTION and isinstance(value, dict):
                if own in value:  # method.<agent>.*: only this method's hyperparameters
                    out[key] = {own: value[own]}
            elif not isinstance(value, dict) or key in GENERAL_SECTIONS or key in (own, self.agent):
                out[key] = value
        return out | {"loops": self.loops}

    @property
    def group_key(self) -> str:
        """What identifies the run's group: method, stream and learning-relevant config."""
        body = {"stream_tasks": list(self.stream_tasks), "setting": self.setting}
        return json.dumps(body, sort_keys=True, default=str)


def _with_defaults(config: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """``config`` with the keys it lacks taken from ``defaults`` (nested sections too), so a
    run written before a config key existed groups with runs that record its default."""
    out = dict(defaults) | config
    for key, value in defaults.items():
        if isinstance(value, dict) and isinstance(config.get(key), dict):
            out[key] = _with_defaults(config[key], value)
    return out


def _summary_to_record(data: Any, source: str, path: Path, knowledge: Path | None) -> RunRecord:
    """Validate a run summary (the content of ``summary.json``) and build its record."""
    from legion.train.config import TrainConfig

    if not isinstance(data, dict):
        raise LegionError(f"{source}: a run summary must be a JSON object")
    stored = dict(_get(data, "config.config", source, dict))
    # runs written before held-out layouts were evaluated on their training layouts
    stored.setdefault("eval_protocol", "training")
    config = _with_defaults(stored, TrainConfig().to_dict())
    agent = _get(data, "config.config.agent", source, str)
    seed = _get(data, "config.config.seed", source, int)
    stream_tasks = _get(data, "stream.tasks", source, list)
    if not stream_tasks or not all(isinstance(t, str) for t in stream_tasks):
        raise LegionError(f"{source}: field 'stream.tasks' must be a non-empty list of names")
    loops = _get(data, "stream.loops", source, int)
    steps_per_task = _get(data, "stream.steps_per_task", source, int)
    if loops < 1 or steps_per_task < 1:
        raise LegionError(
            f"{source}: fields 'stream.loops' and 'stream.steps_per_task' must be ≥ 1"
        )
    tasks = _get(data, "tasks", source, list)
    if not tasks or not all(isinstance(t, str) for t in tasks):
        raise LegionError(f"{source}: field 'tasks' must be a non-empty list of names")
    mode = data.get("mode", "lifelong")
    matrix_cols = data.get("matrix_columns") or stream_tasks
    if not isinstance(matrix_cols, list) or not all(isinstance(c, str) for c in matrix_cols):
        raise LegionError(f"{source}: field 'matrix_columns' must be a list of names")
    matrices = []
    for loop, m in enumerate(_get(data, "matrices", source, list)):
        where = f"matrices[{loop}]"
        if not isinstance(m, list) or len(m) != len(tasks):
            raise LegionError(
                f"{source}: field '{where}' must have one row per task ({len(tasks)})"
            )
        rows = []
        for i, row in enumerate(m):
            if not isinstance(row, list) or len(row) != len(matrix_cols):
                raise LegionError(
                    f"{source}: field '{where}[{i}]' must have one value per matrix column "
                    f"({len(matrix_cols)})"
                )
            rows.append([_number(v, source, f"{where}[{i}]") for v in row])
        matrices.append(np.array(rows, dtype=float))
    if not matrices:
        raise LegionError(f"{source}: field 'matrices' is empty (the run evaluated nothing)")
    evals = _get(data, "evals", source, list)
    if not evals:
        raise LegionError(f"{source}: field 'evals' is empty (the run evaluated nothing)")
    steps, success, loops_of, trained, in_task, train_layout = [], [], [], [], [], []
    for k, record in enumerate(evals):
        where = f"{source}: evals[{k}]"
        step = _get(record, "step", where, int)
        values = _get(record, "success", where, dict)
        loops_of.append(_get(record, "loop", where, int))
        trained.append(_get(record, "trained_task", where, str))
        in_task.append(_get(record, "step_in_task", where, int))
        missing = [t for t in tasks if t not in values]
        if missing:
            raise LegionError(f"{source}: field 'evals[{k}].success' has no entry '{missing[0]}'")
        steps.append(step)
        success.append([_number(values[t], source, f"evals[{k}].success.{t}") for t in tasks])
        on_train = record.get("train_layout_success")
        if isinstance(on_train, dict) and all(t in on_train for t in tasks):
            train_layout.append([_number(on_train[t], source, f"evals[{k}]") for t in tasks])
    header = _get(data, "data_ratio.header", source, list)
    rows = _get(data, "data_ratio.rows", source, list)
    if header[:2] != ["step", "update"]:
        raise LegionError(f"{source}: field 'data_ratio.header' must start with 'step', 'update'")
    width = len(header)
    ratio = np.zeros((len(rows), len(tasks)))
    ratio_steps = np.zeros(len(rows))
    columns = []
    for name in header[2:]:
        index = int(name.removeprefix("task_")) if name.removeprefix("task_").isdigit() else -1
        if not 0 <= index < len(tasks):
            raise LegionError(f"{source}: field 'data_ratio.header' has an unknown column '{name}'")
        columns.append(index)
    for r, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != width:
            raise LegionError(f"{source}: field 'data_ratio.rows[{r}]' must have {width} values")
        ratio_steps[r] = _number(row[0], source, f"data_ratio.rows[{r}]")
        for c, index in enumerate(columns):
            ratio[r, index] = _number(row[2 + c], source, f"data_ratio.rows[{r}]")
    train_seconds = _number(_get(data, "train_seconds", source), source, "train_seconds")
    eval_seconds = _number(_get(data, "eval_seconds", source), source, "eval_seconds")
    return RunRecord(
        source=path,
        agent=agent,
        seed=seed,
        config=config,
        stream_tasks=tuple(stream_tasks),
        mode=str(mode),
        matrix_columns=tuple(matrix_cols),
        loops=loops,
        steps_per_task=steps_per_task,
        tasks=tuple(tasks),
        matrices=tuple(matrices),
        eval_steps=np.array(steps, dtype=float),
        eval_success=np.array(success, dtype=float),
        eval_loops=np.array(loops_of, dtype=int),
        eval_trained=tuple(trained),
        eval_step_in_task=np.array(in_task, dtype=float),
        ratio_steps=ratio_steps,
        ratio_shares=ratio,
        global_step=_get(data, "global_step", source, int),
        train_seconds=train_seconds,
        eval_seconds=eval_seconds,
        cpu_seconds=(
            None
            if data.get("cpu_seconds") is None
            else _number(data["cpu_seconds"], source, "cpu_seconds")
        ),
        knowledge_dir=knowledge,
        protocol=run_protocol(data, config),
        provenance=data.get("provenance") if isinstance(data.get("provenance"), dict) else None,
        eval_train_layout=(
            np.array(train_layout, dtype=float) if len(train_layout) == len(evals) else None
        ),
    )


def run_protocol(data: dict[str, Any], config: dict[str, Any]) -> dict[str, Any]:
    """A summary's evaluation protocol: as recorded, or for a summary written before
    protocols were recorded, what its configuration implies (``eval_episodes`` episodes of
    the training layout(s), the method's ``eval_z_mode`` for LEGION)."""
    recorded = data.get("protocol")
    if isinstance(recorded, dict):
        return dict(recorded)
    legion = config.get("legion") or {}
    return {
        "protocol": "training",
        "layout_mode": config.get("layout_mode"),
        "eval_layouts": None,
        "eval_seed": None,
        "episodes_per_task": config.get("eval_episodes"),
        "episodes_per_layout": None,
        "actions": "deterministic",
        "z_mode": legion.get("eval_z_mode") if config.get("agent") == "legion" else None,
        "train_layout_success": False,
    }


def protocol_key(run: RunRecord) -> str:
    """What must agree for two runs' numbers to be averaged or compared: where and how many
    evaluation episodes played (the z mode is the method's own)."""
    p = run.protocol
    keys = ("protocol", "layout_mode", "eval_layouts", "eval_seed", "episodes_per_task")
    return ", ".join(f"{k}={p.get(k)}" for k in keys)


def mixing_warnings(runs: Sequence[RunRecord]) -> list[str]:
    """Warnings for a set of runs that were measured differently: several evaluation
    protocols, or several definitions of the training clock."""
    out = []
    protocols: dict[str, list[str]] = {}
    for r in runs:
        protocols.setdefault(protocol_key(r), []).append(r.source.name)
    if len(protocols) > 1:
        parts = "; ".join(
            f"{key} ({len(names)} run{'s' * (len(names) > 1)})" for key, names in protocols.items()
        )
        out.append(
            "Warning: these runs were evaluated under different protocols, so their success "
            f"rates are not comparable: {parts}."
        )
    clocks: dict[str, int] = {}
    for r in runs:
        key = "not recorded" if r.clock_version is None else f"version {r.clock_version}"
        clocks[key] = clocks.get(key, 0) + 1
    if len(clocks) > 1:
        parts = ", ".join(f"{k} ({n} runs)" for k, n in clocks.items())
        out.append(
            "Warning: the runs' training times were measured with different definitions of the "
            f"training clock ({parts}); wall times and env steps/s are not comparable."
        )
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise LegionError(f"{path}: not valid JSON: {err.msg} (line {err.lineno})") from None
    except OSError as err:
        raise LegionError(f"{path}: cannot be read: {err.strerror}") from None


def load_run(path: str | Path) -> RunRecord:
    """Read a run folder or a run summary file (``summary.json``, ``results/*/*.json``)."""
    path = Path(path)
    if not path.exists():
        raise LegionError(f"{path}: no such run folder or summary file")
    if path.is_file():
        return _summary_to_record(_read_json(path), str(path), path, None)
    if not any(path.iterdir()):
        raise LegionError(f"{path}: the folder is empty, not a run folder (no config.json)")
    if not (path / "config.json").is_file():
        raise LegionError(f"{path}: not a run folder (no config.json)")
    summary = path / "summary.json"
    if not summary.is_file():
        raise LegionError(
            f"{path}: the run has not finished (no summary.json); "
            "resume it with `legion train --resume` first"
        )
    knowledge = path / "knowledge"
    return _summary_to_record(
        _read_json(summary), str(summary), path, knowledge if knowledge.is_dir() else None
    )


def load_runs(paths: Iterable[str | Path]) -> list[RunRecord]:
    """Read every path with :func:`load_run`; a path given twice is read once."""
    seen: set[Path] = set()
    out = []
    for p in paths:
        resolved = Path(p).resolve()
        if resolved in seen:
            continue
        seen.add(resolved)
        out.append(load_run(p))
    if not out:
        raise LegionError("no runs given")
    return out


@dataclass
class RunGroup:
    """Runs of one method and setting, one per seed (seed order)."""

    agent: str
    runs: list[RunRecord]
    label: str = ""
    differs: dict[str, Any] = field(default_factory=dict)

    @property
    def first(self) -> RunRecord:
        return self.runs[0]

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]

    @property
    def slug(self) -> str:
        """A file-name-safe version of the group's label (its method's name where it has
        none), at most 40 characters: ``legion+heads`` → ``legion-heads``."""
        keep = "".join(c if c.isalnum() or c in "_" else "-" for c in self.label or self.agent)
        return "-".join(p for p in keep.split("-") if p)[:40].strip("-") or "run"


def _flatten(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _label_rank(key: str) -> tuple[int, str]:
    rank = LABEL_PRIORITY.index(key) if key in LABEL_PRIORITY else len(LABEL_PRIORITY)
    return rank, key


def group_runs(runs: Sequence[RunRecord]) -> list[RunGroup]:
    """Group runs by method, stream and setting (seeds aggregated), in order of appearance.

    Each group is labelled by its method; where several groups share a method the label
    adds the config values in which they differ (e.g. ``legion (sac.hidden=64)``). Two runs
    of one group with the same seed are an error (the same run given twice under two
    names, or a mix-up).
    """
    by_key: dict[str, RunGroup] = {}
    for run in runs:
        group = by_key.setdefault(run.group_key, RunGroup(agent=run.agent, runs=[]))
        for other in group.runs:
            if other.seed == run.seed:
                raise LegionError(
                    f"{run.source} and {other.source}: two runs of the same method and "
                    f"setting with the same seed {run.seed}"
                )
        group.runs.append(run)
    groups = list(by_key.values())
    for group in groups:
        group.runs.sort(key=lambda r: r.seed)
    for agent in {g.agent for g in groups}:
        same = [g for g in groups if g.agent == agent]
        # the task order too: a `random` stream's setting is the same for every seed while
        # its order is not, and matrices of different orders are not stacked entry by entry
        flats = [
            _flatten(g.first.setting) | {"order": ",".join(g.first.stream_tasks)} for g in same
        ]
        keys = sorted({k for f in flats for k in f}, key=_label_rank)
        varying = [
            k for k in keys if len({json.dumps(f.get(k, None), default=str) for f in flats}) > 1
        ]
        if "stream" in varying and "order" in varying:
            varying.remove("order")  # an explicit list of tasks already names the order
        for g, flat in zip(same, flats):
            g.differs = {k: flat.get(k) for k in varying}
            extra = ", ".join(f"{k}={flat.get(k)}" for k in varying[:2])
            more = ", …" if len(varying) > 2 else ""
            g.label = f"{agent} ({extra}{more})" if varying else agent
    return groups
