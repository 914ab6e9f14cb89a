"""Multi-head: a shared trunk on the observation and one output head per task.

``Wout`` (K, out_dim, hidden), ``bout`` (K, out_dim) are per task; the trunk is shared.
"""

from __future__ import annotations

from mintrl.nn.base import TaskNet


class MultiheadNet(TaskNet):
    def _build(self) -> None:
        s = self.spec
        dims = [s.in_dim] + [s.hidden] * s.depth
        for layer in range(1, s.depth + 1):
            self._add_linear(str(layer), dims[layer - 1], dims[layer])
        self._add_linear("out", s.hidden, s.out_dim, per_task=s.num_tasks)
