"""A numpy-only wrapper around one Meta-World env and its 50 goal variations."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from typing import Any, Literal, NamedTuple, TypeVar

import numpy as np
from metaworld import env_dict as _env_dict
from metaworld.types import Task

from mintrl.envs.goals import NUM_GOALS, benchmark_goal_tasks, make_goal_tasks
from mintrl.envs.memory import release_build_memory
from mintrl.envs.suites import env_name_of
from mintrl.wire.base import REWARD_VERSIONS

log = logging.getLogger("mintrl.envs")
_K, _B = TypeVar("_K"), TypeVar("_B")

RewardVersion = Literal["v1", "v2"]
# Reward functions every Meta-World 3.1.1 v3 env accepts (``reward_function_version``); the wire
# protocol's ``assign.reward_version`` takes the same values.

MAX_PATH_LENGTH = 500
"""Meta-World's episode length (``SawyerXYZEnv.max_path_length``); envs refuse to go beyond."""


class StepResult(NamedTuple):
    """What :meth:`TaskEnv.step` returns (unpacks as a 5-tuple)."""

    obs: np.ndarray
    """Next observation, float32 ``(obs_dim,)``."""
    reward: float
    terminated: bool
    """Always False in Meta-World (success does not end an episode)."""
    truncated: bool
    """True on the step that reaches ``max_path_length``."""
    success: bool
    """``info["success"]`` of this step."""


class EpisodeEndedError(RuntimeError):
    """Raised by :meth:`TaskEnv.step` when no episode is running (call ``reset`` first)."""


class ActionError(ValueError):
    """Raised by :meth:`TaskEnv.step`, before the simulator runs, for an action of the wrong
    shape or with a non-finite element (the env is left as it was)."""


class TaskEnv:
    """One Meta-World env with its goal variations; numpy in, numpy out.

    Build with :func:`make_task_env`. ``reset(goal)`` sets goal variation ``goal`` (or one drawn
    uniformly from a seeded RNG, one per episode, as Meta-World's training wrapper does) and
    returns the first observation; ``step`` clips actions to ``[-1, 1]`` and refuses NaN/inf
    actions and steps outside an episode.
    """

    obs_dim: int
    act_dim: int

    def __init__(
        self,
        name: str,
        raw_env: Any,
        goal_tasks: list[Task],
        *,
        seed: int,
        reward_function_version: str,
        max_path_length: int = MAX_PATH_LENGTH,
        goal_rng: np.random.Generator | None = None,
    ) -> None:
        self.name = name
        """Task name (may carry a ``#k`` copy suffix)."""
        self.env_name = env_name_of(name)
        """Meta-World env name."""
        self.seed = int(seed)
        self.reward_function_version = reward_function_version
        """``"v1"`` or ``"v2"``: which Meta-World reward function the env computes."""
        self.max_path_length = int(max_path_length)
        self.raw_env = raw_env
        """The underlying ``SawyerXYZEnv`` (escape hatch; prefer the wrapper's methods)."""
        self._tasks = list(goal_tasks)
        self.num_goals = len(self._tasks)
        self.obs_dim = int(raw_env.observation_space.shape[0])
        self.act_dim = int(raw_env.action_space.shape[0])
        self.action_low = np.asarray(raw_env.action_space.low, dtype=np.float32)
        self.action_high = np.asarray(raw_env.action_space.high, dtype=np.float32)
        # per-episode goal draws: the seed's stream, unless given one (see make_task_env)
        self._goal_rng = np.random.default_rng(self.seed) if goal_rng is None else goal_rng
        self.goal: int | None = None
        """Goal variation of the current (or last) episode; None before the first reset."""
        self.episode_step = 0
        self._running = False

    def reset(self, goal: int | None = None) -> np.ndarray:
        """Start an episode on goal variation ``goal`` (drawn from the seeded RNG when None)."""
        if goal is None:
            goal = int(self._goal_rng.integers(self.num_goals))
        elif not 0 <= int(goal) < self.num_goals:
            raise ValueError(f"goal must be in [0, {self.num_goals}), got {goal}")
        self.goal = int(goal)
        self.raw_env.set_task(self._tasks[self.goal])
        obs, _ = self.raw_env.reset()
        self.episode_step = 0
        self._running = True
        return np.asarray(obs, dtype=np.float32)

    def _check_action(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (self.act_dim,):
            raise ActionError(f"action must have shape ({self.act_dim},), got {a.shape}")
        if not np.isfinite(a).all():
            raise ActionError(f"action must be finite, got {a.tolist()}")
        # np.clip, without its Python-level dispatch (a finite action: the same result)
        return np.minimum(np.maximum(a, self.action_low), self.action_high)

    def step(self, action: np.ndarray) -> StepResult:
        """One env step with ``action`` (clipped to the action space)."""
        if not self._running:
            raise EpisodeEndedError(
                f"{self.name}: no episode running (it ended after {self.episode_step} steps, "
                "or reset() was never called); call reset() first"
            )
        a = self._check_action(action)
        obs, reward, terminated, truncated, info = self.raw_env.step(a)
        self.episode_step += 1
        truncated = bool(truncated) or self.episode_step >= self.max_path_length
        terminated = bool(terminated)
        if terminated or truncated:
            self._running = False
        return StepResult(
            np.asarray(obs, dtype=np.float32),
            float(reward),
            terminated,
            truncated,
            bool(info["success"]),
        )

    @property
    def episode_running(self) -> bool:
        """True between ``reset`` and the step that ends the episode."""
        return self._running

    def goal_position(self) -> np.ndarray:
        """The current episode's target position (float32 ``(3,)``); needs a reset first."""
        if self.goal is None:
            raise EpisodeEndedError(f"{self.name}: call reset() before goal_position()")
        return np.asarray(self.raw_env._target_pos, dtype=np.float32).copy()

    def close(self) -> None:
        """Release the MuJoCo resources."""
        self._running = False
        self.raw_env.close()

    def __enter__(self) -> TaskEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"TaskEnv({self.name!r}, seed={self.seed}, goals={self.num_goals}, "
            f"reward={self.reward_function_version})"
        )


