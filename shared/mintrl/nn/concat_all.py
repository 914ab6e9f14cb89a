"""SAC (concat all fc): the one-hot task appended to every layer's input, the output layer's too.

Each layer ``l`` has ``e{l}`` (K, fan_out): the one-hot columns of its weight (see ``concat``).
"""

from __future__ import annotations

from mintrl.nn.base import TaskNet, uniform


class ConcatAllNet(TaskNet):
    def _build(self) -> None:
        s = self.spec
        dims = [s.in_dim] + [s.hidden] * s.depth + [s.out_dim]
        names = [str(layer) for layer in range(1, s.depth + 1)] + ["out"]
        for i, name in enumerate(names):
            fan_in = dims[i] + s.num_tasks
            self._add_linear(name, dims[i], dims[i + 1], fan_in_init=fan_in)
            self._add(f"e{name}", uniform((s.num_tasks, dims[i + 1]), fan_in), per_task=True)


class GoalConcatAllNet(TaskNet):
    """The goal appended to every layer's input: ``G{l}`` (fan_out, goal_dim) per layer, the
    goal's columns of that layer's weight (initialised with fan-in ``fan_in + goal_dim``)."""

    def _build(self) -> None:
        s = self.spec
        dims = [s.in_dim] + [s.hidden] * s.depth + [s.out_dim]
        names = [str(layer) for layer in range(1, s.depth + 1)] + ["out"]
        for i, name in enumerate(names):
            fan_in = dims[i] + s.goal_dim
            self._add_linear(name, dims[i], dims[i + 1], fan_in_init=fan_in)
            self._add(f"G{name}", uniform((dims[i + 1], s.goal_dim), fan_in), per_task=False)
