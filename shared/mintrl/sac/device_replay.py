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
  on the device and updated with a scalar fill on insert) and gathered in two ``index_select``
  calls: the float fields of a transition are laid out side by side in one
  ``(tasks, capacity, width)`` float32 tensor (``data[name]`` are column views of it), the
  ``terminated`` flags in a bool tensor of their own. The fields of the
  :class:`~mintrl.sac.learning.Batch` are column views of the one gathered float matrix. The host
  launches about ten kernels and reads nothing back.

Positions, fills and counts stay host-side numpy (the base class's bookkeeping, what pacing
and metrics read). The sampling RNG is a torch generator on the device, so its draws differ
from the host replay's (both uniform); checkpoints hold the rows as numpy, so a checkpoint of
either replay loads into the other (the RNG reseeded from the other kind's state). On a CPU the
same class runs (tensors in host memory; the tests use it there).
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
        self._all = torch.arange(spec.num_tasks, device=self.device)

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.data.values())  # views: exact

    def _allocate(self) -> dict[str, torch.Tensor]:
        """The float fields as column views of one ``(tasks, capacity, width)`` tensor (one
        gather draws them all), the bool ones as their own tensors: the same bytes as the
        host replay's arrays."""
        k, c = self.spec.num_tasks, self.spec.capacity
        fields = self.spec.fields()
        self._columns: dict[str, tuple[int, int]] = {}  # float field -> (first column, width)
        for name, (shape, dt) in fields.items():
            if np.dtype(dt) == np.float32:
                lo = sum(w for _, w in self._columns.values())
                self._columns[name] = (lo, int(np.prod(shape, dtype=np.int64)))
        width = sum(w for _, w in self._columns.values())
        self.packed = torch.zeros((k, c, width), dtype=torch.float32, device=self.device)
        data: dict[str, torch.Tensor] = {}
        for name, (shape, dt) in fields.items():
            if name in self._columns:
                data[name] = self._view(self.packed, name, shape)
            else:
                data[name] = torch.zeros((k, c, *shape), dtype=_DTYPES[np.dtype(dt)],
                                         device=self.device)
        return data

    def _view(self, packed: torch.Tensor, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """Float field ``name`` (of per-row ``shape``) as a view of ``packed`` (..., width)."""
        lo, w = self._columns[name]
        cols = packed[..., lo:lo + w]
        return cols.view(*packed.shape[:-1], *shape) if shape else cols[..., 0]

    def _export(self, store: torch.Tensor, rows: int) -> np.ndarray:
        return store[:, :rows].cpu().numpy().copy()

    def _import(self, store: torch.Tensor, rows: np.ndarray) -> None:
        store.zero_()
        store[:, : rows.shape[1]] = torch.from_numpy(np.ascontiguousarray(rows)).to(self.device)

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
        if tasks is None:
            ids, task = self._all, None
        else:
            ids = task = self._ids(idx)
        u, cap = len(idx), self.spec.capacity
        draw = torch.rand((u, batch_per_task), generator=self.gen, device=self.device,
                          dtype=torch.float64)
        rows = (draw * self._fill.index_select(0, ids)[:, None]).long()  # < fill: exact
        flat = (ids[:, None] * cap + rows).reshape(-1)
        width = self.packed.shape[2]
        gathered = self.packed.view(-1, width).index_select(0, flat).view(u, batch_per_task, width)
        fields: dict[str, torch.Tensor] = {}
        for name, store in self.data.items():
            shape = tuple(store.shape[2:])
            fields[name] = (self._view(gathered, name, shape) if name in self._columns else
                            store.view(-1, *shape).index_select(0, flat)
                            .view(u, batch_per_task, *shape))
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
        return {"torch_generator": self.gen.get_state()}

    def _set_rng_state(self, state: Any) -> None:
        if isinstance(state, dict) and "torch_generator" in state:
            self.gen.set_state(state["torch_generator"])
        else:  # a host replay's numpy state
            self.gen.manual_seed(seed_of(state) % 2**63)
