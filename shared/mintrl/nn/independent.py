"""Independent networks: one MLP per task, stacked (K, ...) and run as one batched computation.

No parameter is shared: ``shared_parameters()`` is empty.
"""

from __future__ import annotations

from mintrl.nn.base import TaskNet


class IndependentNet(TaskNet):
    def _build(self) -> None:
        self._add_trunk(per_task=self.spec.num_tasks)
