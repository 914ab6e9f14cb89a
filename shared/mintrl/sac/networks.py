"""SAC actor and twin critics built from any network kind (``mintrl.nn``)."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from mintrl.nn import make_net
from mintrl.nn.base import TaskNet
from mintrl.nn.functional import gaussian_head
from mintrl.sac.config import SACConfig


def _net(cfg: SACConfig, in_dim: int, out_dim: int, num_tasks: int, goal_dim: int,
         seed_offset: int) -> TaskNet:
    extra: dict[str, Any] = {"gen_hidden": cfg.gen_hidden, "task_embed": cfg.task_embed,
                             "seed": cfg.seed + seed_offset}
    if goal_dim:
        extra["goal_dim"] = goal_dim
    return make_net(cfg.method, in_dim, out_dim, num_tasks, cfg.hidden, cfg.depth, **extra)


class SACNetworks(nn.Module):
    """Actor, critics ``q1``/``q2``, their targets, and one log-temperature per task."""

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
        self.q1_target.load_state_dict(self.q1.state_dict())
        self.q2_target.load_state_dict(self.q2.state_dict())
        for p in (*self.q1_target.parameters(), *self.q2_target.parameters()):
            p.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.full((num_tasks,), math.log(cfg.init_alpha)))

    def critics(self) -> tuple[TaskNet, TaskNet]:
        return self.q1, self.q2

    def policy(self, obs: torch.Tensor, cond: torch.Tensor | None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample and its log-probability, task-grouped ``(U, B, ...)``.

        Tanh-squashed Gaussian (Haarnoja et al. 2018, appendix C, eq. 21):
        ``log pi(a|s) = log N(u; mu, sigma) - sum log(1 - tanh(u)^2)``.
        """
        out = self.actor.forward_grouped(obs, cond)
        mean, log_std = gaussian_head(out, self.cfg.log_std_min, self.cfg.log_std_max)
        std = log_std.exp()
        eps = torch.randn_like(mean)
        u = mean + std * eps
        a = torch.tanh(u)
        log_n = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), numerically stable
        log_det = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))
        return a, (log_n - log_det).sum(-1)

    def q_values(self, obs: torch.Tensor, action: torch.Tensor, cond: torch.Tensor | None,
                 target: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        q1, q2 = (self.q1_target, self.q2_target) if target else (self.q1, self.q2)
        x = torch.cat([obs, action], dim=-1)
        return q1.forward_grouped(x, cond).squeeze(-1), q2.forward_grouped(x, cond).squeeze(-1)

    def actor_message_spec(self) -> dict[str, Any]:
        """The ``net`` field of a params message: everything the numpy policy needs."""
        return {**self.actor.net_spec(), "act_dim": self.act_dim,
                "log_std_min": self.cfg.log_std_min, "log_std_max": self.cfg.log_std_max}
