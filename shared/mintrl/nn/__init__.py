"""Task-conditioned networks: one module per kind and a registry.

``make_net(kind, in_dim, out_dim, num_tasks, hidden, depth)`` builds any kind; the forward math of
all of them is in :mod:`mintrl.nn.functional`, which imports no torch. Importing
``mintrl.nn.functional`` alone therefore stays torch-free; ``make_net`` imports torch lazily.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mintrl.nn.base import NetSpec, TaskNet

__all__ = ["make_net", "NetSpec", "TaskNet", "KINDS", "count_parameters"]


def __getattr__(name: str) -> Any:
    if name in ("make_net", "count_parameters", "NetSpec", "TaskNet", "KINDS"):
        from mintrl.nn import registry

        return getattr(registry, name)
    raise AttributeError(name)
