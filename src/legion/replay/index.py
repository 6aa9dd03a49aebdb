"""A permutation of the filled storage slots, grouped into one contiguous block per task.

Every policy needs to draw transitions of chosen tasks (the reservoir's per-task cap,
balanced batches, ``sample(tasks=[...])``) in O(batch) time. :class:`TaskIndex` keeps
``order``, a permutation of the filled slots in which the slots of each task form one
contiguous block, blocks sorted by ascending task id, plus ``where`` (slot → position in
``order``). Drawing ``k`` transitions of a task is then ``order[start + randint(count)]``.

Changing the task of one slot moves one element per block lying between the old and the
new block, so an update costs O(number of tasks between them) and usually O(1): in a
lifelong stream almost all writes go to the newest task. Large changes are applied in
bulk (vectorised block shifts, or a full rebuild with a radix sort).

Memory: two integers per slot (``int32`` below 2**31 slots), 8 B per transition.
"""

from __future__ import annotations

import numpy as np

__all__ = ["TaskIndex"]


class TaskIndex:
    """Filled slots grouped by task; see the module docstring.

    ``rank`` arguments are block numbers (the position of the task id among the known ids,
    ascending). Blocks are created with :meth:`add_block` and never removed, so a task
    whose data was evicted keeps an empty block.
    """

    def __init__(self, capacity: int) -> None:
        dtype = np.int32 if capacity < 2**31 else np.int64
        self.capacity = int(capacity)
        self.order = np.empty(capacity, dtype=dtype)
        self.where = np.empty(capacity, dtype=dtype)
        self.start: list[int] = []
        self.count: list[int] = []
        self.total = 0

    # ------------------------------------------------------------------ blocks
    @property
    def n_blocks(self) -> int:
        return len(self.count)

    def add_block(self, rank: int) -> None:
        """Insert an empty block at position ``rank`` (later blocks shift up by one rank)."""
        pos = self.start[rank] if rank < len(self.start) else self.total
        self.start.insert(rank, pos)
        self.count.insert(rank, 0)

    def clear(self) -> None:
        """Empty every block (the blocks themselves stay)."""
        self.total = 0
        self.start = [0] * len(self.start)
        self.count = [0] * len(self.count)

    def block(self, rank: int) -> np.ndarray:
        """The slots of one block (a view)."""
        s = self.start[rank]
        return self.order[s : s + self.count[rank]]

    # --------------------------------------------------------- single updates
    def insert(self, slot: int, rank: int) -> None:
        """Add an empty slot to block ``rank``."""
        order, where, start, count = self.order, self.where, self.start, self.count
        hole = self.total
        for q in range(len(count) - 1, rank, -1):
            s = start[q]
            if count[q]:
                x = order[s]
                order[hole] = x
                where[x] = hole
            hole = s
            start[q] = s + 1
        order[hole] = slot
        where[slot] = hole
        count[rank] += 1
        self.total += 1

    def remove(self, slot: int, rank: int) -> None:
        """Remove a slot from block ``rank`` (the slot becomes empty)."""
        order, where, start, count = self.order, self.where, self.start, self.count
        p = int(where[slot])
        last = start[rank] + count[rank] - 1
        x = order[last]
        order[p] = x
        where[x] = p
        count[rank] -= 1
        hole = last
        for q in range(rank + 1, len(count)):
            c = count[q]
            if c:
                x = order[hole + c]
                order[hole] = x
                where[x] = hole
            start[q] = hole
            hole += c
        self.total -= 1

    def move(self, slot: int, old: int, new: int) -> None:
        """Move a filled slot from block ``old`` to block ``new``."""
        if old == new:
            return
        order, where, start, count = self.order, self.where, self.start, self.count
        p = int(where[slot])
        if old < new:
            # Swap the slot to the end of its block, then walk the hole right.
            last = start[old] + count[old] - 1
            x = order[last]
            order[p] = x
            where[x] = p
            count[old] -= 1
            hole = last
            for q in range(old + 1, new):
                c = count[q]
                if c:
                    x = order[hole + c]
                    order[hole] = x
                    where[x] = hole
                start[q] = hole
                hole += c
            start[new] = hole
        else:
            # Swap the slot to the front of its block, then walk the hole left.
            first = start[old]
            x = order[first]
            order[p] = x
            where[x] = p
            start[old] = first + 1
            count[old] -= 1
            hole = first
            for q in range(old - 1, new, -1):
                s = start[q]
                if count[q]:
                    x = order[s]
                    order[hole] = x
                    where[x] = hole
                hole = s
                start[q] = s + 1
        order[hole] = slot
        where[slot] = hole
        count[new] += 1

    # ----------------------------------------------------------- bulk updates
    def insert_many(self, slots: np.ndarray, rank: int) -> None:
        """Add ``len(slots)`` empty slots to block ``rank`` (vectorised block shifts)."""
        m = int(slots.shape[0])
        if m == 0:
            return
        order, where, start, count = self.order, self.where, self.start, self.count
        for q in range(len(count) - 1, rank, -1):
            s, c = start[q], count[q]
            k = min(m, c)
            if k:
                dst = s + max(c, m)
                moved = order[s : s + k].copy()
                order[dst : dst + k] = moved
                where[moved] = np.arange(dst, dst + k, dtype=where.dtype)
            start[q] = s + m
        base = start[rank] + count[rank]
        order[base : base + m] = slots
        where[slots] = np.arange(base, base + m, dtype=where.dtype)
        count[rank] += m
        self.total += m

    def remove_block(self, rank: int) -> np.ndarray:
        """Empty block ``rank``; return a copy of the slots it held."""
        order, where, start, count = self.order, self.where, self.start, self.count
        gap_start, c = start[rank], count[rank]
        slots = order[gap_start : gap_start + c].copy()
        if c == 0:
            return slots
        count[rank] = 0
        for q in range(rank + 1, len(count)):
            s, cq = start[q], count[q]
            k = min(c, cq)
            if k:
                moved = order[s + cq - k : s + cq].copy()
                order[s - c : s - c + k] = moved
                where[moved] = np.arange(s - c, s - c + k, dtype=where.dtype)
            start[q] = s - c
        self.total -= c
        return slots

    def rebuild(self, slots: np.ndarray, ranks: np.ndarray) -> None:
        """Rebuild from scratch: ``slots`` are all filled slots, ``ranks`` their blocks.

        Slots keep their relative order inside a block (stable sort), so a rebuild of an
        index built from slots in ascending order reproduces it exactly.
        """
        n_blocks = len(self.count)
        perm = np.argsort(ranks, kind="stable")
        n = int(slots.shape[0])
        self.order[:n] = slots[perm]
        self.where[self.order[:n]] = np.arange(n, dtype=self.where.dtype)
        counts = np.bincount(ranks, minlength=n_blocks) if n else np.zeros(n_blocks, np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if n_blocks else counts
        self.count = [int(c) for c in counts]
        self.start = [int(s) for s in starts]
        self.total = n

    # ------------------------------------------------------------- queries
    def positions_of(self, ranks: np.ndarray, quotas: np.ndarray, rng: np.random.Generator):
        """``quotas[i]`` uniform positions (with replacement) in block ``ranks[i]``, grouped."""
        start = np.asarray(self.start, dtype=np.int64)[ranks]
        count = np.asarray(self.count, dtype=np.int64)[ranks]
        return np.repeat(start, quotas) + rng.integers(0, np.repeat(count, quotas))

    def positions_uniform(self, ranks: np.ndarray, n: int, rng: np.random.Generator):
        """``n`` uniform positions (with replacement) over the union of blocks ``ranks``."""
        total = int(np.asarray(self.count, dtype=np.int64)[ranks].sum())
        return self.union_positions(ranks, rng.integers(0, total, size=n))

    def union_positions(self, ranks: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Map offsets ``u`` into the concatenation of blocks ``ranks`` to positions."""
        start = np.asarray(self.start, dtype=np.int64)[ranks]
        count = np.asarray(self.count, dtype=np.int64)[ranks]
        ends = np.cumsum(count)
        b = np.searchsorted(ends, u, side="right")
        return start[b] + u - (ends[b] - count[b])

    def ranks_of_positions(self, pos: np.ndarray) -> np.ndarray:
        """The block of each position in ``order``."""
        ends = np.cumsum(np.asarray(self.count, dtype=np.int64))
        return np.searchsorted(ends, pos, side="right")
