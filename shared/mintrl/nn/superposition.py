"""Rotational superposition (Cheung et al. 2019): fixed random per-task rotations.

Before every shared layer the input is rotated by ``R{l}[k]``, a random orthogonal matrix that is
never learned (a buffer, regenerated from ``spec.seed`` by ``functional.rotations`` on both the
torch and numpy sides, so params messages need not carry it).
"""

from __future__ import annotations

from functools import partial

import numpy as np

from mintrl.nn import functional
from mintrl.nn.base import TaskNet


class SuperpositionNet(TaskNet):
    def _build(self) -> None:
        tasks = np.arange(self.spec.num_tasks)
        for layer, dim in enumerate(self.layer_dims()):
            self._add_fixed(f"R{layer}", (len(tasks), dim, dim),
                            partial(functional.rotations, self.spec.seed, layer, dim, tasks))
        self._add_trunk()
