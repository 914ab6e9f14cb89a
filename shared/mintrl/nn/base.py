"""The common machinery of every task-conditioned network: spec, parameters, batching.

A network kind only declares its parameters (``_build``); its math lives in
:mod:`mintrl.nn.functional`. ``TaskNet`` provides the contract every kind shares:

- ``net(x, task)``: any batch, tasks in any order; rows are packed into task groups (a sort and
  one scatter, no Python loop over tasks), run as batched matrix products, and unpacked;
- ``net.forward_grouped(xg, cond=None)``: the learner's fast path, ``xg`` already
  ``(tasks, batch_per_task, in_dim)`` with every task in order: no gather, no copy;
- ``shared_parameters()`` / ``task_parameters()``;
- ``export()`` / ``net_spec()``: what the params message carries to the numpy policy.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch import nn

from mintrl.config import require
from mintrl.nn import functional


@dataclasses.dataclass(frozen=True, kw_only=True)
class NetSpec:
    """The ``make_net`` arguments of one network (sent in params messages as ``net``)."""

    kind: str
    in_dim: int
    out_dim: int
    num_tasks: int
    hidden: int
    depth: int
    goal_dim: int = 0
    gen_hidden: int = 32
    task_embed: int = 32
    seed: int = 0

    def __post_init__(self) -> None:
        require(self.kind in functional.FORWARD,
                f"unknown network kind {self.kind!r}; known: {', '.join(functional.KINDS)}")
        for name in ("in_dim", "out_dim", "num_tasks", "hidden", "depth", "gen_hidden",
                     "task_embed"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1,
                    f"{name} must be a positive integer, got {value!r}")
        goal = self.kind in functional.GOAL_KINDS
        require(not goal or self.goal_dim >= 1,
                f"kind {self.kind!r} needs goal_dim >= 1, got {self.goal_dim!r}")

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def uniform(shape: tuple[int, ...], fan_in: int, gen: torch.Generator | None = None) -> torch.Tensor:
    """PyTorch's nn.Linear initialisation: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(fan_in)
    return (torch.rand(shape, generator=gen) * 2.0 - 1.0) * bound


def identity_stack(num: int, dim: int) -> torch.Tensor:
    return torch.eye(dim).expand(num, dim, dim).clone()


