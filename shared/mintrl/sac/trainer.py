"""A single-process multi-task SAC trainer, for tests and quick checks only.

The product's runtime is the distributed one (``services/``); this loop exists to show that the
pieces learn together: it steps one env per task in lockstep, acting with the *numpy* policy
rebuilt from exported actor tensors (the same path actors use), fills the per-task replay, runs
``update`` at a fixed update-to-data ratio and evaluates with the Meta-World protocol.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np
import torch

from mintrl.config import require, setting
from mintrl.envs import evaluate, make_suite, make_task_env, push, task_seed
from mintrl.envs.suites import Suite, canonical_suite
from mintrl.nn.functional import GOAL_KINDS
from mintrl.policy import NumpyPolicy
from mintrl.replay import ReplaySpec, TaskReplay
from mintrl.sac.config import SACConfig
from mintrl.sac.learning import Batch, init_state, update


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainerConfig:
    """Budget and schedule of the single-process trainer."""

    suite: str = setting("custom", "task suite (MT10, MT50, custom, ...)")
    tasks: tuple[str, ...] = setting(("reach-v3",), "task names for the custom suite")
    env_steps: int = setting(20_000, "env steps per task")
    warmup_steps: int = setting(1_000, "random-action steps per task before learning")
    updates_per_step: float = setting(1.0, "gradient updates per lockstep env step")
    sync_every: int = setting(50, "updates between refreshes of the acting (numpy) policy")
    eval_every: int = setting(5_000, "env steps per task between evaluations")
    eval_episodes: int = setting(10, "evaluation episodes per task")
    max_path_length: int = setting(500, "episode length")
    capacity: int = setting(100_000, "replay capacity per task")
    seed: int = setting(0, "seed of envs, replay and networks")

    def __post_init__(self) -> None:
        require(self.env_steps > self.warmup_steps >= 1, "need env_steps > warmup_steps >= 1")
        require(math.isfinite(self.updates_per_step) and self.updates_per_step > 0,
                f"updates_per_step must be a finite number > 0: {self.updates_per_step}")
        for name in ("sync_every", "eval_every", "eval_episodes", "max_path_length", "capacity"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1: {getattr(self, name)}")
        require(self.seed >= 0, f"seed must be >= 0: {self.seed}")


@dataclasses.dataclass
class EvalPoint:
    env_steps: int
    updates: int
    success: dict[str, float]
    mean_success: float
    seconds: float
    mean_return: float = 0.0
    """Mean undiscounted episode return over tasks and episodes (a smoother signal than success)."""


def suite_of(cfg: TrainerConfig) -> Suite:
    """The trainer's suite (ValueError naming an unknown suite or env)."""
    return make_suite(cfg.suite, cfg.tasks if cfg.suite == "custom" else None)


def check_suite(cfg: TrainerConfig, sac: SACConfig) -> None:
    """What :func:`train` needs of its suite, checked before anything is built: a known suite
    and env names, without goals (this loop conditions on none)."""
    suite_of(cfg)
    require(canonical_suite(cfg.suite) not in push.GOAL_SUITES and sac.method not in GOAL_KINDS,
            f"the single-process trainer has no goal-conditioned runs (suite {cfg.suite!r}, "
            f"method {sac.method!r}): use mintrl up")


def train(cfg: TrainerConfig, sac: SACConfig,
          on_eval: Callable[[EvalPoint], None] | None = None) -> list[EvalPoint]:
    """Run the loop; returns the evaluation curve (one point per ``eval_every`` steps)."""
    torch.manual_seed(sac.seed)
    suite = suite_of(cfg)
    envs = [make_task_env(t.name, seed=task_seed(cfg.seed, t.index),
                          max_path_length=cfg.max_path_length) for t in suite.tasks]
    k, obs_dim, act_dim = len(envs), envs[0].obs_dim, envs[0].act_dim
    replay = TaskReplay(ReplaySpec(num_tasks=k, capacity=cfg.capacity, obs_dim=obs_dim,
                                   act_dim=act_dim), seed=cfg.seed)
    state = init_state(sac, obs_dim=obs_dim, act_dim=act_dim, num_tasks=k)
    rng = np.random.default_rng(cfg.seed)
    obs = np.stack([e.reset() for e in envs])
    policy, curve, debt, start = None, [], 0.0, time.monotonic()
    for step in range(1, cfg.env_steps + 1):
        if policy is None or step <= cfg.warmup_steps:
            action = rng.uniform(-1, 1, (k, act_dim)).astype(np.float32)
        else:
            action = policy.act(obs, rng).astype(np.float32)
        obs = _step_all(envs, obs, action, replay)
        if step < cfg.warmup_steps:
            continue
        debt += cfg.updates_per_step
        while debt >= 1.0:
            debt -= 1.0
            state, _ = update(state, Batch.from_replay(replay.sample(sac.batch_per_task)))
            if policy is None or state.updates % cfg.sync_every == 0:
                policy = NumpyPolicy(state.nets.actor_message_spec(), state.nets.actor.export())
        if step % cfg.eval_every == 0 and policy is not None:
            point = _evaluate(envs, policy, cfg, step, state.updates, start)
            obs = np.stack([e.reset() for e in envs])
            curve.append(point)
            if on_eval:
                on_eval(point)
    return curve


def _step_all(envs: list, obs: np.ndarray, action: np.ndarray, replay: TaskReplay) -> np.ndarray:
    nxt = np.empty_like(obs)
    for i, env in enumerate(envs):
        o2, r, term, trunc, _ = env.step(action[i])
        replay.insert(i, {"obs": obs[i:i + 1], "action": action[i:i + 1],
                          "reward": np.array([r], np.float32), "next_obs": o2[None],
                          "terminated": np.array([term])})
        nxt[i] = env.reset() if term or trunc else o2
    return nxt


def _evaluate(envs: list, policy: NumpyPolicy, cfg: TrainerConfig, step: int, updates: int,
              start: float) -> EvalPoint:
    success, returns = {}, []
    for i, env in enumerate(envs):
        res = evaluate(env, policy.subset([i]).act_one, episodes=cfg.eval_episodes,
                       max_steps=cfg.max_path_length)
        success[env.name] = res.success_rate
        returns.append(res.mean_return)
    mean = float(np.mean(list(success.values())))
    return EvalPoint(env_steps=step * len(envs), updates=updates, success=success,
                     mean_success=mean, seconds=time.monotonic() - start,
                     mean_return=float(np.mean(returns)))
