"""Preallocated transition storage shared by every replay policy.

:class:`ReplayBuffer` owns the arrays, the task index, the random generator and the
data-ratio recorder; a policy (``policies.py``) decides only *where* a new transition goes
(and what it evicts, :mod:`legion.replay.placement`) and *how many* transitions of each task a
batch takes. Batches are :mod:`legion.replay.batch`; the file is :mod:`legion.replay.fileformat`.
Arrays are allocated with ``np.empty``: pages the buffer has not written yet cost no memory.
"""

from __future__ import annotations

import bisect
import os
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from legion.errors import LegionError
from legion.replay.batch import Batch, bytes_per_transition
from legion.replay.fileformat import FORMAT, FORMAT_VERSION, read_state, write_state
from legion.replay.index import TaskIndex
from legion.replay.placement import Placement, check_int, check_positive, is_count
from legion.replay.ratio import DataRatio, RatioRecorder

__all__ = ["MAX_TASK_ID", "ReplayBuffer"]

MAX_TASK_ID = 2**31 - 2
"""Largest task id a buffer accepts (ids are stored as int32, ``-1`` marks an empty slot)."""


class ReplayBuffer:
    """Base class: preallocated storage, task index, random generator, ratio recorder.

    A policy subclass names itself (:attr:`policy`), picks a :class:`Placement`
    (:meth:`_make_placement`) and, to decide the batch composition, sets ``_composes`` and
    implements :meth:`_quotas`. Build buffers with :func:`legion.replay.make_buffer` or a
    policy class; this class is not meant to be instantiated directly.
    """

    policy: ClassVar[str] = ""
    _composes: bool = False  # True when _quotas decides the batch composition

    def __init__(
        self,
        obs_dim: int,
        capacity: int,
        *,
        action_dim: int = 4,
        seed: int = 0,
        record_every: int = 1000,
    ) -> None:
        self.obs_dim = check_positive(obs_dim, "obs_dim")
        self.action_dim = check_positive(action_dim, "action_dim")
        self.capacity = check_positive(capacity, "capacity")
        self.record_every = check_positive(record_every, "record_every")
        self.seed = check_int(seed, "seed")
        n, d, a = self.capacity, self.obs_dim, self.action_dim
        self._obs = np.empty((n, d), np.float32)
        self._action = np.empty((n, a), np.float32)
        self._reward = np.empty(n, np.float32)
        self._next_obs = np.empty((n, d), np.float32)
        self._terminal = np.empty(n, np.bool_)
        self._task = np.empty(n, np.int32)  # valid below self._hw; -1 marks an empty slot
        self._index = TaskIndex(n)
        self._ratio = RatioRecorder(self.record_every)
        self.rng = np.random.default_rng(self.seed)
        self._ids: list[int] = []  # known task ids, ascending (one index block each)
        self._ids_arr = np.zeros(0, np.int64)
        self._rank: dict[int, int] = {}
        self._hw = 0  # high-water mark: slots >= _hw were never written
        self._n_added = 0
        self._placement: Placement = self._make_placement()
        #: slots written since the last :meth:`take_written`, once a mirror asks for them
        #: (:meth:`track_writes`); None: every stored slot (after a load)
        self._written: list[np.ndarray] | None = None
        self._tracking = False

    def _make_placement(self) -> Placement:
        """Where new transitions go; set by each policy."""
        raise NotImplementedError

    # --------------------------------------------------------------- queries
    def __len__(self) -> int:
        """Number of stored transitions."""
        return self._index.total

    @property
    def n_added(self) -> int:
        """Transitions offered to :meth:`add`/:meth:`add_batch` so far (stored or not)."""
        return self._n_added

    @property
    def task_ids(self) -> list[int]:
        """Ids of the tasks that have stored transitions, ascending."""
        return [t for t, c in zip(self._ids, self._index.count) if c]

    def task_counts(self) -> dict[int, int]:
        """Stored transitions per task id (tasks with data only)."""
        return {t: c for t, c in zip(self._ids, self._index.count) if c}

    @property
    def nbytes(self) -> int:
        """Bytes of the storage once every slot is written (task index included)."""
        return self.capacity * bytes_per_transition(self.obs_dim, self.action_dim)

    def config(self) -> dict[str, Any]:
        """Constructor arguments (JSON-safe) that rebuild an empty buffer like this one."""
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "capacity": self.capacity,
            "record_every": self.record_every,
            "seed": self.seed,
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(obs_dim={self.obs_dim}, capacity={self.capacity}, "
            f"stored={len(self)}, tasks={self.task_counts()})"
        )

    # ------------------------------------------------------------- task ids
    def _check_task(self, task_id: Any) -> int:
        tid = check_int(task_id, "task_id")
        if not 0 <= tid <= MAX_TASK_ID:
            raise LegionError(f"task_id must be in [0, {MAX_TASK_ID}], got {tid}")
        return tid

    def _register(self, tid: int) -> int:
        """The block of ``tid``, created (with its data-ratio column) on first sight."""
        rank = self._rank.get(tid)
        if rank is not None:
            return rank
        rank = bisect.bisect_left(self._ids, tid)
        self._ids.insert(rank, tid)
        self._ids_arr = np.asarray(self._ids, dtype=np.int64)
        self._rank = {t: i for i, t in enumerate(self._ids)}
        self._index.add_block(rank)
        self._ratio.insert_task(rank, tid)
        self._on_new_block(rank)
        return rank

    def _on_new_block(self, rank: int) -> None:
        """Hook for policies that keep per-block state."""

    def _ranks_of(self, task_ids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self._ids_arr, task_ids)

    # ----------------------------------------------------------------- adding
    def add(
        self,
        obs: Any,
        action: Any,
        reward: float,
        next_obs: Any,
        terminal: bool,
        task_id: int,
    ) -> None:
        """Add one transition (``terminal``: a true termination, not a time limit)."""
        tid = self._check_task(task_id)
        obs = np.asarray(obs)
        next_obs = np.asarray(next_obs)
        action = np.asarray(action)
        if obs.shape != (self.obs_dim,) or next_obs.shape != (self.obs_dim,):
            raise LegionError(
                f"obs and next_obs must have shape ({self.obs_dim},), "
                f"got {obs.shape} and {next_obs.shape}"
            )
        if action.shape != (self.action_dim,):
            raise LegionError(f"action must have shape ({self.action_dim},), got {action.shape}")
        rank = self._register(tid)
        slot = self._claim_one(rank, tid)
        self._n_added += 1
        if slot < 0:
            return
        index = self._index
        if slot >= self._hw:
            self._hw = slot + 1
            index.insert(slot, rank)
        else:
            old = int(self._task[slot])
            if old < 0:
                index.insert(slot, rank)
            else:
                index.move(slot, self._rank[old], rank)
        self._obs[slot] = obs
        self._action[slot] = action
        self._reward[slot] = reward
        self._next_obs[slot] = next_obs
        self._terminal[slot] = terminal
        self._task[slot] = tid
        self._mark_written(np.array([slot], np.int64))

    def add_batch(
        self,
        obs: Any,
        action: Any,
        reward: Any,
        next_obs: Any,
        terminal: Any,
        task_id: Any,
    ) -> None:
        """Add ``n`` transitions at once; the result equals ``n`` calls of :meth:`add`.

        ``task_id`` is one id for all rows or an array of shape (n,). Stored contents,
        counters and evictions are exactly those of the sequential calls (the order of
        slots inside the task index may differ, and with it which slot a later random
        draw lands on).
        """
        obs = np.asarray(obs, dtype=np.float32)
        next_obs = np.asarray(next_obs, dtype=np.float32)
        action = np.asarray(action, dtype=np.float32)
        reward = np.asarray(reward, dtype=np.float32)
        terminal = np.asarray(terminal, dtype=np.bool_)
        if obs.ndim != 2:
            raise LegionError(f"obs must have shape (n, {self.obs_dim}), got {obs.shape}")
        n = obs.shape[0]
        expected = {
            "obs": (obs, (n, self.obs_dim)),
            "next_obs": (next_obs, (n, self.obs_dim)),
            "action": (action, (n, self.action_dim)),
            "reward": (reward, (n,)),
            "terminal": (terminal, (n,)),
        }
        for name, (value, shape) in expected.items():
            if value.shape != shape:
                raise LegionError(f"{name} must have shape {shape}, got {value.shape}")
        tids = np.asarray(task_id)
        if tids.ndim == 0:
            tids = np.full(n, self._check_task(tids.item()), np.int64)
        elif tids.shape != (n,) or not np.issubdtype(tids.dtype, np.integer):
            raise LegionError(f"task_id must be one integer or {n} integers, got {tids.shape}")
        else:
            tids = tids.astype(np.int64)
            if n and (tids.min() < 0 or tids.max() > MAX_TASK_ID):
                raise LegionError(f"task ids must be in [0, {MAX_TASK_ID}]")
        if n == 0:
            return
        for tid in np.unique(tids):
            self._register(int(tid))
        data = (obs, action, reward, next_obs, terminal)
        self._add_many(data, tids, self._ranks_of(tids))

    def _add_many(self, data: tuple, tids: np.ndarray, ranks: np.ndarray) -> None:
        """Claim slots for a batch and write it; policies may split the batch first."""
        slots, sel = self._claim_many(tids, ranks)
        self._n_added += tids.shape[0]
        if sel is not None:
            data = tuple(x[sel] for x in data)
            tids, ranks = tids[sel], ranks[sel]
        self._write_many(slots, tids, ranks, data)

    def _write_many(self, slots: np.ndarray, tids, ranks, data: tuple) -> None:
        """Write rows to distinct ``slots`` and update the task index."""
        m = slots.shape[0]
        if m == 0:
            return
        index = self._index
        old = np.full(m, -1, np.int64)
        low = slots < self._hw
        if low.any():
            old[low] = self._task[slots[low]]
        filled = old >= 0
        old_ranks = np.full(m, -1, np.int64)
        if filled.any():
            old_ranks[filled] = self._ranks_of(old[filled])
        moving = filled & (old_ranks != ranks)
        n_moves = int(moving.sum())
        if n_moves > max(1024, index.total // 64):
            self._task[slots] = tids
            self._hw = max(self._hw, int(slots.max()) + 1)
            self._rebuild_index()
        else:
            empty = ~filled
            if empty.any():
                e_slots, e_ranks = slots[empty], ranks[empty]
                for r in np.unique(e_ranks):
                    index.insert_many(e_slots[e_ranks == r], int(r))
            for i in np.flatnonzero(moving):
                index.move(int(slots[i]), int(old_ranks[i]), int(ranks[i]))
            self._task[slots] = tids
            self._hw = max(self._hw, int(slots.max()) + 1)
        obs, action, reward, next_obs, terminal = data
        self._obs[slots] = obs
        self._action[slots] = action
        self._reward[slots] = reward
        self._next_obs[slots] = next_obs
        self._terminal[slots] = terminal
        self._mark_written(np.asarray(slots, np.int64))

    def _rebuild_index(self) -> None:
        slots = np.flatnonzero(self._task[: self._hw] >= 0)
        self._index.rebuild(slots, self._ranks_of(self._task[slots]))

    def _evict_block(self, rank: int) -> int:
        """Drop every stored transition of one task; return how many were dropped."""
        slots = self._index.remove_block(rank)
        self._task[slots] = -1
        return int(slots.shape[0])

    def clear(self) -> None:
        """Drop every stored transition (counters of added transitions and ratio records stay)."""
        self._task[: self._hw] = -1
        self._index.clear()
        self._hw = 0
        if self._tracking:
            self._written = []  # what was written before is no longer stored
        self._placement.clear()
        self._on_clear()

    def _on_clear(self) -> None:
        """Hook: reset the policy's own state (the write position is reset here)."""

    # ---- policy hooks
    def _claim_one(self, rank: int, tid: int) -> int:
        """The slot for the next transition, or -1 to drop it; evict as needed."""
        return self._placement.claim_one(self.rng)

    def _claim_many(self, tids: np.ndarray, ranks: np.ndarray) -> tuple[np.ndarray, Any]:
        """Distinct slots for a batch and the batch rows they take (``None``: all rows)."""
        return self._placement.claim_many(tids.shape[0], self.rng)

    def _quotas(self, batch_size: int, counts: np.ndarray) -> np.ndarray | None:
        """Transitions per task for one batch (``counts``: stored per task), or ``None``
        for plain uniform sampling over the stored transitions."""
        return None

    # --------------------------------------------------------------- sampling
    def _selected_ranks(self, tasks: Any) -> np.ndarray:
        counts = self._index.count
        if tasks is None:
            if self._index.total == 0:
                raise LegionError("cannot sample from an empty replay buffer")
            return np.asarray([r for r, c in enumerate(counts) if c], dtype=np.int64)
        wanted = sorted({self._check_task(t) for t in np.atleast_1d(np.asarray(tasks)).tolist()})
        ranks = [self._rank[t] for t in wanted if t in self._rank and counts[self._rank[t]]]
        if not ranks:
            raise LegionError(f"no stored transitions of tasks {wanted} (stored: {self.task_ids})")
        return np.asarray(ranks, dtype=np.int64)

    # --------------------------------------------------- mirrors of the storage
    def track_writes(self) -> None:
        """Start recording the slots written, for a copy of the storage elsewhere
        (:class:`legion.replay.device.DeviceReplay`); the first :meth:`take_written` then
        returns every stored slot."""
        self._tracking = True
        self._written = None

    def _mark_written(self, slots: np.ndarray) -> None:
        if self._tracking and self._written is not None:
            self._written.append(slots)

    def take_written(self) -> np.ndarray:
        """The distinct slots written since the last call (every stored slot on the first call
        and after a load), ascending."""
        if self._written is None:
            slots = np.arange(self._hw, dtype=np.int64)
        elif self._written:
            slots = np.unique(np.concatenate(self._written))
        else:
            slots = np.zeros(0, np.int64)
        self._written = []
        return slots

    @property
    def high_water(self) -> int:
        """One past the highest slot ever written."""
        return self._hw

    def rows(self, slots: np.ndarray, out: Batch | None = None) -> Batch:
        """The stored rows of ``slots`` (what :meth:`sample` returns for the slots it draws)."""
        return self._gather(np.asarray(slots, np.int64), out)

    # ---------------------------------------------------------------- sampling
    def sample(
        self,
        batch_size: int,
        tasks: Any = None,
        *,
        out: Batch | None = None,
        record: bool = True,
    ) -> Batch:
        """Draw a training batch whose task composition follows the policy.

        ``tasks`` restricts the batch to these task ids (ids without stored data are
        skipped; if none has data this raises), and the policy's composition rule is then
        applied among them. With ``out`` the rows are written into its arrays (see
        :meth:`Batch.allocate`). ``record`` adds the batch's per-task counts to the
        data-ratio record (the paper's Fig. 4b). Transitions are drawn with replacement.
        """
        return self._gather(self.draw(batch_size, tasks, record=record), out)

    def draw(self, batch_size: int, tasks: Any = None, *, record: bool = True) -> np.ndarray:
        """The slots of the batch :meth:`sample` gives (the same draws of the same random
        stream), without gathering their rows."""
        b = check_positive(batch_size, "batch_size")
        index = self._index
        ranks = None if tasks is None and not self._composes else self._selected_ranks(tasks)
        quotas = None
        if ranks is not None:
            counts = np.asarray(index.count, dtype=np.int64)[ranks]
            quotas = self._quotas(b, counts)
        if quotas is None:
            if ranks is None:
                if index.total == 0:
                    raise LegionError("cannot sample from an empty replay buffer")
                pos = self.rng.integers(0, index.total, size=b)
            else:
                pos = index.positions_uniform(ranks, b, self.rng)
            if record:
                ranks_drawn = index.ranks_of_positions(pos)
                counts_by_rank = np.bincount(ranks_drawn, minlength=index.n_blocks)
        else:
            pos = index.positions_of(ranks, quotas, self.rng)
            if record:
                counts_by_rank = np.zeros(index.n_blocks, np.int64)
                counts_by_rank[ranks] = quotas
        slots = np.take(index.order, pos)
        if record:
            self._ratio.observe(counts_by_rank, self._n_added)
        return slots

    def sample_uniform(self, n: int, tasks: Any = None, *, replace: bool = True) -> Batch:
        """``n`` transitions drawn uniformly from all stored ones (or those of ``tasks``).

        Independent of the policy's batch composition and never recorded in the data
        ratio: for refitting a model on the buffer's contents (the knowledge space is
        refit on 3,000 observations drawn this way). ``replace=False`` draws distinct
        transitions (``n`` must not exceed what is stored).
        """
        n = check_positive(n, "n")
        index = self._index
        ranks = self._selected_ranks(tasks)
        available = int(np.asarray(index.count, dtype=np.int64)[ranks].sum())
        if replace:
            u = self.rng.integers(0, available, size=n)
        else:
            if n > available:
                raise LegionError(
                    f"cannot draw {n} distinct transitions, only {available} are stored"
                )
            u = self.rng.choice(available, size=n, replace=False)
        # Without ``tasks`` all blocks with data are contiguous from position 0.
        pos = u if tasks is None else index.union_positions(ranks, u)
        return self._gather(np.take(index.order, pos), None)

    def _gather(self, slots: np.ndarray, out: Batch | None) -> Batch:
        # np.take gathers rows about three times faster than fancy indexing.
        if out is None:
            return Batch(
                obs=np.take(self._obs, slots, axis=0),
                action=np.take(self._action, slots, axis=0),
                reward=np.take(self._reward, slots),
                next_obs=np.take(self._next_obs, slots, axis=0),
                terminal=np.take(self._terminal, slots),
                task=np.take(self._task, slots),
            )
        if len(out) != slots.shape[0]:
            raise LegionError(f"out holds {len(out)} rows, the batch has {slots.shape[0]}")
        np.take(self._obs, slots, axis=0, out=out.obs)
        np.take(self._action, slots, axis=0, out=out.action)
        np.take(self._reward, slots, out=out.reward)
        np.take(self._next_obs, slots, axis=0, out=out.next_obs)
        np.take(self._terminal, slots, out=out.terminal)
        np.take(self._task, slots, out=out.task)
        return out

    # ------------------------------------------------------------ data ratio
    def data_ratio(self, include_partial: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(steps, shares)`` of the recorded batches (the paper's Fig. 4b).

        ``steps`` (n_records,) is the number of transitions added when each window of
        ``record_every`` samples closed; ``shares`` (n_records, n_tasks) the fraction of the
        window's sampled transitions per task, columns in ascending task id (see
        :meth:`data_ratio_table` for the ids and raw counts). Every row sums to 1.
        """
        table = self.data_ratio_table(include_partial)
        return table.steps, table.shares

    def data_ratio_table(self, include_partial: bool = True) -> DataRatio:
        """All data-ratio records: steps, updates, task ids, counts and shares."""
        return self._ratio.table(self._n_added, include_partial)

    # ------------------------------------------------------------------ state
    def _extra_state(self) -> dict[str, Any]:
        """Policy counters (JSON-safe)."""
        return {"placement": self._placement.state()}

    def _check_extra_state(
        self, state: dict[str, Any], task_ids: list[int], high_water: int
    ) -> str | None:
        """What is wrong with a saved :meth:`_extra_state`, or ``None``."""
        placement = state.get("placement")
        expected = set(self._placement.state())
        if not isinstance(placement, dict) or set(placement) != expected:
            return f"policy_state.placement must have the keys {sorted(expected)}"
        if not all(is_count(v) for v in placement.values()):
            return "policy_state.placement values must be non-negative integers"
        return self._placement.check(placement, high_water)

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`_extra_state` (already checked by :meth:`_check_extra_state`)."""
        self._placement.load(state["placement"])

    def state_dict(self) -> dict[str, Any]:
        """The whole buffer as ``{"meta": JSON-safe dict, "arrays": {name: ndarray}}``.

        Arrays cover only the written part of the storage and are views of the live
        buffer (copy them if the buffer keeps changing before they are written).
        """
        hw, total = self._hw, self._index.total
        ratio_meta, ratio_arrays = self._ratio.state()
        meta = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "policy": self.policy,
            "config": self.config(),
            "high_water": hw,
            "n_added": self._n_added,
            "task_ids": list(self._ids),
            "policy_state": self._extra_state(),
            "rng": self.rng.bit_generator.state,
            "ratio": ratio_meta,
        }
        arrays = {
            "obs": self._obs[:hw],
            "action": self._action[:hw],
            "reward": self._reward[:hw],
            "next_obs": self._next_obs[:hw],
            "terminal": self._terminal[:hw],
            "task": self._task[:hw],
            "order": self._index.order[:total],
            **ratio_arrays,
        }
        return {"meta": meta, "arrays": arrays}

    def load_state_dict(self, state: dict[str, Any], source: str = "state") -> None:
        """Restore :meth:`state_dict` output exactly; raises :class:`LegionError` (naming
        ``source``) on a mismatched configuration or inconsistent content."""
        try:
            meta, arrays = state["meta"], state["arrays"]
            self._load(meta, arrays, source)
        except LegionError:
            raise
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            problem = f"invalid replay buffer state ({type(e).__name__}: {e})"
            raise LegionError(f"{source}: {problem}") from None

    def _load(self, meta: dict, arrays: dict, source: str) -> None:
        def bad(problem: str) -> LegionError:
            return LegionError(f"{source}: {problem}")

        if meta.get("format") != FORMAT:
            raise bad(f"not a replay buffer file (format {meta.get('format')!r})")
        if meta.get("version") != FORMAT_VERSION:
            raise bad(f"unsupported replay format version {meta.get('version')!r}")
        if meta.get("policy") != self.policy:
            raise bad(f"holds a {meta.get('policy')!r} buffer, this one is {self.policy!r}")
        theirs, ours = dict(meta["config"]), self.config()
        theirs.pop("seed", None)
        ours.pop("seed", None)
        diff = [
            f"{k}: file {theirs.get(k)!r}, buffer {v!r}"
            for k, v in ours.items()
            if theirs.get(k) != v
        ]
        if diff:
            raise bad("configuration mismatch (" + "; ".join(diff) + ")")
        hw = int(meta["high_water"])
        if not 0 <= hw <= self.capacity:
            raise bad(f"high_water {hw} outside [0, {self.capacity}]")
        d, a = self.obs_dim, self.action_dim
        shapes = {
            "obs": ((hw, d), np.float32),
            "action": ((hw, a), np.float32),
            "reward": ((hw,), np.float32),
            "next_obs": ((hw, d), np.float32),
            "terminal": ((hw,), np.bool_),
            "task": ((hw,), np.int32),
        }
        loaded = {}
        for name, (shape, dtype) in shapes.items():
            if name not in arrays:
                raise bad(f"missing array {name!r}")
            value = np.asarray(arrays[name])
            if value.shape != shape or value.dtype != dtype:
                raise bad(
                    f"array {name!r} has shape {value.shape} and dtype {value.dtype}, "
                    f"expected {shape} and {np.dtype(dtype)}"
                )
            loaded[name] = value
        ids = [int(t) for t in meta["task_ids"]]
        if ids != sorted(set(ids)) or any(not 0 <= t <= MAX_TASK_ID for t in ids):
            raise bad("task_ids must be distinct, ascending and in range")
        ids_arr = np.asarray(ids, dtype=np.int64)
        task = loaded["task"]
        filled = np.flatnonzero(task >= 0)
        if np.any(task < -1) or not np.all(np.isin(task[filled], ids_arr)):
            raise bad("array 'task' holds ids that are not among task_ids")
        order = np.asarray(arrays.get("order", np.zeros(0, np.int64)))
        if order.ndim != 1 or not np.issubdtype(order.dtype, np.integer):
            raise bad("array 'order' must be a 1-d integer array")
        if order.shape[0] != filled.shape[0]:
            raise bad(f"order lists {order.shape[0]} slots, {filled.shape[0]} are filled")
        if order.size and (order.min() < 0 or order.max() >= hw):
            raise bad("order refers to slots outside the stored range")
        if order.size and not np.array_equal(np.sort(order), filled):
            raise bad("order is not a permutation of the filled slots")
        ranks = np.searchsorted(ids_arr, task[order]) if order.size else np.zeros(0, np.int64)
        if ranks.size and np.any(np.diff(ranks) < 0):
            raise bad("order is not grouped by task")
        ratio_meta = meta["ratio"]
        k = len(ids)
        if [int(t) for t in ratio_meta["task_ids"]] != ids:
            raise bad("data-ratio columns do not match task_ids")
        scalars = {
            "n_added": meta.get("n_added"),
            "ratio.n_records": ratio_meta.get("n_records"),
            "ratio.n_samples": ratio_meta.get("n_samples"),
            "ratio.window_samples": ratio_meta.get("window_samples"),
        }
        for name, value in scalars.items():
            if not is_count(value):
                raise bad(f"{name} must be a non-negative integer, got {value!r}")
        if ratio_meta.get("record_every") != self.record_every:
            raise bad("ratio.record_every does not match the buffer's record_every")
        n_rec = ratio_meta["n_records"]
        for name, shape in (
            ("ratio_steps", (n_rec,)),
            ("ratio_updates", (n_rec,)),
            ("ratio_counts", (n_rec, k)),
            ("ratio_window", (k,)),
        ):
            if name not in arrays or np.asarray(arrays[name]).shape != shape:
                raise bad(f"array {name!r} missing or not of shape {shape}")
        policy_state = meta["policy_state"]
        if not isinstance(policy_state, dict):
            raise bad("policy_state must be a JSON object")
        problem = self._check_extra_state(policy_state, ids, hw)
        if problem:
            raise bad(problem)
        rng = np.random.default_rng()
        try:
            rng.bit_generator.state = meta["rng"]
        except (TypeError, ValueError, KeyError) as e:
            raise bad(f"invalid random generator state ({e})") from None

        # Everything checked: overwrite this buffer.
        self._hw = hw
        self._written = None  # a mirror copies everything again
        self._obs[:hw] = loaded["obs"]
        self._action[:hw] = loaded["action"]
        self._reward[:hw] = loaded["reward"]
        self._next_obs[:hw] = loaded["next_obs"]
        self._terminal[:hw] = loaded["terminal"]
        self._task[:hw] = task
        self._ids = ids
        self._ids_arr = ids_arr
        self._rank = {t: i for i, t in enumerate(ids)}
        index = self._index
        total = order.shape[0]
        index.order[:total] = order
        index.where[order] = np.arange(total, dtype=index.where.dtype)
        counts = np.bincount(ranks, minlength=k) if k else np.zeros(0, np.int64)
        index.count = [int(c) for c in counts]
        index.start = [int(s) for s in np.concatenate([[0], np.cumsum(counts)[:-1]])][:k]
        index.total = total
        self._n_added = int(meta["n_added"])
        self._ratio.load(ratio_meta, arrays)
        self.rng = rng
        self._load_extra_state(dict(policy_state))

    def save(self, path: str | os.PathLike) -> Path:
        """Write the buffer to one ``.npz`` file (arrays plus a JSON string, no pickle).

        The file is written next to ``path`` and renamed into place, so an interrupted
        save never leaves a half-written file under ``path``.
        """
        return write_state(path, self.state_dict())

    def load(self, path: str | os.PathLike) -> None:
        """Load a file written by :meth:`save` into this buffer (same policy and config)."""
        self.load_state_dict(read_state(path), source=str(path))
