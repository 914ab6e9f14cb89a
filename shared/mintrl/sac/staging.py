"""Replay samples onto the learner's device without making the host wait for the device.

``Batch.from_replay(sample, device=cuda)`` copies each field from pageable memory with a
blocking ``.to(device)``: a stream synchronisation per field, so the host waits for every update
queued before it, and a GPU learner runs update after update in lock step with its host. A
:class:`Stager` packs the fields of a sample into one page-locked host buffer and issues a single
non-blocking copy; the fields are contiguous slices of the copy on the device. Buffers are used
in turn (``slots``, two by default), and before one is written again the host waits on the event
recorded after its copy, which finished long before (one update earlier); there is no other wait.

On a CPU the learner takes ``Batch.from_replay``'s zero-copy batch; ``pack=True`` runs the same
packing into the same rotating buffers there (without page-locked memory or events; the batch is
a copy of the buffer), and its batches equal ``Batch.from_replay``'s (tested), so the CUDA path
differs only in where the buffer lives and when the copy completes.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from mintrl.sac.learning import SAMPLE_FIELDS, Batch


class _Slot:
    def __init__(self) -> None:
        self.host: torch.Tensor | None = None
        self.copied: torch.cuda.Event | None = None  # recorded after this slot's last copy


class Stager:
    """``batch(sample, tasks)``: a replay sample as a :class:`Batch` on ``device``. On CUDA it
    is packed and copied as above; on a CPU it is ``Batch.from_replay`` (no copy at all) unless
    ``pack`` asks for the packed path (which the tests compare with it)."""

    def __init__(self, device: torch.device | str, pack: bool | None = None,
                 slots: int = 2) -> None:
        self.device = torch.device(device)
        self.pinned = self.device.type == "cuda"
        self.pack = self.pinned if pack is None else pack
        self._slots = [_Slot() for _ in range(max(1, slots))]
        self._next = 0

    def batch(self, sample: Mapping[str, np.ndarray], tasks: np.ndarray | None = None) -> Batch:
        """The :class:`Batch` of a :meth:`TaskReplay.sample` result (and the task ids it drew
        from), on the device, in one copy."""
        if not self.pack:
            return Batch.from_replay(sample, tasks=tasks, device=self.device)
        names = [n for n in SAMPLE_FIELDS if n in sample]
        parts = [np.asarray(sample[n]) for n in names]
        if tasks is not None:  # task ids < 2**24: exact in float32, cast back on the device
            names.append("tasks")
            parts.append(np.asarray(tasks))
        offsets = packed_offsets(parts)
        host, slot = self._host(offsets[-1])
        pack(parts, offsets, host.numpy())
        if self.pinned:
            dev = host.to(self.device, non_blocking=True)
            slot.copied = torch.cuda.Event()  # the buffer is free again once this copy has run
            slot.copied.record(torch.cuda.current_stream(self.device))  # the copy's stream
        else:  # a CPU (tests): a clone, as the slot is written again
            dev = host.clone()
        fields = dict(zip(names, unpack(dev, parts, offsets), strict=True))
        task = fields.pop("tasks").to(torch.int64) if tasks is not None else None
        return Batch.from_fields(fields, task)

    def _host(self, total: int) -> tuple[torch.Tensor, _Slot]:
        """The next slot's buffer of ``total`` floats (grown when too small), once the copy
        that last read it has completed."""
        slot = self._slots[self._next]
        self._next = (self._next + 1) % len(self._slots)
        if slot.copied is not None:
            slot.copied.synchronize()  # its copy of ``slots`` batches ago is long done
        if slot.host is None or slot.host.numel() < total:
            slot.host = torch.empty(total, dtype=torch.float32, pin_memory=self.pinned)
        return slot.host[:total], slot


def packed_offsets(parts: Sequence[np.ndarray]) -> list[int]:
    """Where each part starts in one flat float32 buffer holding them all, and its total."""
    return list(itertools.accumulate((p.size for p in parts), initial=0))


def pack(parts: Sequence[np.ndarray], offsets: Sequence[int], flat: np.ndarray) -> None:
    """Every part, flattened and cast to float32 (bool, int -> float32), at its offset."""
    for part, lo, hi in zip(parts, offsets[:-1], offsets[1:], strict=True):
        np.copyto(flat[lo:hi], part.reshape(-1), casting="unsafe")


def unpack(flat: torch.Tensor, parts: Sequence[np.ndarray], offsets: Sequence[int]
           ) -> list[torch.Tensor]:
    """The parts as views of the packed ``flat`` (float32, in the parts' shapes)."""
    return [flat[lo:hi].view(p.shape)
            for p, lo, hi in zip(parts, offsets[:-1], offsets[1:], strict=True)]


def to_device(parts: Sequence[np.ndarray], device: torch.device) -> list[torch.Tensor]:
    """``parts`` packed into one float32 buffer, as views of it on ``device``. On CUDA the
    buffer is a fresh page-locked one and the copy non-blocking: torch's caching host allocator
    hands that buffer out again only once the copy has run (it records an event on the copy),
    so the host never waits here. On a CPU the packed buffer is the result (one copy)."""
    offsets = packed_offsets(parts)
    cuda = device.type == "cuda"
    host = torch.empty(offsets[-1], dtype=torch.float32, pin_memory=cuda)
    pack(parts, offsets, host.numpy())
    return unpack(host.to(device, non_blocking=True) if cuda else host, parts, offsets)
