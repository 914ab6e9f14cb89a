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

How it runs (BENCHMARKS.md): both critics in one stacked computation (:mod:`mintrl.sac.twin`);
the actor loss reads the critics through detached parameters (no critic weight gradients); actor
and temperature losses share one gradient computation; the policy noise is drawn up front, so
the two differentiated phases are pure functions of (parameters, batch, noise) that return
their gradients, and :mod:`mintrl.sac.compiled` may ``torch.compile`` each whole; the optimisers
take those gradients in one fused Adam kernel each (:mod:`mintrl.sac.optim`).
``bench/reference.py`` is the plain eager version it must equal.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from mintrl.sac import optim
from mintrl.sac.compiled import Phases, wanted
from mintrl.sac.config import SACConfig
from mintrl.sac.networks import SACNetworks

#: the replay sample's fields a batch is made of (``goal`` in goal-conditioned suites only)
SAMPLE_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "goal")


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
        fields = {k: torch.from_numpy(np.ascontiguousarray(sample[k])).to(device)
                  for k in SAMPLE_FIELDS if k in sample}
        task = None if tasks is None else torch.as_tensor(tasks, dtype=torch.int64, device=device)
        return cls.from_fields(fields, task)

    @classmethod
    def from_fields(cls, fields: Mapping[str, torch.Tensor], task: torch.Tensor | None
                    ) -> Batch:
        """A batch of a sample's fields as tensors (``goal`` where the sample has goals) and
        the task ids it drew from (int64, or None: all tasks in order)."""
        cond = fields["goal"][:, 0, :] if "goal" in fields else task  # one goal per group
        return cls(obs=fields["obs"], action=fields["action"], reward=fields["reward"],
                   next_obs=fields["next_obs"], terminated=fields["terminated"].float(),
                   cond=cond, task=task)


