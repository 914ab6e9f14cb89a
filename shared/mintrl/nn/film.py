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


class GoalFilmNet(TaskNet):
    """FiLM from the goal: per layer a linear generator of ``gamma`` (``Wgamma`` 0, ``bgamma`` 1)
    and of ``beta`` (``Wbeta``, ``bbeta`` 0), so ``gamma = 1``, ``beta = 0`` at initialisation."""

    def _build(self) -> None:
        g = self.spec.goal_dim
        for layer, dim in enumerate(self.layer_dims()):
            for name, bias in (("gamma", torch.ones(dim)), ("beta", torch.zeros(dim))):
                self._add(f"W{name}{layer}", torch.zeros(dim, g), per_task=False, generator=True)
                self._add(f"b{name}{layer}", bias, per_task=False, generator=True)
        self._add_trunk()
