"""Per-task replay: one ring buffer per task, stored as ``(task, capacity, dim)`` arrays.

Insertion copies a chunk into one task's ring (wrapping around); sampling draws
``batch_per_task`` rows uniformly from each requested task's filled part, vectorised (one
``integers`` call and one flat ``np.take`` per field), and returns task-grouped arrays
``(tasks, batch_per_task, dim)``. Memory is exactly ``tasks x capacity x bytes_per_transition``,
allocated once. ``state_dict``/``load_state_dict`` carry the data, positions and the RNG state.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mintrl.config import require


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReplaySpec:
    """Shapes of one transition; ``goal_dim`` 0 means no goal field."""

    num_tasks: int
    capacity: int
    obs_dim: int
    act_dim: int
    goal_dim: int = 0

    def __post_init__(self) -> None:
        for name in ("num_tasks", "capacity", "obs_dim", "act_dim"):
            v = getattr(self, name)
            require(isinstance(v, int) and v >= 1, f"replay {name} must be >= 1, got {v!r}")

    def fields(self) -> dict[str, tuple[tuple[int, ...], type]]:
        f: dict[str, tuple[tuple[int, ...], type]] = {
            "obs": ((self.obs_dim,), np.float32),
            "action": ((self.act_dim,), np.float32),
            "reward": ((), np.float32),
            "next_obs": ((self.obs_dim,), np.float32),
            "terminated": ((), np.bool_),
        }
        if self.goal_dim:
            f["goal"] = ((self.goal_dim,), np.float32)
        return f

    def bytes_per_transition(self) -> int:
        return sum(int(np.prod(shape, dtype=np.int64)) * np.dtype(dt).itemsize
                   for shape, dt in self.fields().values())


class TaskReplay:
    """``num_tasks`` ring buffers of ``capacity`` transitions each."""

    def __init__(self, spec: ReplaySpec, seed: int = 0) -> None:
        self.spec = spec
        k, c = spec.num_tasks, spec.capacity
        self.data = {name: np.zeros((k, c, *shape), dtype=dt)
                     for name, (shape, dt) in spec.fields().items()}
        self.pos = np.zeros(k, dtype=np.int64)  # next write index per task
        self.size = np.zeros(k, dtype=np.int64)  # filled rows per task (<= capacity)
        self.inserted = np.zeros(k, dtype=np.int64)  # all-time insert count per task
        self.rng = np.random.default_rng(seed)

    @property
    def full(self) -> np.ndarray:
        """Per task: has the ring wrapped (every slot holds data)?"""
        return self.size == self.spec.capacity

    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.data.values())

    def insert(self, task: int, batch: Mapping[str, np.ndarray]) -> None:
        """Copy ``n`` transitions of one task in (arrays with leading axis n); validated upstream."""
        require(0 <= task < self.spec.num_tasks, f"task {task} out of range")
        n = len(batch["reward"])
        cap = self.spec.capacity
        if n > cap:  # only the newest `cap` rows survive a chunk larger than the ring
            batch = {k: v[n - cap:] for k, v in batch.items()}
            self.inserted[task] += n - cap
            n = cap
        start = int(self.pos[task])
        first = min(n, cap - start)
        for name, store in self.data.items():
            src = batch[name]
            store[task, start:start + first] = src[:first]
            if first < n:
                store[task, : n - first] = src[first:]
        self.pos[task] = (start + n) % cap
        self.size[task] = min(cap, int(self.size[task]) + n)
        self.inserted[task] += n

    def sample(self, batch_per_task: int, tasks: Sequence[int] | np.ndarray | None = None
               ) -> dict[str, np.ndarray]:
        """Uniform rows from each task's filled part: arrays ``(len(tasks), batch_per_task, ...)``.

        ``tasks`` None means every task in order (the learner's layout). Every sampled task must
        hold at least one transition.
        """
        idx_tasks = np.arange(self.spec.num_tasks) if tasks is None else np.asarray(tasks)
        sizes = self.size[idx_tasks]
        if np.any(sizes == 0):
            empty = idx_tasks[sizes == 0].tolist()
            raise ValueError(f"cannot sample: tasks {empty} have no transitions")
        rows = self.rng.integers(0, sizes[:, None], size=(len(idx_tasks), batch_per_task))
        # one flat gather per field (np.take on the (task * capacity) axis: ~3x faster than
        # 2-d fancy indexing, same rows)
        cap, u = self.spec.capacity, len(idx_tasks)
        flat = (idx_tasks[:, None] * cap + rows).ravel()
        out = {}
        for name, store in self.data.items():
            tail = store.shape[2:]
            out[name] = np.take(store.reshape(-1, *tail), flat, axis=0).reshape(u, batch_per_task,
                                                                               *tail)
        return out

    # -- persistence ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "spec": dataclasses.asdict(self.spec),
            # rows past the largest fill were never written: the filled prefix is exact
            "data": {k: v[:, : int(self.size.max())].copy() for k, v in self.data.items()},
            "pos": self.pos.copy(),
            "size": self.size.copy(),
            "inserted": self.inserted.copy(),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        saved = ReplaySpec(**state["spec"])
        if saved != self.spec:
            raise ValueError(f"replay spec mismatch: checkpoint {saved}, configured {self.spec}")
        for k, v in state["data"].items():
            self.data[k][...] = 0
            self.data[k][:, : v.shape[1]] = v
        self.pos[...] = state["pos"]
        self.size[...] = state["size"]
        self.inserted[...] = state["inserted"]
        self.rng.bit_generator.state = state["rng"]
