"""The four replay policies, the batch-composition rules and the factory.

============== ====================================== =====================================
policy         what is stored                         what a batch holds
============== ====================================== =====================================
perfect-memory everything (raises when full)          uniform over all stored transitions
fifo           the newest ``capacity`` transitions,   uniform over all stored transitions
               optionally only those of the
               ``capacity_tasks`` most recent tasks
reservoir      a uniform sample of everything seen    per-task quotas proportional to the
               (Vitter's algorithm R)                 stored counts, none above
                                                      ``max_task_fraction`` of the batch
balanced       reservoir (default) or FIFO            an equal share per stored task
============== ====================================== =====================================

The authors' LEGION keeps every transition of the 10M-step stream and samples uniformly
(``perfect-memory``); the per-task share of those batches falls as tasks accumulate, the
paper's Fig. 4b. Its baselines are a reservoir buffer "with a maximum data ratio of 50 %"
and perfect memory as the same reservoir with a capacity equal to the total training steps.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from legion.errors import LegionError, closest
from legion.replay.fileformat import read_state
from legion.replay.placement import AppendOnly, Placement, ReservoirR, Ring, is_count
from legion.replay.storage import ReplayBuffer

__all__ = [
    "FIFO",
    "POLICIES",
    "Balanced",
    "PerfectMemory",
    "ReplayConfig",
    "Reservoir",
    "balanced_quotas",
    "capped_quotas",
    "load_buffer",
    "make_buffer",
    "task_cap",
]


# ---------------------------------------------------------------- composition rules
def task_cap(batch_size: int, n_tasks: int, max_fraction: float) -> int:
    """Most transitions one task may take in a batch of ``batch_size`` from ``n_tasks``.

    ``max(floor(max_fraction · batch_size), ceil(batch_size / n_tasks))``: the cap binds
    whenever the other tasks can fill the rest of the batch, and is relaxed just enough
    when they cannot (one stored task takes the whole batch; two tasks under a 0.5 cap
    take half each).
    """
    return max(math.floor(max_fraction * batch_size + 1e-9), -(-batch_size // n_tasks))


def capped_quotas(
    counts: np.ndarray, batch_size: int, max_fraction: float, rng: np.random.Generator
) -> np.ndarray:
    """Per-task batch quotas proportional to ``counts`` and at most :func:`task_cap` each.

    The shares are found by water-filling: tasks whose proportional share would exceed
    the cap get exactly the cap and the remaining batch is split among the others in
    proportion to their counts. The fractional parts are rounded by systematic sampling,
    so each quota is the floor or the ceiling of its exact share, its expectation is the
    exact share, and the quotas sum to ``batch_size``. All arithmetic is on integers.
    """
    counts = [int(c) for c in counts]
    k = len(counts)
    if k == 0 or min(counts) <= 0:
        raise ValueError("capped_quotas needs at least one task, each with stored data")
    cap = task_cap(batch_size, k, max_fraction)
    quotas = [0] * k
    free = list(range(k))
    left = batch_size
    while free:
        pool = sum(counts[i] for i in free)
        capped = [i for i in free if left * counts[i] >= cap * pool]
        if not capped:
            break
        for i in capped:
            quotas[i] = cap
        free = [i for i in free if quotas[i] == 0]
        left -= cap * len(capped)
    if free and left:
        pool = sum(counts[i] for i in free)
        rems = []
        for i in free:
            quotas[i], r = divmod(left * counts[i], pool)
            rems.append(r)
        extra = left - sum(quotas[i] for i in free)
        if extra:
            # Thresholds u, u + pool, u + 2·pool, ...: task i gets one more for each
            # threshold inside its slice [C_{i-1}, C_i) of the cumulative remainders.
            u = int(rng.integers(0, pool))
            below = 0
            for i, r in zip(free, rems):
                upper = below + r
                quotas[i] += _thresholds_below(upper, u, pool) - _thresholds_below(below, u, pool)
                below = upper
    return np.asarray(quotas, dtype=np.int64)


def _thresholds_below(c: int, u: int, pool: int) -> int:
    """How many of u, u + pool, u + 2·pool, ... lie below ``c``."""
    return 0 if c <= u else (c - u + pool - 1) // pool


def balanced_quotas(n_tasks: int, batch_size: int, offset: int) -> np.ndarray:
    """``batch_size // n_tasks`` per task; the remainder goes one each to the tasks
    ``offset, offset + 1, ...`` (cyclically), so it rotates when ``offset`` does."""
    quotas = np.full(n_tasks, batch_size // n_tasks, dtype=np.int64)
    extra = batch_size % n_tasks
    if extra:
        quotas[(offset + np.arange(extra)) % n_tasks] += 1
    return quotas


# ------------------------------------------------------------------------ policies
class PerfectMemory(ReplayBuffer):
    """Keep every transition and sample uniformly (the authors' default, 10M capacity).

    Adding beyond ``capacity`` raises :class:`LegionError` (nothing is ever dropped):
    give it the total number of training steps.
    """

    policy = "perfect-memory"

    def __init__(
        self,
        obs_dim: int,
        capacity: int,
        *,
        action_dim: int = 4,
        seed: int = 0,
        record_every: int = 1000,
    ) -> None:
        super().__init__(
            obs_dim, capacity, action_dim=action_dim, seed=seed, record_every=record_every
        )

    def _make_placement(self) -> Placement:
        return AppendOnly(self.capacity)


class FIFO(ReplayBuffer):
    """First in, first out, with a capacity in transitions and/or in tasks.

    The stored transitions are exactly the most recent ``capacity_transitions`` ones,
    restricted (when ``capacity_tasks`` is given) to the ``capacity_tasks`` distinct task
    ids that were added to most recently. The first transition of a task outside that set
    evicts every transition of the least recently added task at once.

    Storage is a preallocated ring of ``capacity_transitions`` slots; with only
    ``capacity_tasks`` it is sized ``capacity_tasks × steps_per_task``. The paper's
    few-shot recall experiment ("space for data from only three tasks", 1M steps each)
    is either ``capacity_tasks=3, steps_per_task=1_000_000`` (a task's data disappears
    whole when the fourth task starts) or ``capacity_transitions=3_000_000`` alone (its
    data is overwritten gradually during the fourth task, as the paper's text describes).
    """

    policy = "fifo"

    def __init__(
        self,
        obs_dim: int,
        capacity_transitions: int | None = None,
        capacity_tasks: int | None = None,
        *,
        steps_per_task: int | None = None,
        action_dim: int = 4,
        seed: int = 0,
        record_every: int = 1000,
    ) -> None:
        if capacity_tasks is not None:
            if isinstance(capacity_tasks, bool) or int(capacity_tasks) < 1:
                raise LegionError(f"capacity_tasks must be >= 1, got {capacity_tasks!r}")
            capacity_tasks = int(capacity_tasks)
        if capacity_transitions is None:
            if capacity_tasks is None or steps_per_task is None:
                raise LegionError(
                    "fifo needs capacity_transitions, or capacity_tasks and steps_per_task"
                )
            if int(steps_per_task) < 1:
                raise LegionError(f"steps_per_task must be >= 1, got {steps_per_task!r}")
            capacity_transitions = capacity_tasks * int(steps_per_task)
        self.capacity_tasks = capacity_tasks
        self._recent: list[int] = []  # task ids, least recently added first
        super().__init__(
            obs_dim,
            capacity_transitions,
            action_dim=action_dim,
            seed=seed,
            record_every=record_every,
        )

    def _make_placement(self) -> Placement:
        return Ring(self.capacity)

    def config(self) -> dict[str, Any]:
        return {**super().config(), "capacity_tasks": self.capacity_tasks}

    def _touch(self, tid: int) -> None:
        """Mark ``tid`` as the most recent task, evicting the least recent if needed."""
        recent = self._recent
        if recent and recent[-1] == tid:
            return
        if tid in recent:
            recent.remove(tid)
            recent.append(tid)
            return
        recent.append(tid)
        while len(recent) > self.capacity_tasks:
            self._evict_block(self._rank[recent.pop(0)])

    def _claim_one(self, rank: int, tid: int) -> int:
        if self.capacity_tasks is not None:
            self._touch(tid)
        return self._placement.claim_one(self.rng)

    def _add_many(self, data: tuple, tids: np.ndarray, ranks: np.ndarray) -> None:
        if self.capacity_tasks is None:
            super()._add_many(data, tids, ranks)
            return
        # Task-level evictions happen between runs of equal task ids.
        cuts = np.flatnonzero(tids[1:] != tids[:-1]) + 1
        bounds = [0, *cuts.tolist(), tids.shape[0]]
        for a, b in zip(bounds[:-1], bounds[1:]):
            self._touch(int(tids[a]))
            super()._add_many(tuple(x[a:b] for x in data), tids[a:b], ranks[a:b])

    def _on_clear(self) -> None:
        self._recent = []

    def _extra_state(self) -> dict[str, Any]:
        return {**super()._extra_state(), "recent": list(self._recent)}

    def _check_extra_state(
        self, state: dict[str, Any], task_ids: list[int], high_water: int
    ) -> str | None:
        recent = state.get("recent")
        if not isinstance(recent, list) or not all(is_count(t) for t in recent):
            return "policy_state.recent must be a list of task ids"
        if len(set(recent)) != len(recent) or not set(recent) <= set(task_ids):
            return "policy_state.recent must hold distinct known task ids"
        if self.capacity_tasks is not None and len(recent) > self.capacity_tasks:
            return f"policy_state.recent holds more than {self.capacity_tasks} tasks"
        return super()._check_extra_state(state, task_ids, high_water)

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        super()._load_extra_state(state)
        self._recent = [int(t) for t in state["recent"]]


def _check_fraction(max_task_fraction: float | None) -> float:
    if max_task_fraction is None:
        return 1.0
    f = float(max_task_fraction)
    if not 0.0 < f <= 1.0:
        raise LegionError(f"max_task_fraction must be in (0, 1], got {max_task_fraction!r}")
    return f


class Reservoir(ReplayBuffer):
    """Reservoir sampling (Vitter's algorithm R) for storage; capped batch composition.

    Storage: after ``t`` offered transitions each of them is stored with probability
    ``min(1, capacity / t)``. Batches (with ``max_task_fraction`` below 1): per-task
    quotas proportional to the stored counts, no task above :func:`task_cap` —
    ``floor(max_task_fraction · batch)`` whenever the other tasks can fill the rest —
    rounded by :func:`capped_quotas`; each task's quota is drawn uniformly from its
    stored transitions. ``max_task_fraction=1.0`` (or ``None``, stored as 1.0) samples
    uniformly.
    With ``capacity`` at least the total steps nothing is ever dropped: the paper's
    perfect-memory baseline.
    """

    policy = "reservoir"

    def __init__(
        self,
        obs_dim: int,
        capacity: int,
        max_task_fraction: float | None = 0.5,
        *,
        action_dim: int = 4,
        seed: int = 0,
        record_every: int = 1000,
    ) -> None:
        self.max_task_fraction = _check_fraction(max_task_fraction)
        self._composes = self.max_task_fraction < 1.0
        super().__init__(
            obs_dim, capacity, action_dim=action_dim, seed=seed, record_every=record_every
        )

    def _make_placement(self) -> Placement:
        return ReservoirR(self.capacity)

    def config(self) -> dict[str, Any]:
        return {**super().config(), "max_task_fraction": self.max_task_fraction}

    def _quotas(self, batch_size: int, counts: np.ndarray) -> np.ndarray | None:
        if not self._composes:
            return None
        return capped_quotas(counts, batch_size, self.max_task_fraction, self.rng)


class Balanced(ReplayBuffer):
    """An equal share of every batch for each task with stored data.

    Each of the ``n`` tasks gets ``batch // n`` transitions; the ``batch % n`` left over
    go one each to consecutive tasks (ascending id) starting at ``k mod n`` for the
    ``k``-th sample, so they rotate deterministically. Storage is reservoir sampling
    (``storage="reservoir"``, default: old tasks stay represented) or a FIFO ring
    (``storage="fifo"``).
    """

    policy = "balanced"
    _composes = True

    def __init__(
        self,
        obs_dim: int,
        capacity: int,
        *,
        storage: str = "reservoir",
        action_dim: int = 4,
        seed: int = 0,
        record_every: int = 1000,
    ) -> None:
        if storage not in ("reservoir", "fifo"):
            raise LegionError(f"balanced storage must be 'reservoir' or 'fifo', got {storage!r}")
        self.storage = storage
        self._rotation = 0
        super().__init__(
            obs_dim, capacity, action_dim=action_dim, seed=seed, record_every=record_every
        )

    def _make_placement(self) -> Placement:
        return ReservoirR(self.capacity) if self.storage == "reservoir" else Ring(self.capacity)

    def config(self) -> dict[str, Any]:
        return {**super().config(), "storage": self.storage}

    def _quotas(self, batch_size: int, counts: np.ndarray) -> np.ndarray:
        quotas = balanced_quotas(counts.shape[0], batch_size, self._rotation % counts.shape[0])
        self._rotation += 1
        return quotas

    def _extra_state(self) -> dict[str, Any]:
        return {**super()._extra_state(), "rotation": self._rotation}

    def _check_extra_state(
        self, state: dict[str, Any], task_ids: list[int], high_water: int
    ) -> str | None:
        if not is_count(state.get("rotation")):
            return "policy_state.rotation must be a non-negative integer"
        return super()._check_extra_state(state, task_ids, high_water)

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        super()._load_extra_state(state)
        self._rotation = int(state["rotation"])


POLICIES: dict[str, type[ReplayBuffer]] = {
    "perfect-memory": PerfectMemory,
    "fifo": FIFO,
    "reservoir": Reservoir,
    "balanced": Balanced,
}
"""Policy name → class."""


# -------------------------------------------------------------------------- factory
def make_buffer(
    policy: str,
    obs_dim: int,
    capacity: int,
    *,
    action_dim: int = 4,
    capacity_tasks: int | None = None,
    max_task_fraction: float | None = None,
    storage: str | None = None,
    record_every: int = 1000,
    seed: int = 0,
) -> ReplayBuffer:
    """Build a buffer by policy name: "perfect-memory", "fifo", "reservoir" or "balanced".

    ``capacity`` is in transitions for every policy. ``capacity_tasks`` applies to fifo
    only, ``max_task_fraction`` to reservoir only (default 0.5; 1.0 samples uniformly),
    ``storage`` to balanced only (default "reservoir"); passing one to another policy
    raises :class:`LegionError`.
    """
    if policy not in POLICIES:
        hint = closest(str(policy), POLICIES)
        more = f" (did you mean {', '.join(map(repr, hint))}?)" if hint else ""
        raise LegionError(f"unknown replay policy {policy!r}{more}; valid: {', '.join(POLICIES)}")
    extras = {
        "capacity_tasks": (capacity_tasks, "fifo"),
        "max_task_fraction": (max_task_fraction, "reservoir"),
        "storage": (storage, "balanced"),
    }
    for name, (value, owner) in extras.items():
        if value is not None and policy != owner:
            raise LegionError(f"{name} applies to the {owner!r} policy only, not {policy!r}")
    common = {"action_dim": action_dim, "seed": seed, "record_every": record_every}
    if policy == "perfect-memory":
        return PerfectMemory(obs_dim, capacity, **common)
    if policy == "fifo":
        return FIFO(obs_dim, capacity, capacity_tasks, **common)
    if policy == "reservoir":
        fraction = 0.5 if max_task_fraction is None else max_task_fraction
        return Reservoir(obs_dim, capacity, fraction, **common)
    return Balanced(obs_dim, capacity, storage=storage or "reservoir", **common)


@dataclass
class ReplayConfig:
    """Replay settings of a run (presets and the command line read these fields)."""

    policy: str = "perfect-memory"
    """Replay policy: perfect-memory, fifo, reservoir or balanced."""
    capacity: int = 10_000_000
    """Storage size in transitions (perfect-memory: at least the total training steps)."""
    capacity_tasks: int | None = None
    """fifo only: keep only the transitions of this many most recent tasks (few-shot: 3)."""
    max_task_fraction: float | None = None
    """reservoir only: largest share of a batch one task may take (default 0.5)."""
    storage: str | None = None
    """balanced only: "reservoir" (default) or "fifo" storage."""
    record_every: int = 1000
    """Samples aggregated into one data-ratio record (Fig. 4b)."""
    gather: str = "auto"
    """Where training batches are gathered: host (sampled into NumPy arrays, each batch copied
    to the device), device (the storage mirrored on the device, legion.replay.device; the
    same transitions), auto (device off the CPU, host on it)."""

    def build(self, obs_dim: int, action_dim: int = 4, seed: int = 0) -> ReplayBuffer:
        """The buffer these settings describe."""
        return make_buffer(
            self.policy,
            obs_dim,
            self.capacity,
            action_dim=action_dim,
            capacity_tasks=self.capacity_tasks,
            max_task_fraction=self.max_task_fraction,
            storage=self.storage,
            record_every=self.record_every,
            seed=seed,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe copy of the fields."""
        return asdict(self)


def load_buffer(path: Any) -> ReplayBuffer:
    """Rebuild the buffer saved in ``path`` by :meth:`ReplayBuffer.save` (any policy)."""
    state = read_state(path)
    meta = state["meta"]
    try:
        policy = meta["policy"]
        config = dict(meta["config"])
        kwargs = {
            "action_dim": int(config.pop("action_dim")),
            "seed": int(config.pop("seed", 0)),
            "record_every": int(config.pop("record_every")),
        }
        obs_dim = int(config.pop("obs_dim"))
        capacity = int(config.pop("capacity"))
    except (KeyError, TypeError, ValueError) as e:
        raise LegionError(f"{path}: invalid replay metadata ({type(e).__name__}: {e})") from None
    if policy not in POLICIES:
        raise LegionError(f"{path}: unknown replay policy {policy!r}")
    try:
        buffer = make_buffer(policy, obs_dim, capacity, **kwargs, **config)
    except TypeError as e:
        raise LegionError(f"{path}: invalid replay configuration ({e})") from None
    except LegionError as e:
        raise LegionError(f"{path}: {e}") from None
    buffer.load_state_dict(state, source=str(path))
    return buffer
