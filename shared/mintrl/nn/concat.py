"""SAC with the one-hot task appended to the input: ``W1 [x; z_k] = W1_x x + e1[k]``.

``e1`` (K, hidden) holds the one-hot columns of the first layer's weight, initialised like the rest
of that layer (fan-in ``in_dim + K``), so this is exactly an MLP on ``[x; one_hot(k)]``. The goal
kinds (``goal_concat``) append the goal instead: ``W1 [x; g] = W1_x x + G1 g``, ``G1``
(hidden, goal_dim), fan-in ``in_dim + goal_dim``.
"""

from __future__ import annotations

from mintrl.nn import functional
from mintrl.nn.base import TaskNet, uniform


def add_condition_columns(net: TaskNet, name: str, fan_in: int, fan_out: int) -> None:
    """The columns of layer ``name``'s weight that the appended condition meets: ``e<name>``
    (K, fan_out) per task for a one-hot task, ``G<name>`` (fan_out, goal_dim) for a goal;
    initialised like the rest of the layer (fan-in ``fan_in`` + the condition's width)."""
    s = net.spec
    if s.kind in functional.GOAL_KINDS:
        net._add(f"G{name}", uniform((fan_out, s.goal_dim), fan_in + s.goal_dim), per_task=False)
    else:
        net._add(f"e{name}", uniform((s.num_tasks, fan_out), fan_in + s.num_tasks), per_task=True)


def condition_width(net: TaskNet) -> int:
    s = net.spec
    return s.goal_dim if s.kind in functional.GOAL_KINDS else s.num_tasks


class ConcatNet(TaskNet):
    def _build(self) -> None:
        s = self.spec
        self._add_linear("1", s.in_dim, s.hidden, fan_in_init=s.in_dim + condition_width(self))
        add_condition_columns(self, "1", s.in_dim, s.hidden)
        for layer in range(2, s.depth + 1):
            self._add_linear(str(layer), s.hidden, s.hidden)
        self._add_linear("out", s.hidden, s.out_dim)
