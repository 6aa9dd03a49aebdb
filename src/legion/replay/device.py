"""A replay buffer's storage mirrored on the training device, batches gathered there.

On a GPU the host path samples a batch into NumPy arrays and copies every field of it to the
device for every update (``Batch.to_torch(device)``). :class:`DeviceReplay` keeps a copy of
the stored transitions on the device instead: the buffer still decides *which* transitions
form a batch (its policy, its task index, its random stream: :meth:`ReplayBuffer.draw`), so a
batch holds exactly the transitions the host path would give; only the rows stay where the
networks are. Per update, the rows written since the last batch are copied once (one copy
per field; with one update per env step, one row), then the batch's slots are sent as one
index tensor and gathered with ``index_select`` into tensors allocated once (fixed addresses,
which a captured CUDA graph needs). Host memory staged for a copy is pinned and handed back
through torch's caching host allocator, which waits for the copy before reusing it, so no
step waits on the device.

The mirror grows with the buffer's high-water mark (doubling), so a run holds on the device
what it stored, not the buffer's full capacity: the paper's 10M transitions of 12-d
observations take 1.29 GB once filled (:func:`legion.replay.batch.bytes_per_transition`).
On the CPU the same code runs against a CPU "device" (tests compare it with the host path).
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import torch

from legion.replay.batch import Batch, TorchBatch
from legion.replay.storage import ReplayBuffer

#: Values of ``replay.gather``.
GATHER = ("auto", "host", "device")


def gathers_on_device(gather: str, device: str | torch.device) -> bool:
    """Whether ``replay.gather`` puts the storage on the device: ``device``, or ``auto`` off
    the CPU."""
    if gather not in GATHER:
        raise ValueError(f"replay.gather must be one of {', '.join(GATHER)}, got {gather!r}")
    return gather == "device" or (gather == "auto" and torch.device(device).type != "cpu")


class DeviceReplay:
    """Batches of ``batch_size`` from ``buffer``, gathered on ``device``."""

    def __init__(self, buffer: ReplayBuffer, batch_size: int, device: str | torch.device) -> None:
        self.buffer = buffer
        self.batch_size = int(batch_size)
        self.device = torch.device(device)
        self._pin = self.device.type == "cuda"
        #: each field's row shape and dtype, those of the buffer's own batches
        self._fields = {
            f.name: getattr(Batch.allocate(0, buffer.obs_dim, buffer.action_dim), f.name)
            for f in fields(Batch)
        }
        self.rows = 0
        self.store = {name: self._empty(0, name) for name in self._fields}
        #: the batch every :meth:`sample` fills (the same tensors every time)
        self.batch = TorchBatch(**{n: self._empty(self.batch_size, n) for n in self._fields})
        buffer.track_writes()

    def _empty(self, n: int, name: str) -> torch.Tensor:
        like = torch.from_numpy(self._fields[name])
        return torch.empty((n, *like.shape[1:]), dtype=like.dtype, device=self.device)

    def _send(self, array: np.ndarray) -> torch.Tensor:
        """A host array on the device (through pinned memory off the CPU, without waiting)."""
        t = torch.from_numpy(np.ascontiguousarray(array))
        if self.device.type == "cpu":
            return t
        if self._pin:
            t = t.pin_memory()
        return t.to(self.device, non_blocking=self._pin)

    def _grow(self, rows: int) -> None:
        """Room for ``rows`` stored rows (doubling, keeping what is there)."""
        if rows <= self.rows:
            return
        new = min(max(rows, 2 * self.rows, 1024), self.buffer.capacity)
        for name, old in self.store.items():
            grown = self._empty(new, name)
            grown[: old.shape[0]] = old
            self.store[name] = grown
        self.rows = new

    def sync(self) -> int:
        """Copy the rows written since the last sync; returns how many."""
        slots = self.buffer.take_written()
        if slots.size == 0:
            return 0
        self._grow(max(self.buffer.high_water, int(slots.max()) + 1))
        rows = self.buffer.rows(slots)
        index = self._send(slots)
        for name, store in self.store.items():
            store.index_copy_(0, index, self._send(getattr(rows, name)))
        return int(slots.size)

    def sample(self, *, record: bool = True) -> TorchBatch:
        """The buffer's next training batch (:meth:`ReplayBuffer.draw`), gathered on the
        device into :attr:`batch`."""
        slots = self.buffer.draw(self.batch_size, record=record)
        self.sync()
        index = self._send(slots)
        for name, store in self.store.items():
            torch.index_select(store, 0, index, out=getattr(self.batch, name))
        return self.batch
