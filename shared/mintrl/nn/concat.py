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
