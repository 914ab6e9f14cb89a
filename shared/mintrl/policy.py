"""Numpy inference of a published actor network: what actors and the evaluator run.

Imports no torch. A :class:`NumpyPolicy` is rebuilt from a params message (its ``net`` spec and
``tensors``) for the tasks a process hosts: per-task tensors are sliced to those tasks once, so
stepping U hosted envs costs one batched forward pass of U groups.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mintrl.nn import functional


class PolicyError(ValueError):
    """The params message does not describe a usable actor network."""


class NumpyPolicy:
    """Squashed-Gaussian SAC actor: ``tanh(mean)`` deterministic, ``tanh(mean + std * eps)`` sampled."""

    def __init__(self, net: Mapping[str, Any], tensors: Mapping[str, np.ndarray],
                 tasks: Sequence[int] | None = None) -> None:
        self.kind = str(net.get("kind"))
        if self.kind not in functional.FORWARD:
            raise PolicyError(f"unknown network kind {self.kind!r}")
        self.depth = int(net["depth"])
        self.act_dim = int(net["act_dim"])
        self.obs_dim = int(net["in_dim"])
        self.log_std_min = float(net["log_std_min"])
        self.log_std_max = float(net["log_std_max"])
        self.goal_conditioned = self.kind in functional.GOAL_KINDS
        num_tasks = int(net["num_tasks"])
        self.tasks = np.arange(num_tasks) if tasks is None else np.asarray(tasks, dtype=np.int64)
        if self.tasks.size and (self.tasks.min() < 0 or self.tasks.max() >= num_tasks):
            raise PolicyError(f"tasks {self.tasks.tolist()} out of range [0, {num_tasks})")
        self._forward = functional.FORWARD[self.kind]
        self._net, self._tensors = net, tensors
        self._p = self._select(net, tensors)

    def subset(self, tasks: Sequence[int]) -> NumpyPolicy:
        """The same network restricted to ``tasks`` (ids of the full task set)."""
        return NumpyPolicy(self._net, self._tensors, tasks=tasks)

    def act_one(self, obs: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """Deterministic action for a single observation of a single-task policy."""
        g = None if goal is None else np.asarray(goal)[None]
        return self.act(np.asarray(obs)[None], goal=g)[0]

    def _select(self, net: Mapping[str, Any], tensors: Mapping[str, np.ndarray]
                ) -> dict[str, np.ndarray]:
        per_task = set(net.get("per_task", ()))
        p: dict[str, np.ndarray] = {}
        for name, arr in tensors.items():
            a = np.asarray(arr, dtype=np.float32)
            p[name] = a[self.tasks] if name in per_task and not self.goal_conditioned else a
        if self.kind == "superposition":
            dims = [self.obs_dim] + [int(net["hidden"])] * self.depth
            for layer, dim in enumerate(dims):
                p[f"R{layer}"] = functional.rotations(int(net["seed"]), layer, dim, self.tasks)
        return p

    def forward(self, obs: np.ndarray, goal: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """``obs``: (U, obs_dim), row u for hosted task u (or (U, B, obs_dim)). Returns
        (mean, log_std), each (U, act_dim) (or (U, B, act_dim))."""
        x = np.asarray(obs, dtype=np.float32)
        squeeze = x.ndim == 2
        xg = x[:, None, :] if squeeze else x
        if xg.ndim != 3 or xg.shape[2] != self.obs_dim:
            raise ValueError(f"obs must be (U, {self.obs_dim}), got {x.shape}")
        if self.goal_conditioned:
            if goal is None:
                raise ValueError("a goal-conditioned policy needs goal (U, goal_dim)")
            cond: np.ndarray | None = np.asarray(goal, dtype=np.float32)
        else:
            if xg.shape[0] != len(self.tasks):
                raise ValueError(f"expected one group per hosted task ({len(self.tasks)}), "
                                 f"got {xg.shape[0]}")
            cond = None
        out = self._forward(self._p, xg, cond, self.depth)
        mean, log_std = functional.gaussian_head(out, self.log_std_min, self.log_std_max)
        return (mean[:, 0], log_std[:, 0]) if squeeze else (mean, log_std)

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None,
            goal: np.ndarray | None = None) -> np.ndarray:
        """Deterministic action ``tanh(mean)`` when ``rng`` is None, else a sample."""
        mean, log_std = self.forward(obs, goal)
        if rng is None:
            return np.tanh(mean)
        eps = rng.standard_normal(mean.shape).astype(np.float32)
        return np.tanh(mean + np.exp(log_std) * eps)
