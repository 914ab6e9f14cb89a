"""One Meta-World evaluation of a params message over every task of the run.

Deterministic policy (``tanh(mean)``), per task ``episodes`` episodes on goal variations
``0..episodes-1``, success if ``info["success"]`` at any step, at most ``max_steps`` steps; the mean
over tasks is the Meta-World success metric.
"""

from __future__ import annotations

import time

from mintrl import wire
from mintrl.envs import TaskEnv, evaluate_many, make_task_env, task_seed
from mintrl.policy import NumpyPolicy


class Evaluation:
    """Builds the suite's envs once (on the first params) and evaluates params on them."""

    def __init__(self, episodes: int, max_steps: int) -> None:
        self.episodes = episodes
        self.max_steps = max_steps
        self.envs: list[TaskEnv] = []
        self.names: list[str] = []

    def ensure_envs(self, info: dict) -> None:
        names = list(info["tasks"])
        if names == self.names:
            return
        self.close()
        seed = int(info.get("seed", 0))
        self.envs = [make_task_env(n, seed=task_seed(seed, i)) for i, n in enumerate(names)]
        self.names = names

    def run(self, msg: wire.Params) -> wire.Eval:
        self.ensure_envs(msg.run_info)
        policy = NumpyPolicy(msg.net, msg.tensors)
        results = evaluate_many(self.envs, policy.act, self.episodes, self.max_steps)
        success = {n: r.success_rate for n, r in zip(self.names, results, strict=True)}
        returns = {n: r.mean_return for n, r in zip(self.names, results, strict=True)}
        return wire.Eval(run=msg.run, version=msg.version, env_steps=msg.env_steps,
                         episodes_per_task=self.episodes, success=success, returns=returns,
                         mean_success=sum(success.values()) / len(success), time=time.time(),
                         extras={"max_steps": self.max_steps,
                                 "reward_function_version": self.envs[0].reward_function_version})

    def close(self) -> None:
        for e in self.envs:
            e.close()
        self.envs, self.names = [], []
