"""Meta-World environments for mintrl: suites, single-task envs, the evaluation protocol.

Numpy only (never imports torch): actors and the evaluator build just the tasks they host with
:func:`make_task_env`, never a whole ``metaworld.MT10``/``MT50`` benchmark.

Typical actor use::

    suite = make_suite("MT10")
    info = suite.tasks[3]
    env = make_task_env(info.name, seed=task_seed(run_seed, info.index))
    obs = env.reset()                      # goal variation drawn per episode
    obs, reward, terminated, truncated, success = env.step(action)
"""

from mintrl.envs.env import (
    MAX_PATH_LENGTH,
    REWARD_VERSIONS,
    ActionError,
    EpisodeEndedError,
    RewardVersion,
    StepResult,
    TaskEnv,
    build_all,
    close_envs,
    make_task_env,
)
from mintrl.envs.evaluate import BatchPolicy, EvalResult, Policy, evaluate, evaluate_many, run_episode
from mintrl.envs.goals import NUM_GOALS, benchmark_goal_tasks, goal_vectors, make_goal_tasks
from mintrl.envs.suites import (
    DUP_SEPARATOR,
    ENV_NAMES,
    SUITES,
    Suite,
    TaskInfo,
    canonical_suite,
    env_name_of,
    make_suite,
    suite_task_names,
    task_seed,
    validate_env_name,
)

__all__ = [
    "DUP_SEPARATOR",
    "ENV_NAMES",
    "MAX_PATH_LENGTH",
    "NUM_GOALS",
    "REWARD_VERSIONS",
    "SUITES",
    "ActionError",
    "EpisodeEndedError",
    "build_all",
    "close_envs",
    "EvalResult",
    "Policy",
    "RewardVersion",
    "StepResult",
    "Suite",
    "TaskEnv",
    "TaskInfo",
    "benchmark_goal_tasks",
    "canonical_suite",
    "env_name_of",
    "evaluate",
    "evaluate_many",
    "BatchPolicy",
    "goal_vectors",
    "make_goal_tasks",
    "make_suite",
    "make_task_env",
    "run_episode",
    "suite_task_names",
    "task_seed",
    "validate_env_name",
]
