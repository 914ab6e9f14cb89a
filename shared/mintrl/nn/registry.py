"""The registry of network kinds and ``make_net``."""

from __future__ import annotations

from typing import Any

from mintrl.nn.base import NetSpec, TaskNet
from mintrl.nn.concat import ConcatNet
from mintrl.nn.concat_all import ConcatAllNet
from mintrl.nn.film import FilmNet, GoalFilmNet
from mintrl.nn.functional import KINDS
from mintrl.nn.goal_mint import GoalMintNet
from mintrl.nn.independent import IndependentNet
from mintrl.nn.mint import MintNet
from mintrl.nn.mint_hyper import MintHyperNet
from mintrl.nn.multihead import MultiheadNet
from mintrl.nn.superposition import SuperpositionNet

REGISTRY: dict[str, type[TaskNet]] = {
    "mint": MintNet,
    "film": FilmNet,
    "concat": ConcatNet,
    "concat_all": ConcatAllNet,
    "multihead": MultiheadNet,
    "superposition": SuperpositionNet,
    "independent": IndependentNet,
    "mint_hyper": MintHyperNet,
    "goal_mint": GoalMintNet,
    "goal_concat": ConcatNet,  # the goal appended instead of the one-hot task
    "goal_concat_all": ConcatAllNet,
    "goal_film": GoalFilmNet,
}
assert set(REGISTRY) == set(KINDS)

__all__ = ["make_net", "count_parameters", "NetSpec", "TaskNet", "KINDS", "REGISTRY"]


def make_net(kind: str, in_dim: int, out_dim: int, num_tasks: int, hidden: int, depth: int,
             **extra: Any) -> TaskNet:
    """Build a task-conditioned network; ``extra``: goal_dim, gen_hidden, task_embed, seed."""
    spec = NetSpec(kind=kind, in_dim=in_dim, out_dim=out_dim, num_tasks=num_tasks,
                   hidden=hidden, depth=depth, **extra)
    return REGISTRY[kind](spec)


def count_parameters(net: TaskNet) -> int:
    """Learned parameters (fixed rotations of superposition are not counted)."""
    return sum(p.numel() for p in net.parameters())