def make_task_env(
    name: str,
    *,
    seed: int,
    reward_function_version: RewardVersion = "v2",
    max_path_length: int = MAX_PATH_LENGTH,
    benchmark_goals: str | None = None,
    goal_rng: np.random.Generator | None = None,
) -> TaskEnv:
    """Build one task's env and its 50 goal variations, and nothing else.

    ``name`` is a task name (``"reach-v3"`` or a copy ``"push-v3#2"``). ``seed`` seeds the goal
    variations (as ``metaworld.MT1(env, seed)``), the per-episode goal draws and the env;
    in a suite use ``task_seed(run_seed, index)``. With ``benchmark_goals="MT10"`` (or
    ``"MT25"``/``"MT50"``) the goals are instead exactly ``metaworld.MT10(seed=seed)``'s for this
    env, at the cost of replaying the envs before it (see :mod:`mintrl.envs.goals`).
    Takes about 0.8 s (0.65 s goal generation, 0.15 s MuJoCo model). A goal bucket of
    goal-conditioned pushing (``"push-goal-017"``) builds that bucket's
    :class:`~mintrl.envs.push.PushEnv` (one goal; ``benchmark_goals`` does not apply).
    ``goal_rng``: draw each episode's goal variation from it instead of the seed's stream (the
    variations stay the seed's): an actor passes its own, so that a restarted actor, or a
    second one on the task, does not replay the same goal sequence.
    """
    if name.startswith("push-goal-"):
        from mintrl.envs.push import make_push_env

        return make_push_env(name, seed=seed, reward_function_version=reward_function_version,
                             max_path_length=max_path_length)
    env_name = env_name_of(name)
    if reward_function_version not in REWARD_VERSIONS:
        raise ValueError(
            f"reward_function_version must be one of {REWARD_VERSIONS}, "
            f"got {reward_function_version!r}"
        )
    if not 1 <= max_path_length <= MAX_PATH_LENGTH:
        raise ValueError(
            f"max_path_length must be in [1, {MAX_PATH_LENGTH}], got {max_path_length}"
        )
    if not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed must be in [0, 2**32), got {seed}")
    if benchmark_goals is None:
        tasks = make_goal_tasks(env_name, seed)
    else:
        tasks = benchmark_goal_tasks(benchmark_goals, env_name, seed)
    if len(tasks) != NUM_GOALS:
        raise RuntimeError(f"{env_name}: expected {NUM_GOALS} goal variations, got {len(tasks)}")
    raw = _env_dict.ALL_V3_ENVIRONMENTS[env_name](reward_function_version=reward_function_version)
    raw.seed(int(seed))
    release_build_memory()  # MuJoCo's copy of the XML model, the goal envs' freed heap: ~70 MB
    return TaskEnv(
        name,
        raw,
        tasks,
        seed=seed,
        reward_function_version=reward_function_version,
        max_path_length=max_path_length,
        goal_rng=goal_rng,
    )


def close_envs(envs: Iterable[Any]) -> None:
    """Close every env; one that fails to close is logged and the others still close."""
    for env in envs:
        try:
            env.close()
        except Exception as e:  # noqa: BLE001 - closing must not stop the next env's close
            log.warning("closing an env failed (%s: %s)", type(e).__name__, e)


def build_all(keys: Iterable[_K], build: Callable[[_K], _B],
              env_of: Callable[[_B], Any] = lambda b: b) -> list[_B]:
    """``build(k)`` for every key, or none: a failure closes the envs (``env_of`` of each
    thing) built so far."""
    built: list[_B] = []
    try:
        for k in keys:
            built.append(build(k))
    except BaseException:
        close_envs(env_of(b) for b in built)
        raise
    return built