class TaskNet(nn.Module):
    """Base class of every network kind (see the module docstring)."""

    def __init__(self, spec: NetSpec) -> None:
        super().__init__()
        self.spec = spec
        self.params = nn.ParameterDict()
        self._per_task: list[str] = []  # first axis is the task
        self._generators: list[str] = []  # produce per-task values, not indexed by task
        self._fixed: list[str] = []
        self._forward = functional.FORWARD[spec.kind]
        self._build()

    # -- construction ---------------------------------------------------------------------------
    def _build(self) -> None:
        raise NotImplementedError

    def _add(self, name: str, value: torch.Tensor, *, per_task: bool,
             generator: bool = False) -> None:
        self.params[name] = nn.Parameter(value.float().contiguous())
        if per_task:
            self._per_task.append(name)
        elif generator:
            self._generators.append(name)

    def _add_fixed(self, name: str, shape: tuple[int, ...],
                   make: Callable[[], np.ndarray]) -> None:
        """A per-task tensor that is not learned (regenerated on the numpy side from the spec).

        On the meta device (parameter counting) only its shape is made.
        """
        if torch.empty(0).device.type == "meta":
            value = torch.empty(shape)
        else:
            value = torch.from_numpy(make()).float().contiguous()
        self.register_buffer(name, value, persistent=False)
        self._fixed.append(name)

    def _add_linear(self, name: str, fan_in: int, fan_out: int, *, per_task: int = 0,
                    fan_in_init: int | None = None) -> None:
        """Weight ``W<name>`` (fan_out, fan_in) and bias ``b<name>``; stacked if ``per_task``."""
        lead = (per_task,) if per_task else ()
        fi = fan_in_init or fan_in
        self._add(f"W{name}", uniform((*lead, fan_out, fan_in), fi), per_task=bool(per_task))
        self._add(f"b{name}", uniform((*lead, fan_out), fi), per_task=bool(per_task))

    def _add_trunk(self, per_task: int = 0) -> None:
        """Hidden layers ``W1..W_depth`` and the output layer ``Wout``."""
        s = self.spec
        dims = [s.in_dim] + [s.hidden] * s.depth
        for layer in range(1, s.depth + 1):
            self._add_linear(str(layer), dims[layer - 1], dims[layer], per_task=per_task)
        self._add_linear("out", s.hidden, s.out_dim, per_task=per_task)

    def layer_dims(self) -> list[int]:
        """Width of the activation entering each shared linear layer (0 .. depth)."""
        return [self.spec.in_dim] + [self.spec.hidden] * self.spec.depth

    # -- parameters -----------------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = dict(self.params.items())
        for name in self._fixed:
            out[name] = getattr(self, name)
        return out

    def task_parameters(self) -> Iterator[nn.Parameter]:
        """Per-task and task-generator parameters."""
        names = {*self._per_task, *self._generators}
        return (p for n, p in self.params.items() if n in names)

    def shared_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters every task uses."""
        names = {*self._per_task, *self._generators}
        return (p for n, p in self.params.items() if n not in names)

    def per_task_names(self) -> list[str]:
        """Tensors whose first axis is the task (the numpy policy slices hosted tasks out)."""
        return [*self._per_task, *self._fixed]

    def net_spec(self) -> dict[str, Any]:
        return {**self.spec.as_dict(), "per_task": self.per_task_names()}

    def export(self) -> dict[str, np.ndarray]:
        """Learned tensors as float32 numpy arrays (fixed ones are rebuilt from the spec)."""
        return {n: p.detach().to("cpu", torch.float32).numpy().copy()
                for n, p in self.params.items()}

    # -- forward --------------------------------------------------------------------------------
    def forward_grouped(self, xg: torch.Tensor, cond: torch.Tensor | None = None,
                        ops: Any = None) -> torch.Tensor:
        """``xg``: (U, B, in_dim) task-grouped; ``cond``: None (all tasks in order), task ids (U,),
        or goals (U, goal_dim) for goal kinds. Returns (U, B, out_dim). ``ops``: the primitive
        operations to compute with (default torch's; see :mod:`mintrl.nn.functional`)."""
        _check_grouped(self.spec, xg, cond)
        return self._forward(self.tensors(), xg, cond, self.spec.depth, ops=ops)

    def forward(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """``x``: (N, in_dim); ``task``: int64 (N,) ids, or float (N, goal_dim) goals."""
        s = self.spec
        if x.ndim != 2 or x.shape[1] != s.in_dim:
            raise ValueError(f"x must have shape (N, {s.in_dim}), got {tuple(x.shape)}")
        if s.kind in functional.GOAL_KINDS:
            cond_rows, group = _unique_goals(task, x.shape[0], s.goal_dim)
        else:
            group = _check_task_ids(task, x.shape[0], s.num_tasks)
            cond_rows = None
        order, uniq, slot, pos, width = _pack_index(group)
        xg = x.new_zeros(len(uniq), width, s.in_dim)
        xg[slot, pos] = x[order]
        cond = uniq if cond_rows is None else cond_rows[uniq]
        yg = self._forward(self.tensors(), xg, cond, s.depth)
        y = x.new_empty(x.shape[0], s.out_dim)
        y[order] = yg[slot, pos]
        return y


def _check_task_ids(task: torch.Tensor, n: int, num_tasks: int) -> torch.Tensor:
    if task.dtype != torch.int64 or task.shape != (n,):
        raise ValueError(f"task must be int64 of shape ({n},), got {task.dtype} {tuple(task.shape)}")
    if n and (int(task.min()) < 0 or int(task.max()) >= num_tasks):
        bad = task[(task < 0) | (task >= num_tasks)][0].item()
        raise ValueError(f"task id {bad} out of range [0, {num_tasks})")
    return task


def _unique_goals(goal: torch.Tensor, n: int, goal_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    if not goal.is_floating_point() or goal.shape != (n, goal_dim):
        raise ValueError(f"goal must be float of shape ({n}, {goal_dim}), got {tuple(goal.shape)}")
    rows, inverse = torch.unique(goal, dim=0, return_inverse=True)
    return rows, inverse


def _pack_index(group: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Sort rows by group; return (order, unique groups, slot, position in slot, max width)."""
    order = torch.argsort(group, stable=True)
    uniq, counts = torch.unique_consecutive(group[order], return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.repeat_interleave(torch.arange(len(uniq), device=group.device), counts)
    pos = torch.arange(len(group), device=group.device) - starts[slot]
    width = int(counts.max()) if len(counts) else 0
    return order, uniq, slot, pos, width


def _check_grouped(spec: NetSpec, xg: torch.Tensor, cond: torch.Tensor | None) -> None:
    if xg.ndim != 3 or xg.shape[2] != spec.in_dim:
        raise ValueError(f"xg must have shape (U, B, {spec.in_dim}), got {tuple(xg.shape)}")
    if spec.kind in functional.GOAL_KINDS:
        if cond is None or cond.shape != (xg.shape[0], spec.goal_dim):
            raise ValueError(f"goal kinds need cond of shape ({xg.shape[0]}, {spec.goal_dim})")
    elif cond is None:
        if xg.shape[0] != spec.num_tasks:
            raise ValueError(f"cond=None needs all {spec.num_tasks} task groups, got {xg.shape[0]}")
    elif cond.shape != (xg.shape[0],):
        raise ValueError(f"cond must be task ids of shape ({xg.shape[0]},), got {tuple(cond.shape)}")
