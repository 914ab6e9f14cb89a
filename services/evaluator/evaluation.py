"""One Meta-World evaluation of a params message over the tasks of the run.

Deterministic policy (``tanh(mean)``), at most ``max_steps`` steps per episode, success if
``info["success"]`` at any step, in the envs' reward version (the run's ``reward_version``).

- Task-indexed suites: per task ``episodes`` episodes on goal variations ``0..episodes-1`` (at
  most one per variation: a ``push10`` bucket has one), the mean over tasks is the Meta-World
  success metric.
- Goal-conditioned ``push``: ``episodes`` buckets (a seeded subset of the 200, the same for every
  evaluation of a run), one episode each, on a handful of envs re-pointed at each bucket
  (:func:`mintrl.envs.push.evaluate_goals`). Reported: success per bucket, their mean, and the
  final puck-to-target distance (paper section 6.2) per bucket and on average, in ``extras``; the
  same distances for ``push10``, whose buckets are tasks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from mintrl import wire
from mintrl.envs import TaskEnv, build_all, evaluate_many, make_task_env, push, task_seed
from mintrl.policy import NumpyPolicy

GOAL_ENVS = 10  # envs stepped in lockstep when evaluating goal buckets


class EvaluationStopped(Exception):  # noqa: N818 - a stop, not an error
    """The service was asked to stop during an evaluation: nothing of it is kept."""


def _stoppable(act: Callable[..., Any], stop: Callable[[], bool] | None) -> Callable[..., Any]:
    """``act``, checking ``stop`` before every policy call (one per lockstep env step): an
    MT50 evaluation takes minutes, and a stopped evaluator was killed at the end of its grace
    period instead of closing its session."""
    if stop is None:
        return act

    def checked(*args: Any, **kwargs: Any) -> Any:
        if stop():
            raise EvaluationStopped
        return act(*args, **kwargs)
    return checked


def horizon(max_steps: int, run_info: dict) -> int:
    """Steps per evaluation episode: ``max_steps``, or the run's own episode length
    (``run_info["max_path_length"]``, the actors' horizon) when that is shorter: a run trained
    on 150-step episodes is scored on 150-step episodes."""
    run_steps = run_info.get("max_path_length")
    if isinstance(run_steps, int) and not isinstance(run_steps, bool) and run_steps > 0:
        return min(max_steps, run_steps)
    return max_steps


class Evaluation:
    """Builds the run's envs once (on the first params) and evaluates params on them."""

    def __init__(self, episodes: int, max_steps: int) -> None:
        self.episodes = episodes
        self.max_steps = max_steps
        self.envs: list[TaskEnv] = []
        self.names: list[str] = []
        self._key: tuple = ()

    def ensure_envs(self, info: dict, policy: NumpyPolicy) -> None:
        names = list(info["tasks"])
        if len(names) != len(policy.tasks):  # also bounds what is built from the wire
            raise ValueError(f"run_info names {len(names)} tasks, the network has "
                             f"{len(policy.tasks)}")
        seed = int(info.get("seed", 0))
        reward = str(info.get("reward_version", "v2"))
        goal = info.get("suite") in push.GOAL_SUITES
        key = (tuple(names), seed, reward, goal)
        if key == self._key:
            return
        self.close()
        if goal:
            self.buckets = push.eval_buckets(min(self.episodes, len(names)), seed, len(names))
            envs = build_all(enumerate(self.buckets[:GOAL_ENVS]), lambda ik: push.make_push_env(
                int(ik[1]), seed=seed + ik[0], reward_function_version=reward))
        else:  # names from the wire: one that does not build closes those built before it
            envs = build_all(enumerate(names), lambda i_n: make_task_env(
                i_n[1], seed=task_seed(seed, i_n[0]), reward_function_version=reward))
        self.envs, self.names, self._key, self.goal = envs, names, key, goal

    def run(self, msg: wire.Params, stop: Callable[[], bool] | None = None) -> wire.Eval:
        """The evaluation of ``msg``; :class:`EvaluationStopped` once ``stop()`` is true."""
        policy = NumpyPolicy(msg.net, msg.tensors)  # first: unusable params build no envs
        self.ensure_envs(msg.run_info, policy)
        act = _stoppable(policy.act, stop)
        steps = horizon(self.max_steps, msg.run_info)
        extras = {"max_steps": steps,
                  "reward_function_version": self.envs[0].reward_function_version}
        if self.goal:
            res = push.evaluate_goals(self.envs, lambda o, g: act(o, goal=g),  # type: ignore[arg-type]
                                      self.buckets, steps)
            names = [push.bucket_name(int(k)) for k in self.buckets]
            success = {n: float(s) for n, s in zip(names, res["success"], strict=True)}
            returns = {n: float(r) for n, r in zip(names, res["returns"], strict=True)}
            distance = {n: float(d) for n, d in zip(names, res["final_distance"], strict=True)}
            extras.update(final_distance=float(res["final_distance"].mean()),
                          final_distance_per_goal=distance, episodes_per_goal=1)
        else:
            # one episode per goal variation at most: a push10 bucket has one fixed goal, and a
            # deterministic policy repeats the same episode
            episodes = min(self.episodes, *(e.num_goals for e in self.envs))
            results = evaluate_many(self.envs, act, episodes, steps)
            success = {n: r.success_rate for n, r in zip(self.names, results, strict=True)}
            returns = {n: r.mean_return for n, r in zip(self.names, results, strict=True)}
            if all(isinstance(e, push.PushEnv) for e in self.envs):  # push10: one episode each
                distance = {n: float(e.distance) for n, e in zip(self.names, self.envs, strict=True)}
                extras.update(final_distance=sum(distance.values()) / len(distance),
                              final_distance_per_goal=distance)
        return wire.Eval(run=msg.run, version=msg.version, env_steps=msg.env_steps,
                         episodes_per_task=1 if self.goal else episodes, success=success,
                         returns=returns, mean_success=sum(success.values()) / len(success),
                         time=time.time(), extras=extras)

    def close(self) -> None:
        for e in self.envs:
            e.close()
        self.envs, self.names, self._key = [], [], ()
