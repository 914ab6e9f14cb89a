"""The reference: the same SAC update written plainly in eager PyTorch (what the fast one must beat).

This is the learner's update as it stood before the performance work, kept verbatim in spirit:
two separate critic modules and two separate targets, each evaluated on its own; the actor loss
toggles ``requires_grad`` on the critics; three optimisers, each with its own backward pass and
torch's default Adam (on CPU the per-parameter loop); targets updated per critic. Networks are
the same task-grouped :class:`TaskNet` modules (batched products over the task axis). The fast
update issues these products too, except where it folds a per-task map into the next shared
layer (:meth:`mintrl.sac.twin.TorchOps.fold_pays`): the same function with fewer FLOPs.

``from_state(state, per_sample=True)`` gives the plainer variant still: every per-task matrix is
gathered per sample (``M[task_of_row]``, one ``(d, d)`` copy per row, as indexing per-task
parameters with a flat batch's task ids does) and applied by a batched matrix-vector product,
the gradient scattered back by autograd. Same FLOPs again; what the task-grouped layout of
:mod:`mintrl.nn.functional` saves is the gathering and its memory traffic.

:func:`from_state` copies a :class:`~mintrl.sac.learning.SACState` (same weights, same optimiser
hyperparameters), so the two can be run side by side on the same batches and seeds: with the
global torch seed set equal before each update they draw the same policy noise, and their
results agree to float rounding (``tests/test_fast_update.py``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
from torch import nn

from mintrl.nn.base import TaskNet
from mintrl.nn.functional import gaussian_head
from mintrl.nn.registry import REGISTRY
from mintrl.sac import optim
from mintrl.sac.config import SACConfig
from mintrl.sac.learning import Batch, SACState
from mintrl.sac.twin import TorchOps


@dataclasses.dataclass
class RefState:
    cfg: SACConfig
    act_dim: int
    actor: TaskNet
    q1: TaskNet
    q2: TaskNet
    q1_target: TaskNet
    q2_target: TaskNet
    log_alpha: nn.Parameter
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer
    alpha_opt: torch.optim.Optimizer
    updates: int = 0
    ops: Any = None  # the primitives the networks compute with (None: task-grouped torch ops)


class PerSampleOps(TorchOps):
    """Torch primitives with per-task matrices gathered per sample: ``task_affine`` of a
    task-grouped ``x`` (U, B, d) with ``m`` (U, n, d) copies ``m`` to one matrix per row
    (U * B, n, d) and applies each to its row. The other primitives are the learner's, without
    its folded maps (the reference computes every map as it stood)."""

    fold_maps = False

    def task_affine(self, x: torch.Tensor, m: torch.Tensor, c: torch.Tensor | None
                    ) -> torch.Tensor:
        u, b, d = x.shape
        row_task = torch.arange(u, device=x.device).repeat_interleave(b)
        y = torch.bmm(m[row_task], x.reshape(u * b, d, 1)).reshape(u, b, m.shape[1])
        return y if c is None else y + c[row_task].reshape(u, b, -1)


def _clone(net: TaskNet, trainable: bool) -> TaskNet:
    with torch.random.fork_rng(devices=[]):  # building initialises weights: keep the RNG alone
        copy = REGISTRY[net.spec.kind](net.spec)
    copy.load_state_dict(net.state_dict())
    copy.to(next(net.parameters()).device)
    copy.requires_grad_(trainable)
    return copy


def from_state(state: SACState, per_sample: bool = False) -> RefState:
    """A reference state holding a copy of ``state``'s networks (fresh optimisers);
    ``per_sample``: gather the per-task matrices per sample (:class:`PerSampleOps`)."""
    n, cfg = state.nets, state.nets.cfg
    actor, q1, q2 = _clone(n.actor, True), _clone(n.q1, True), _clone(n.q2, True)
    log_alpha = nn.Parameter(n.log_alpha.detach().clone())
    return RefState(
        cfg=cfg, act_dim=n.act_dim, actor=actor, q1=q1, q2=q2,
        q1_target=_clone(n.q1_target, False), q2_target=_clone(n.q2_target, False),
        log_alpha=log_alpha,
        actor_opt=torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr),
        critic_opt=torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=cfg.critic_lr),
        alpha_opt=torch.optim.Adam([log_alpha], lr=cfg.alpha_lr), updates=state.updates,
        ops=PerSampleOps() if per_sample else None)


def _policy(s: RefState, obs: torch.Tensor, cond: torch.Tensor | None
            ) -> tuple[torch.Tensor, torch.Tensor]:
    out = s.actor.forward_grouped(obs, cond, ops=s.ops)
    mean, log_std = gaussian_head(out, s.cfg.log_std_min, s.cfg.log_std_max)
    eps = torch.randn_like(mean)
    u = mean + log_std.exp() * eps
    log_n = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))
    return torch.tanh(u), (log_n - log_det).sum(-1)


def _q(q1: TaskNet, q2: TaskNet, obs: torch.Tensor, action: torch.Tensor,
       cond: torch.Tensor | None, ops: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.cat([obs, action], dim=-1)
    return (q1.forward_grouped(x, cond, ops=ops).squeeze(-1),
            q2.forward_grouped(x, cond, ops=ops).squeeze(-1))


def _log_alpha(s: RefState, batch: Batch) -> torch.Tensor:
    return s.log_alpha if batch.task is None else s.log_alpha[batch.task]


def _step(opt: torch.optim.Optimizer, loss: torch.Tensor, clip: float) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if clip > 0:
        nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], clip)
    opt.step()


def update(s: RefState, batch: Batch) -> tuple[RefState, dict[str, float]]:
    """One SAC step: critics (eq. 5-6), actor (eq. 7), temperatures (eq. 18), targets."""
    cfg = s.cfg
    alpha = _log_alpha(s, batch).exp()[:, None]
    with torch.no_grad():
        next_a, next_logp = _policy(s, batch.next_obs, batch.cond)
        tq1, tq2 = _q(s.q1_target, s.q2_target, batch.next_obs, next_a, batch.cond, s.ops)
        soft_v = torch.min(tq1, tq2) - alpha * next_logp
        target = batch.reward + cfg.gamma * (1.0 - batch.terminated) * soft_v
    q1, q2 = _q(s.q1, s.q2, batch.obs, batch.action, batch.cond, s.ops)
    q_loss = ((q1 - target).pow(2) + (q2 - target).pow(2)).mean()
    _step(s.critic_opt, q_loss, cfg.grad_clip)

    critic_params = [*s.q1.parameters(), *s.q2.parameters()]
    for p in critic_params:
        p.requires_grad_(False)
    try:
        a, logp = _policy(s, batch.obs, batch.cond)
        pq1, pq2 = _q(s.q1, s.q2, batch.obs, a, batch.cond, s.ops)
        pi_loss = (alpha.detach() * logp - torch.min(pq1, pq2)).mean()
        _step(s.actor_opt, pi_loss, cfg.grad_clip)
    finally:
        for p in critic_params:
            p.requires_grad_(True)

    target_entropy = -cfg.target_entropy_scale * s.act_dim
    a_loss = -(_log_alpha(s, batch)[:, None] * (logp.detach() + target_entropy)).mean()
    with optim.only_rows(s.alpha_opt, batch.task):
        _step(s.alpha_opt, a_loss, 0.0)
    with torch.no_grad():
        for tgt, src in ((s.q1_target, s.q1), (s.q2_target, s.q2)):
            torch._foreach_lerp_(list(tgt.parameters()), list(src.parameters()), cfg.tau)
    s.updates += 1
    metrics = {"critic": q_loss, "actor": pi_loss, "alpha": a_loss, "entropy": -logp.mean()}
    return s, {k: float(v.detach()) for k, v in metrics.items()}
