"""Meta-World evaluation protocol for one task (numpy only)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mintrl.envs.env import MAX_PATH_LENGTH, TaskEnv

Policy = Callable[[np.ndarray], np.ndarray]
"""A deterministic policy: float32 observation ``(obs_dim,)`` -> action ``(act_dim,)``."""


@dataclass(frozen=True, kw_only=True)
class EvalResult:
    """Outcome of :func:`evaluate` on one task."""

    success_rate: float
    """Fraction of episodes with ``info["success"]`` true at any step, in ``[0, 1]``."""
    mean_return: float
    """Mean undiscounted episode return."""
    episodes: int
    """Number of episodes run."""
    episode_successes: tuple[bool, ...] = ()
    """Per-episode success, in episode order."""
    episode_returns: tuple[float, ...] = ()
    """Per-episode return, in episode order."""


def run_episode(
    env: TaskEnv,
    act: Policy,
    goal: int,
    max_steps: int = MAX_PATH_LENGTH,
    *,
    stop_on_success: bool = False,
) -> tuple[bool, float]:
    """One episode on goal variation ``goal``; returns ``(success at any step, return)``."""
    obs = env.reset(goal)
    success, ret = False, 0.0
    for _ in range(max_steps):
        obs, reward, terminated, truncated, step_success = env.step(act(obs))
        ret += reward
        success = success or step_success
        if terminated or truncated or (success and stop_on_success):
            break
    return success, ret


def evaluate(
    env: TaskEnv,
    act: Policy,
    episodes: int | None = None,
    max_steps: int = MAX_PATH_LENGTH,
    *,
    stop_on_success: bool = False,
) -> EvalResult:
    """Evaluate a deterministic policy on ``env`` with the Meta-World protocol.

    Episode ``i`` runs goal variation ``i % env.num_goals``; ``episodes`` defaults to
    ``env.num_goals`` (50: one episode per goal). An episode counts as a success if
    ``info["success"]`` is true at any of its at most ``max_steps`` steps (the env's
    ``max_path_length`` also ends it). ``stop_on_success=True`` ends an episode at its first
    success, as ``metaworld.evaluation`` does (``terminate_on_success``): the success rate is
    unchanged, evaluation is faster, and returns only cover the steps until success.
    """
    n = env.num_goals if episodes is None else int(episodes)
    if n < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    successes: list[bool] = []
    returns: list[float] = []
    for i in range(n):
        s, r = run_episode(env, act, i % env.num_goals, max_steps, stop_on_success=stop_on_success)
        successes.append(s)
        returns.append(r)
    return EvalResult(
        success_rate=float(np.mean(successes)),
        mean_return=float(np.mean(returns)),
        episodes=n,
        episode_successes=tuple(successes),
        episode_returns=tuple(returns),
    )


BatchPolicy = Callable[[np.ndarray], np.ndarray]
"""A deterministic policy over several tasks at once: ``(U, obs_dim)`` -> ``(U, act_dim)``."""


def evaluate_many(
    envs: list[TaskEnv], act: BatchPolicy, episodes: int | None = None,
    max_steps: int = MAX_PATH_LENGTH,
) -> list[EvalResult]:
    """The protocol of :func:`evaluate` for several tasks in lockstep: one policy call per step
    covers every task (row u of the batch is task ``envs[u]``), so the policy's cost is amortised.
    Episode ``i`` of every task runs its goal variation ``i % num_goals``."""
    n = min(e.num_goals for e in envs) if episodes is None else int(episodes)
    if n < 1 or max_steps < 1:
        raise ValueError(f"episodes and max_steps must be >= 1, got {episodes}, {max_steps}")
    succ = np.zeros((n, len(envs)), dtype=bool)
    rets = np.zeros((n, len(envs)))
    for i in range(n):
        obs = np.stack([e.reset(i % e.num_goals) for e in envs])
        running = np.ones(len(envs), dtype=bool)
        for _ in range(max_steps):
            actions = act(obs)
            for u in np.nonzero(running)[0]:
                o, r, terminated, truncated, s = envs[u].step(actions[u])
                obs[u] = o
                rets[i, u] += r
                succ[i, u] |= s
                running[u] = not (terminated or truncated)
            if not running.any():
                break
    return [EvalResult(success_rate=float(succ[:, u].mean()), mean_return=float(rets[:, u].mean()),
                       episodes=n, episode_successes=tuple(succ[:, u].tolist()),
                       episode_returns=tuple(rets[:, u].tolist())) for u in range(len(envs))]
