"""Mint (paper eq. 1-3): a learned per-task affine map ``M_k y + beta_k`` before every shared layer.

Parameters: ``M{l}`` (K, d_l, d_l) and ``beta{l}`` (K, d_l) for l = 0..depth (l = 0 acts on the
input), shared ``W{l}``, ``b{l}`` for l = 1..depth and ``Wout``, ``bout``. ``M = I``, ``beta = 0``
at initialisation, so the network starts as the plain shared MLP.
"""

from __future__ import annotations

import torch

from mintrl.nn.base import TaskNet, identity_stack


class MintNet(TaskNet):
    def _build(self) -> None:
        k = self.spec.num_tasks
        for layer, dim in enumerate(self.layer_dims()):
            self._add(f"M{layer}", identity_stack(k, dim), per_task=True)
            self._add(f"beta{layer}", torch.zeros(k, dim), per_task=True)
        self._add_trunk()
