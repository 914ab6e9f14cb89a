"""SAC actor and twin critics built from any network kind (``mintrl.nn``).

The two critics (and their targets) are stored stacked in a :class:`TwinCritic` each, so the
update evaluates both with one batched product per layer; ``q1``/``q2``/``q1_target``/``q2_target``
remain ordinary :class:`TaskNet` modules whose parameters are views of that storage (what
checkpoints, parameter counts and per-critic code read).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from mintrl.nn import make_net
from mintrl.nn.base import TaskNet
from mintrl.nn.functional import gaussian_head
from mintrl.sac.config import SACConfig
from mintrl.sac.twin import TORCH_OPS, TwinCritic, alias


def _net(cfg: SACConfig, in_dim: int, out_dim: int, num_tasks: int, goal_dim: int,
         seed_offset: int) -> TaskNet:
    extra: dict[str, Any] = {"gen_hidden": cfg.gen_hidden, "task_embed": cfg.task_embed,
                             "seed": cfg.seed + seed_offset}
    if goal_dim:
        extra["goal_dim"] = goal_dim
    return make_net(cfg.method, in_dim, out_dim, num_tasks, cfg.hidden, cfg.depth, **extra)


class SACNetworks(nn.Module):
    """Actor, critics ``q1``/``q2`` (stacked in ``critic``), their targets (``critic_target``),
    and one log-temperature per task."""

    def __init__(self, cfg: SACConfig, *, obs_dim: int, act_dim: int, num_tasks: int,
                 goal_dim: int = 0) -> None:
        super().__init__()
        self.cfg = cfg
        with torch.random.fork_rng(devices=[]):  # seeded init that leaves the global RNG alone
            torch.manual_seed(cfg.seed)
            self._build(cfg, obs_dim, act_dim, num_tasks, goal_dim)

    def _build(self, cfg: SACConfig, obs_dim: int, act_dim: int, num_tasks: int,
               goal_dim: int) -> None:
        self.obs_dim, self.act_dim, self.num_tasks = obs_dim, act_dim, num_tasks
        self.actor = _net(cfg, obs_dim, 2 * act_dim, num_tasks, goal_dim, 0)
        self.q1 = _net(cfg, obs_dim + act_dim, 1, num_tasks, goal_dim, 1)
        self.q2 = _net(cfg, obs_dim + act_dim, 1, num_tasks, goal_dim, 2)
        self.q1_target = _net(cfg, obs_dim + act_dim, 1, num_tasks, goal_dim, 1)
        self.q2_target = _net(cfg, obs_dim + act_dim, 1, num_tasks, goal_dim, 2)
        self.critic = TwinCritic((self.q1, self.q2))
        self.critic_target = TwinCritic((self.q1, self.q2))
        self.critic_target.requires_grad_(False)
        self._tie()
        self.log_alpha = nn.Parameter(torch.full((num_tasks,), math.log(cfg.init_alpha)))

    def _tie(self) -> None:
        alias(self.critic, (self.q1, self.q2))
        alias(self.critic_target, (self.q1_target, self.q2_target))

    def _apply(self, fn: Callable[[torch.Tensor], torch.Tensor], recurse: bool = True
               ) -> SACNetworks:
        """``.to(device)`` and friends move each tensor on its own: re-point the views after."""
        super()._apply(fn, recurse)
        self._tie()
        return self

    def critics(self) -> tuple[TaskNet, TaskNet]:
        return self.q1, self.q2

    def policy(self, obs: torch.Tensor, cond: torch.Tensor | None,
               eps: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample and its log-probability, task-grouped ``(U, B, ...)``.

        Tanh-squashed Gaussian (Haarnoja et al. 2018, appendix C, eq. 21):
        ``log pi(a|s) = log N(u; mu, sigma) - sum log(1 - tanh(u)^2)``. ``eps``: the standard
        normal noise (drawn here when None).
        """
        out = self.actor.forward_grouped(obs, cond, ops=TORCH_OPS)
        mean, log_std = gaussian_head(out, self.cfg.log_std_min, self.cfg.log_std_max,
                                      ops=TORCH_OPS)
        std = log_std.exp()
        eps = torch.randn_like(mean) if eps is None else eps
        u = mean + std * eps
        a = torch.tanh(u)
        log_n = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), numerically stable
        log_det = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))
        return a, (log_n - log_det).sum(-1)

    def q_values(self, obs: torch.Tensor, action: torch.Tensor, cond: torch.Tensor | None,
                 target: bool = False, detach: bool = False) -> torch.Tensor:
        """Both critics (or both targets) at once: ``(2, U, B)``. ``detach``: gradients reach
        only the inputs, not the critics' parameters."""
        twin = self.critic_target if target else self.critic
        return twin.forward_grouped(torch.cat([obs, action], dim=-1), cond, detach=detach)

    def actor_message_spec(self) -> dict[str, Any]:
        """The ``net`` field of a params message: everything the numpy policy needs."""
        return {**self.actor.net_spec(), "act_dim": self.act_dim,
                "log_std_min": self.cfg.log_std_min, "log_std_max": self.cfg.log_std_max}
