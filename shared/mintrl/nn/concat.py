"""SAC with the one-hot task appended to the input: ``W1 [x; z_k] = W1_x x + e1[k]``.

``e1`` (K, hidden) holds the one-hot columns of the first layer's weight, initialised like the rest
of that layer (fan-in ``in_dim + K``), so this is exactly an MLP on ``[x; one_hot(k)]``.
"""

from __future__ import annotations

from mintrl.nn.base import TaskNet, uniform


class ConcatNet(TaskNet):
    def _build(self) -> None:
        s = self.spec
        fan_in = s.in_dim + s.num_tasks
        self._add_linear("1", s.in_dim, s.hidden, fan_in_init=fan_in)
        self._add("e1", uniform((s.num_tasks, s.hidden), fan_in), per_task=True)
        for layer in range(2, s.depth + 1):
            self._add_linear(str(layer), s.hidden, s.hidden)
        self._add_linear("out", s.hidden, s.out_dim)


class GoalConcatNet(TaskNet):
    """The goal appended to the input: ``W1 [x; g] = W1_x x + G1 g``, ``G1`` (hidden, goal_dim)
    initialised like the rest of that layer (fan-in ``in_dim + goal_dim``)."""

    def _build(self) -> None:
        s = self.spec
        fan_in = s.in_dim + s.goal_dim
        self._add_linear("1", s.in_dim, s.hidden, fan_in_init=fan_in)
        self._add("G1", uniform((s.hidden, s.goal_dim), fan_in), per_task=False)
        for layer in range(2, s.depth + 1):
            self._add_linear(str(layer), s.hidden, s.hidden)
        self._add_linear("out", s.hidden, s.out_dim)
