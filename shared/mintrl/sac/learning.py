"""The multi-task SAC update as a function: ``update(state, batch) -> (state, metrics)``.

No I/O happens here: the learner service samples replay, calls :func:`update`, and publishes.
``state`` owns the networks and optimisers; ``update`` advances them by one gradient step each
(critics, actor, temperatures, targets) on a task-grouped batch ``(U, B, ...)``.

Losses (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications", arXiv:1812.05905):
- critics, eq. 5-6: ``J_Q = E[(Q_j(s,a) - y)^2]`` with
  ``y = r + gamma (1 - d) (min_j Q'_j(s',a') - alpha_k log pi(a'|s'))``
- actor, eq. 7/9: ``J_pi = E[alpha_k log pi(a|s) - min_j Q_j(s, a)]``, ``a`` reparameterised
- temperature, eq. 18, one per task (Meta-World's MT-SAC):
  ``J(alpha_k) = E[-alpha_k (log pi(a|s) + H_target)]``, optimised in ``log alpha_k``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from mintrl.sac.config import SACConfig
from mintrl.sac.networks import SACNetworks


@dataclasses.dataclass
class Batch:
    """A task-grouped batch: every tensor is ``(U, B, ...)``; ``cond`` selects the U tasks.

    ``cond`` None: all tasks in order; int64 (U,): task ids; float (U, goal_dim): goals (goal
    kinds), in which case ``task`` gives the replay bucket of each group for its temperature.
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    cond: torch.Tensor | None = None
    task: torch.Tensor | None = None

    @classmethod
    def from_replay(cls, sample: Mapping[str, np.ndarray], tasks: np.ndarray | None = None,
                    device: torch.device | str = "cpu") -> Batch:
        """Wrap a :meth:`TaskReplay.sample` result (no copy on CPU)."""
        def t(name: str) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(sample[name])).to(device)

        task = None if tasks is None else torch.as_tensor(tasks, dtype=torch.int64, device=device)
        cond: torch.Tensor | None = task
        if "goal" in sample:  # one goal per group: the bucket's goal
            cond = t("goal")[:, 0, :]
        return cls(obs=t("obs"), action=t("action"), reward=t("reward"), next_obs=t("next_obs"),
                   terminated=t("terminated").float(), cond=cond, task=task)


@dataclasses.dataclass
class SACState:
    nets: SACNetworks
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer
    alpha_opt: torch.optim.Optimizer
    updates: int = 0

    def state_dict(self) -> dict[str, object]:
        return {"nets": self.nets.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        self.nets.load_state_dict(state["nets"])  # type: ignore[arg-type]
        self.actor_opt.load_state_dict(state["actor_opt"])  # type: ignore[arg-type]
        self.critic_opt.load_state_dict(state["critic_opt"])  # type: ignore[arg-type]
        self.alpha_opt.load_state_dict(state["alpha_opt"])  # type: ignore[arg-type]
        self.updates = int(state["updates"])  # type: ignore[call-overload]


def init_state(cfg: SACConfig, *, obs_dim: int, act_dim: int, num_tasks: int,
               goal_dim: int = 0, device: torch.device | str = "cpu") -> SACState:
    nets = SACNetworks(cfg, obs_dim=obs_dim, act_dim=act_dim, num_tasks=num_tasks,
                       goal_dim=goal_dim).to(device)
    critic_params = [*nets.q1.parameters(), *nets.q2.parameters()]
    return SACState(
        nets=nets,
        actor_opt=torch.optim.Adam(nets.actor.parameters(), lr=cfg.actor_lr),
        critic_opt=torch.optim.Adam(critic_params, lr=cfg.critic_lr),
        alpha_opt=torch.optim.Adam([nets.log_alpha], lr=cfg.alpha_lr),
    )


def _alpha(nets: SACNetworks, batch: Batch) -> torch.Tensor:
    log_alpha = nets.log_alpha if batch.task is None else nets.log_alpha[batch.task]
    return log_alpha.exp()[:, None]  # (U, 1): broadcast over the batch axis


def critic_loss(nets: SACNetworks, batch: Batch, gamma: float) -> torch.Tensor:
    """Eq. 5-6: soft Bellman residual of both critics against the target critics."""
    with torch.no_grad():
        next_a, next_logp = nets.policy(batch.next_obs, batch.cond)
        tq1, tq2 = nets.q_values(batch.next_obs, next_a, batch.cond, target=True)
        soft_v = torch.min(tq1, tq2) - _alpha(nets, batch) * next_logp
        target = batch.reward + gamma * (1.0 - batch.terminated) * soft_v
    q1, q2 = nets.q_values(batch.obs, batch.action, batch.cond)
    return ((q1 - target).pow(2) + (q2 - target).pow(2)).mean()


def actor_loss(nets: SACNetworks, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 7: returns the loss and the per-sample log-probabilities (for the temperatures)."""
    a, logp = nets.policy(batch.obs, batch.cond)
    q1, q2 = nets.q_values(batch.obs, a, batch.cond)
    loss = (_alpha(nets, batch).detach() * logp - torch.min(q1, q2)).mean()
    return loss, logp


def alpha_loss(nets: SACNetworks, batch: Batch, logp: torch.Tensor,
               target_entropy: float) -> torch.Tensor:
    """Eq. 18 per task, in log-alpha: ``-log alpha_k (log pi + H_target)`` averaged."""
    log_alpha = nets.log_alpha if batch.task is None else nets.log_alpha[batch.task]
    return -(log_alpha[:, None] * (logp.detach() + target_entropy)).mean()


def _step(opt: torch.optim.Optimizer, loss: torch.Tensor, clip: float) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if clip > 0:
        params = [p for g in opt.param_groups for p in g["params"]]
        nn.utils.clip_grad_norm_(params, clip)
    opt.step()


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    tp = list(target.parameters())
    torch._foreach_lerp_(tp, list(source.parameters()), tau)


def update(state: SACState, batch: Batch) -> tuple[SACState, dict[str, float]]:
    """One SAC step on a task-grouped batch. Returns the same state object advanced in place
    (torch modules and optimisers are mutable) and scalar metrics."""
    nets, cfg = state.nets, state.nets.cfg
    q_loss = critic_loss(nets, batch, cfg.gamma)
    _step(state.critic_opt, q_loss, cfg.grad_clip)

    critic_params = [*nets.q1.parameters(), *nets.q2.parameters()]
    for p in critic_params:
        p.requires_grad_(False)
    try:
        pi_loss, logp = actor_loss(nets, batch)
        _step(state.actor_opt, pi_loss, cfg.grad_clip)
    finally:
        for p in critic_params:
            p.requires_grad_(True)

    a_loss = alpha_loss(nets, batch, logp, _target_entropy(cfg, nets.act_dim))
    _step(state.alpha_opt, a_loss, 0.0)
    soft_update(nets.q1_target, nets.q1, cfg.tau)
    soft_update(nets.q2_target, nets.q2, cfg.tau)
    state.updates += 1
    metrics = {"critic": q_loss.detach(), "actor": pi_loss.detach(), "alpha": a_loss.detach(),
               "entropy": -logp.detach().mean()}
    return state, {k: float(v) for k, v in metrics.items()}


def _target_entropy(cfg: SACConfig, act_dim: int) -> float:
    return -cfg.target_entropy_scale * act_dim


def per_task_alpha(state: SACState) -> np.ndarray:
    return state.nets.log_alpha.detach().exp().cpu().numpy()
