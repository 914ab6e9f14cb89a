"""Task-generated Mint: ``M_l``, ``beta_l`` produced from the task by small networks.

For many tasks a full ``(K, d, d)`` table per layer is large. Here a learned task embedding
``emb`` (K, task_embed) feeds, per layer, two 2-layer ReLU generators (as goal-conditioned Mint,
paper eq. 5) that output ``M_l(k)`` and ``beta_l(k)``. The generators' last layers start at zero
weight with bias ``vec(I)`` / ``0``, so every task starts at ``M = I``, ``beta = 0``.
"""

from __future__ import annotations

import torch

from mintrl.nn.base import TaskNet
from mintrl.nn.generated import add_generators


class MintHyperNet(TaskNet):
    def _build(self) -> None:
        s = self.spec
        self._add("emb", torch.randn(s.num_tasks, s.task_embed), per_task=True)
        add_generators(self, s.task_embed)
        self._add_trunk()
