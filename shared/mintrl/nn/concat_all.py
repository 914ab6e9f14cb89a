"""SAC (concat all fc): the one-hot task appended to every layer's input, the output layer's too.

Each layer ``l`` has ``e{l}`` (K, fan_out): the one-hot columns of its weight (see ``concat``);
the goal kind (``goal_concat_all``) appends the goal instead, ``G{l}`` (fan_out, goal_dim).
"""

from __future__ import annotations

from mintrl.nn.base import TaskNet
from mintrl.nn.concat import add_condition_columns, condition_width


class ConcatAllNet(TaskNet):
    def _build(self) -> None:
        s = self.spec
        dims = [s.in_dim] + [s.hidden] * s.depth + [s.out_dim]
        names = [str(layer) for layer in range(1, s.depth + 1)] + ["out"]
        for i, name in enumerate(names):
            self._add_linear(name, dims[i], dims[i + 1],
                             fan_in_init=dims[i] + condition_width(self))
            add_condition_columns(self, name, dims[i], dims[i + 1])
