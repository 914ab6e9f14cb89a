"""Generator parameters shared by the task-generated and goal-conditioned Mint kinds."""

from __future__ import annotations

import torch

from mintrl.nn.base import TaskNet, uniform


def add_generators(net: TaskNet, cond_dim: int) -> None:
    """Per layer: ``gM{l}`` (cond -> gen_hidden -> d*d) and ``gB{l}`` (cond -> gen_hidden -> d).

    Generator parameters are task parameters: they decide each task's transform.
    """
    gh = net.spec.gen_hidden
    for layer, dim in enumerate(net.layer_dims()):
        for tag, out, bias in (("M", dim * dim, torch.eye(dim).flatten()),
                               ("B", dim, torch.zeros(dim))):
            name = f"g{tag}{layer}"
            net._add(f"{name}_W1", uniform((gh, cond_dim), cond_dim), per_task=False, generator=True)
            net._add(f"{name}_b1", uniform((gh,), cond_dim), per_task=False, generator=True)
            net._add(f"{name}_W2", torch.zeros(out, gh), per_task=False, generator=True)
            net._add(f"{name}_b2", bias, per_task=False, generator=True)