@dataclasses.dataclass
class SACState:
    """Networks, optimisers and the update count (what checkpoints hold), plus how the update
    runs (``phases``: eager or compiled; not state, never saved)."""

    nets: SACNetworks
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer
    alpha_opt: torch.optim.Optimizer
    updates: int = 0
    phases: Phases | None = dataclasses.field(default=None, repr=False, compare=False)

    def state_dict(self) -> dict[str, object]:
        return {"nets": self.nets.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        self.nets.load_state_dict(state["nets"])  # type: ignore[arg-type]
        self.actor_opt.load_state_dict(state["actor_opt"])  # type: ignore[arg-type]
        critic_opt: Any = state["critic_opt"]
        if len(critic_opt["param_groups"][0]["params"]) == 2 * len(self.nets.critic._names):
            critic_opt = _stack_critic_opt(critic_opt, self.nets)  # a checkpoint from before
        self.critic_opt.load_state_dict(critic_opt)
        self.alpha_opt.load_state_dict(state["alpha_opt"])  # type: ignore[arg-type]
        self.updates = int(state["updates"])  # type: ignore[call-overload]


def _stack_critic_opt(old: Mapping[str, Any], nets: SACNetworks) -> dict[str, Any]:
    """A critic optimiser state saved when the critics were two parameter lists (``q1`` then
    ``q2``), in the stacked layout of :class:`~mintrl.sac.twin.TwinCritic`."""
    twin = nets.critic
    n = len(twin._names)
    state = {}
    for j, name in enumerate(twin._names):
        a, b = old["state"].get(j), old["state"].get(n + j)
        if a is None or b is None:
            continue
        state[j] = {k: (twin._store(name, v, b[k]) if k.startswith(("exp_avg", "max_exp"))
                        else v) for k, v in a.items()}
    return {"state": state, "param_groups": [dict(old["param_groups"][0], params=list(range(n)))]}


def init_state(cfg: SACConfig, *, obs_dim: int, act_dim: int, num_tasks: int,
               goal_dim: int = 0, device: torch.device | str = "cpu") -> SACState:
    """Fresh networks and optimisers; ``cfg.compile`` decides whether the update is compiled."""
    nets = SACNetworks(cfg, obs_dim=obs_dim, act_dim=act_dim, num_tasks=num_tasks,
                       goal_dim=goal_dim).to(device)
    return SACState(
        nets=nets,
        actor_opt=optim.adam(nets.actor.parameters(), cfg.actor_lr),
        critic_opt=optim.adam(nets.critic.parameters(), cfg.critic_lr),
        alpha_opt=optim.adam([nets.log_alpha], cfg.alpha_lr),
        phases=Phases(critic_phase, actor_phase,
                      wanted(cfg.compile, torch.device(device), cfg.hidden), cfg.compile_mode),
    )


def _log_alpha(nets: SACNetworks, batch: Batch) -> torch.Tensor:
    return nets.log_alpha if batch.task is None else nets.log_alpha[batch.task]


def _alpha(nets: SACNetworks, batch: Batch) -> torch.Tensor:
    return _log_alpha(nets, batch).exp()[:, None]  # (U, 1): broadcast over the batch axis


def critic_loss(nets: SACNetworks, batch: Batch, gamma: float,
                eps_next: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 5-6: soft Bellman residual of both critics against the target critics (summed over
    the two critics, averaged over samples). ``eps_next``: the policy noise at ``next_obs``."""
    with torch.no_grad():
        next_a, next_logp = nets.policy(batch.next_obs, batch.cond, eps_next)
        tq = nets.q_values(batch.next_obs, next_a, batch.cond, target=True)
        soft_v = torch.minimum(tq[0], tq[1]) - _alpha(nets, batch) * next_logp
        target = batch.reward + gamma * (1.0 - batch.terminated) * soft_v
    q = nets.q_values(batch.obs, batch.action, batch.cond)
    return (q - target).pow(2).sum(0).mean()


def actor_loss(nets: SACNetworks, batch: Batch, eps: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 7: returns the loss and the per-sample log-probabilities (for the temperatures).

    The critics are evaluated with detached parameters: the gradient reaches the actor through
    the action only, and no critic weight gradient is computed at all."""
    a, logp = nets.policy(batch.obs, batch.cond, eps)
    q = nets.q_values(batch.obs, a, batch.cond, detach=True)
    loss = (_alpha(nets, batch).detach() * logp - torch.minimum(q[0], q[1])).mean()
    return loss, logp


def alpha_loss(nets: SACNetworks, batch: Batch, logp: torch.Tensor,
               target_entropy: float) -> torch.Tensor:
    """Eq. 18 per task, in log-alpha: ``-log alpha_k (log pi + H_target)`` averaged."""
    return -(_log_alpha(nets, batch)[:, None] * (logp.detach() + target_entropy)).mean()


def critic_phase(nets: SACNetworks, batch: Batch, gamma: float, eps_next: torch.Tensor
                 ) -> tuple[torch.Tensor]:
    """The critic phase: its loss (to differentiate)."""
    return (critic_loss(nets, batch, gamma, eps_next),)


def actor_phase(nets: SACNetworks, batch: Batch, eps: torch.Tensor, target_entropy: float
                ) -> tuple[torch.Tensor, ...]:
    """The actor phase: actor + temperature loss (to differentiate), each of them, the entropy.

    The two losses touch disjoint parameters (the actor's; ``log_alpha``), so one backward pass
    of their sum gives each exactly its own gradient."""
    pi_loss, logp = actor_loss(nets, batch, eps)
    a_loss = alpha_loss(nets, batch, logp, target_entropy)
    return pi_loss + a_loss, pi_loss.detach(), a_loss.detach(), -logp.detach().mean()


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    tp = list(target.parameters())
    torch._foreach_lerp_(tp, list(source.parameters()), tau)


def policy_noise(nets: SACNetworks, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The standard normal noise of one update: at ``next_obs`` (critic target), then at ``obs``
    (actor loss), drawn from torch's global generator in that order."""
    shape = (*batch.obs.shape[:-1], nets.act_dim)
    dev = batch.obs.device
    return torch.randn(shape, device=dev), torch.randn(shape, device=dev)


@contextlib.contextmanager
def matmul_precision(precision: str) -> Iterator[None]:
    """``torch.set_float32_matmul_precision`` for the duration of the block only."""
    before = torch.get_float32_matmul_precision()
    if precision == before:
        yield
        return
    torch.set_float32_matmul_precision(precision)
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(before)


LOSS_NAMES = ("critic", "actor", "alpha", "entropy")


def update(state: SACState, batch: Batch) -> tuple[SACState, dict[str, float]]:
    """One SAC step on a task-grouped batch. Returns the same state object advanced in place
    (torch modules and optimisers are mutable) and scalar metrics.

    Critics first (eq. 5-6), then actor and temperatures against the updated critics (eq. 7,
    18), then the targets; the one host synchronisation is reading the metrics at the end.
    Matrix products run at ``cfg.matmul_precision`` (only inside this call)."""
    state, losses = update_on_device(state, batch)
    return state, dict(zip(LOSS_NAMES, losses.tolist(), strict=True))


def update_on_device(state: SACState, batch: Batch) -> tuple[SACState, torch.Tensor]:
    """:func:`update` without its host synchronisation: the metrics stay a tensor on the
    state's device, ``LOSS_NAMES`` in order, so on a GPU the host can queue the next update
    while this one runs (the learner reads them once per params publish)."""
    with matmul_precision(state.nets.cfg.matmul_precision):
        return _update(state, batch)


def _update(state: SACState, batch: Batch) -> tuple[SACState, torch.Tensor]:
    nets, cfg = state.nets, state.nets.cfg
    if state.phases is None:
        state.phases = Phases(critic_phase, actor_phase, compile=False)
    state.phases.step_begins()
    eps_next, eps = policy_noise(nets, batch)
    critic = optim.parameters(state.critic_opt)
    grads, (q_loss,) = state.phases.critic.run(critic, nets, batch, cfg.gamma, eps_next)
    optim.step(state.critic_opt, optim.clipped(grads, cfg.grad_clip))
    actor, alpha = optim.parameters(state.actor_opt), optim.parameters(state.alpha_opt)
    grads, (_, pi_loss, a_loss, entropy) = state.phases.actor.run(
        actor + alpha, nets, batch, eps, _target_entropy(cfg, nets.act_dim))
    optim.step(state.actor_opt, optim.clipped(grads[:len(actor)], cfg.grad_clip))
    with optim.only_rows(state.alpha_opt, batch.task):  # a goal suite's sampled buckets
        optim.step(state.alpha_opt, grads[len(actor):])  # temperatures are never clipped
    soft_update(nets.critic_target, nets.critic, cfg.tau)
    state.updates += 1
    return state, torch.stack([q_loss.detach(), pi_loss, a_loss, entropy])


def _target_entropy(cfg: SACConfig, act_dim: int) -> float:
    return -cfg.target_entropy_scale * act_dim


def per_task_alpha(state: SACState) -> np.ndarray:
    return state.nets.log_alpha.detach().exp().cpu().numpy()
