"""Per-task replay: one ring buffer per task, stored as ``(task, capacity, dim)`` arrays.

Insertion copies a chunk into one task's ring (wrapping around); sampling draws
``batch_per_task`` rows uniformly from each requested task's filled part, vectorised (one
``integers`` call and one flat ``np.take`` per field), and returns task-grouped arrays
``(tasks, batch_per_task, dim)``. Memory is exactly ``tasks x capacity x bytes_per_transition``,
allocated once. ``state_dict``/``load_state_dict`` carry the data, positions and the RNG state.

The bookkeeping (positions, fill, counts, the ring's wrap) is host-side numpy for every store;
where the rows live is three hooks (``_allocate``, ``_export``, ``_import``), so
:class:`mintrl.sac.device_replay.DeviceReplay` keeps the same rings in torch tensors on the
learner's device and samples them there. Checkpoints of the two load into each other.
"""

from __future__ import annotations

import dataclasses
import hashlib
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
        k = spec.num_tasks
        self.data = self._allocate()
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

    # -- where the rows live (numpy arrays here) --------------------------------------------------
    def _allocate(self) -> dict[str, Any]:
        """One ``(tasks, capacity, ...)`` store per field of the spec, zeroed."""
        k, c = self.spec.num_tasks, self.spec.capacity
        return {name: np.zeros((k, c, *shape), dtype=dt)
                for name, (shape, dt) in self.spec.fields().items()}

    def _export(self, store: Any, rows: int) -> np.ndarray:
        """A numpy copy of ``store[:, :rows]``."""
        return store[:, :rows].copy()

    def _import(self, store: Any, rows: np.ndarray) -> None:
        """``store`` zeroed, then ``rows`` (numpy, ``(tasks, n, ...)``) as its first n rows."""
        store[...] = 0
        store[:, : rows.shape[1]] = rows

    def insert(self, task: int, batch: Mapping[str, Any]) -> None:
        """Copy ``n`` transitions of one task in (arrays with leading axis n, of the store's
        kind); validated upstream."""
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
        idx_tasks = self._sampled(tasks)
        sizes = self.size[idx_tasks]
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

    def _sampled(self, tasks: Sequence[int] | np.ndarray | None) -> np.ndarray:
        """The task ids a sample draws from (all in order for None); each must hold data."""
        n = self.spec.num_tasks
        idx_tasks = np.arange(n) if tasks is None else np.asarray(tasks)
        if idx_tasks.ndim != 1 or idx_tasks.dtype.kind not in "iu" or (
                idx_tasks.size and (idx_tasks.min() < 0 or idx_tasks.max() >= n)):
            raise ValueError(f"cannot sample: tasks must be ids in [0, {n}), got "
                             f"{np.asarray(tasks).tolist()}")  # numpy would wrap a -1
        sizes = self.size[idx_tasks]
        if np.any(sizes == 0):
            empty = idx_tasks[sizes == 0].tolist()
            raise ValueError(f"cannot sample: tasks {empty} have no transitions")
        return idx_tasks

    # -- persistence ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        rows = int(self.size.max())  # rows past the largest fill were never written
        return {
            "spec": dataclasses.asdict(self.spec),
            "data": {k: self._export(v, rows) for k, v in self.data.items()},
            "pos": self.pos.copy(),
            "size": self.size.copy(),
            "inserted": self.inserted.copy(),
            "rng": self._rng_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        saved = ReplaySpec(**state["spec"])
        if saved != self.spec:
            raise ValueError(f"replay spec mismatch: checkpoint {saved}, configured {self.spec}")
        self.check_state(state)
        for k, v in state["data"].items():
            self._import(self.data[k], np.asarray(v))
        self.pos[...] = state["pos"]
        self.size[...] = state["size"]
        self.inserted[...] = state["inserted"]
        self._set_rng_state(state["rng"])

    def check_state(self, state: Mapping[str, Any]) -> None:
        """A ValueError unless ``state`` (a :meth:`state_dict`, of this spec) holds this
        replay's fields, each ``(tasks, rows <= capacity, ...)`` of the stored shape, and
        positions and sizes within the capacity; nothing is changed."""
        if not isinstance(state.get("data"), Mapping) or set(state["data"]) != set(self.data):
            raise ValueError(f"replay fields {sorted(state.get('data') or ())}, configured "
                             f"{sorted(self.data)}")
        cap, tasks = self.spec.capacity, self.spec.num_tasks
        for k, v in state["data"].items():
            shape, want = tuple(np.shape(v)), tuple(self.data[k].shape)
            if len(shape) != len(want) or shape[0] != tasks or shape[1] > cap or shape[2:] != want[2:]:
                raise ValueError(f"replay field {k} is {shape}, not ({tasks}, <= {cap}, ...) of {want}")
        pos, size = np.asarray(state["pos"]), np.asarray(state["size"])
        if (pos.shape != (tasks,) or size.shape != (tasks,) or not np.all((pos >= 0) & (pos < cap))
                or not np.all((size >= 0) & (size <= cap))):
            raise ValueError(f"replay positions {pos.tolist()[:8]} / sizes {size.tolist()[:8]} "
                             f"are not {tasks} within a capacity of {cap}")

    def _rng_state(self) -> Any:
        return self.rng.bit_generator.state

    def _set_rng_state(self, state: Any) -> None:
        """The sampling RNG as saved; a state of another kind of replay (saved by a
        :class:`~mintrl.sac.device_replay.DeviceReplay`) reseeds from it instead."""
        if isinstance(state, dict) and "bit_generator" in state:
            self.rng.bit_generator.state = state
        else:
            self.rng = np.random.default_rng(seed_of(state))


def seed_of(state: Any) -> int:
    """A 64-bit seed derived from an RNG state of any kind (a numpy bit generator's state dict,
    a torch generator's state tensor, or :class:`DeviceReplay`'s dict holding one): the same
    state gives the same seed, different states different seeds."""
    if isinstance(state, dict) and "torch_generator" in state:
        state = state["torch_generator"]
    raw = (np.ascontiguousarray(state.numpy()).tobytes() if hasattr(state, "numpy")
           else repr(state).encode())
    return int.from_bytes(hashlib.sha256(raw).digest()[:8], "little")
