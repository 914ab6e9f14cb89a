"""Per-task replay held on the learner's device and sampled there: no batch crosses to it.

A GPU learner with the host replay (:class:`mintrl.replay.TaskReplay`) pays, every update, for
drawing the batch on the host (index arithmetic and five gathers, ~0.27 ms on this project's
CPU) and for copying it over (:class:`~mintrl.sac.staging.Stager`). At the H100 target of 2,000
updates/s that is half of the 0.5 ms an update may take. :class:`DeviceReplay` keeps the same
rings (``(tasks, capacity, ...)``, the same dtypes, so exactly ``capacity x bytes per
transition`` of device memory) as torch tensors on the device:

- ``insert`` (the ingest thread, under the learner's lock): the chunk's fields packed into one
  page-locked buffer, one non-blocking copy, then device-side copies into the ring slots. The
  copies are queued on the stream the updates run on, after every sample queued before them,
  so an update never reads a row that a later insert overwrites.
- ``sample_batch``: rows drawn on the device (``torch.rand`` scaled by each task's fill, kept
  on the device and updated with a scalar fill on insert), one ``index_select`` per field, the
  :class:`~mintrl.sac.learning.Batch` returned as is: contiguous fields, laid out as the
  Stager's batches (the update, compiled or replayed as CUDA graphs, sees the layout it always
  has). The host launches about a dozen kernels and reads nothing back.

  Not chosen: the float fields side by side in one ``(tasks, capacity, 83)`` tensor, gathered
  at once (two gathers instead of five; six with goals). Its batch fields are strided views
  (rows 332 bytes apart, not 16-byte aligned), and the update fed with them ran 1.8-2.8 ms
  slower in three alternating ``bench loop`` pairs on this project's CPU (BENCHMARKS.md), for a
  draw no faster than that of contiguous fields would need; nothing here can tell what such
  views cost a GPU's kernels.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from mintrl.config import require
from mintrl.replay import ReplaySpec, TaskReplay, seed_of
from mintrl.sac.learning import Batch
from mintrl.sac.staging import to_device

_DTYPES = {np.dtype(np.float32): torch.float32, np.dtype(np.bool_): torch.bool}
_NUMPY = {t: d for d, t in _DTYPES.items()}


class DeviceReplay(TaskReplay):
    """``num_tasks`` ring buffers of ``capacity`` transitions each, on ``device``."""

    def __init__(self, spec: ReplaySpec, device: torch.device | str, seed: int = 0) -> None:
        self.device = torch.device(device)
        try:
            super().__init__(spec, seed)
        except torch.OutOfMemoryError as e:
            gib = spec.num_tasks * spec.capacity * spec.bytes_per_transition() / 2**30
            raise ValueError(f"a replay of {gib:.2f} GiB does not fit on {self.device} "
                             f"({e}); keep it on the host (--replay-on host) or lower "
                             "--capacity") from None
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(int(seed))
        self._fill = torch.zeros(spec.num_tasks, dtype=torch.float64, device=self.device)
        # every task's first flat row: the offsets of a draw of all tasks, made once
        self._firsts = torch.arange(spec.num_tasks, device=self.device) * spec.capacity

    def _allocate(self) -> dict[str, torch.Tensor]:
        """One ``(tasks, capacity, ...)`` tensor per field, the host replay's shapes and dtypes
        (so each gathered field is contiguous, laid out as the Stager's batches are)."""
        k, c = self.spec.num_tasks, self.spec.capacity
        return {name: torch.zeros((k, c, *shape), dtype=_DTYPES[np.dtype(dt)], device=self.device)
                for name, (shape, dt) in self.spec.fields().items()}

    def _export(self, store: torch.Tensor, rows: int) -> np.ndarray:
        """Task by task (each slice contiguous: no device-side copy of a whole field, which
        a full MT50 ring would need 0.8 GB of device memory for)."""
        out = np.empty((store.shape[0], rows, *store.shape[2:]), dtype=_NUMPY[store.dtype])
        for t in range(store.shape[0]):
            out[t] = store[t, :rows].cpu().numpy()
        return out

    def _import(self, store: torch.Tensor, rows: np.ndarray) -> None:
        store.zero_()
        for t in range(store.shape[0]):  # task by task, as _export
            store[t, : rows.shape[1]].copy_(torch.from_numpy(np.ascontiguousarray(rows[t])))

    def insert(self, task: int, batch: Mapping[str, Any]) -> None:
        """Copy ``n`` transitions of one task in (numpy arrays with leading axis n)."""
        require(0 <= task < self.spec.num_tasks, f"task {task} out of range")
        names = list(batch)
        # one packed float32 copy (on CUDA non-blocking); the ring's copy casts bool back
        fields = to_device([np.asarray(batch[n]) for n in names], self.device)
        growing = not self.full[task]
        super().insert(task, dict(zip(names, fields, strict=True)))
        if growing:  # fill_ with a scalar: no copy from the host, nothing waits
            self._fill[task:task + 1].fill_(float(self.size[task]))

    def sample_batch(self, batch_per_task: int, tasks: Sequence[int] | np.ndarray | None = None
                     ) -> Batch:
        """Uniform rows from each task's filled part, as a :class:`Batch` on the device
        (``tasks`` None: every task in order; else the task ids, which must hold data)."""
        return Batch.from_fields(*self._gather(batch_per_task, tasks))

    def sample(self, batch_per_task: int, tasks: Sequence[int] | np.ndarray | None = None
               ) -> dict[str, np.ndarray]:
        """The same draw as host numpy arrays, as :meth:`TaskReplay.sample` gives them (tests
        and tools: it reads the device)."""
        fields, _ = self._gather(batch_per_task, tasks)
        return {k: v.cpu().numpy() for k, v in fields.items()}

    def _gather(self, batch_per_task: int, tasks: Sequence[int] | np.ndarray | None
                ) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
        idx = self._sampled(tasks)
        if tasks is None:  # every task: the fills and offsets as they stand
            task, fill, firsts = None, self._fill, self._firsts
        else:
            task = self._ids(idx)
            fill, firsts = self._fill.index_select(0, task), task * self.spec.capacity
        u = len(idx)
        draw = torch.rand((u, batch_per_task), generator=self.gen, device=self.device,
                          dtype=torch.float64)
        rows = (draw * fill[:, None]).long()  # < fill: exact
        flat = (firsts[:, None] + rows).reshape(-1)
        fields = {name: store.view(-1, *store.shape[2:]).index_select(0, flat)
                  .view(u, batch_per_task, *store.shape[2:])
                  for name, store in self.data.items()}
        return fields, task

    def _ids(self, idx: np.ndarray) -> torch.Tensor:
        ids = torch.from_numpy(idx.astype(np.int64))
        if self.device.type == "cuda":
            return ids.pin_memory().to(self.device, non_blocking=True)
        return ids

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        self._fill.copy_(torch.from_numpy(self.size.astype(np.float64)))

    def _rng_state(self) -> Any:
        return {"torch_generator": self.gen.get_state(), "device": self.device.type}

    def _set_rng_state(self, state: Any) -> None:
        """The generator as saved by a device replay on the same kind of device; otherwise
        (a host replay's numpy state, or a generator of another device type, whose state does
        not fit this one) reseeded from that state."""
        if isinstance(state, dict) and state.get("device") == self.device.type:
            self.gen.set_state(state["torch_generator"])
        else:
            self.gen.manual_seed(seed_of(state) % 2**63)
