"""FiLM (Perez et al. 2018): per-task ``gamma_k * y + beta_k`` before every shared layer.

The same arrangement as Mint with a diagonal ``M``: ``gamma{l}`` (K, d_l) = 1 and ``beta{l}`` = 0 at
initialisation.
"""

from __future__ import annotations

import torch

from mintrl.nn.base import TaskNet


class FilmNet(TaskNet):
    def _build(self) -> None:
        k = self.spec.num_tasks
        for layer, dim in enumerate(self.layer_dims()):
            self._add(f"gamma{layer}", torch.ones(k, dim), per_task=True)
            self._add(f"beta{layer}", torch.zeros(k, dim), per_task=True)
        self._add_trunk()
