"""Goal-conditioned Sawyer pushing (paper section 6.2, appendix B) on Meta-World's ``push-v3``.

The *goal* of an episode is the puck's initial position and the target position,
``g = (puck_x, puck_y, goal_x, goal_y)`` (:data:`GOAL_DIM` = 4): the paper's goal space "consists
of the initial positions of the puck and the goal positions". The ranges are the paper's, wider
than ``push-v3``'s own: puck (x, y) uniform in ``[-0.2, 0.6]..[0.2, 0.7]``
(:data:`PUCK_LOW`/:data:`PUCK_HIGH`), target in ``[-0.2, 0.85]..[0.2, 0.95]``
(:data:`GOAL_LOW`/:data:`GOAL_HIGH`). The puck sits on the table (z = 0.02), as does the target.

Discretisation (so that each goal can have its own replay buffer): the goal space is discretised
into :data:`NUM_BUCKETS` = 200 goals, a **seeded uniform sample** of the 4-d goal box
(:func:`goal_buckets`, seed :data:`BUCKET_SEED`): the same convention as Meta-World's own 50 goal
variations per env, and unlike a product grid (5 x 2 x 10 x 2 for 200 cells) it gives every
bucket its own puck and target coordinates. Bucket ``k`` is task ``k`` of the ``push`` suite
(named ``push-goal-<k:03d>``, :func:`make_push_suite`): its own task index, replay buffer and
temperature; every episode of bucket ``k`` starts with the puck at ``g_k[:2]`` and the target at
``g_k[2:]``. :func:`nearest_bucket` maps any continuous goal to its bucket (Voronoi cells), for
evaluating on goals outside the 200.

The schedule of the paper, as constants for the runtime: per rollout step
:data:`GOALS_PER_ROLLOUT` = 9 goals x :data:`PATHS_PER_GOAL` = 3 paths
(:func:`rollout_buckets`); per training step :data:`GOALS_PER_UPDATE` = 9 goals x
:data:`BATCH_PER_GOAL` = 128 samples (:func:`update_buckets`); the independent baseline trains
:data:`INDEPENDENT_GOALS` = 10 separate agents on 10 goals drawn from the 200
(:func:`independent_buckets`).

Metrics: :class:`PushEnv` keeps the puck-to-target distance of the last step (``distance``; at
the end of an episode this is the paper's *final distance*) and success (the env's own
``info["success"]``: distance <= 0.05), and exposes both in ``last_info``.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Sequence

import numpy as np
from metaworld import env_dict as _env_dict
from metaworld.types import Task

from mintrl.envs.env import MAX_PATH_LENGTH, REWARD_VERSIONS, RewardVersion, StepResult, TaskEnv
from mintrl.envs.memory import release_build_memory
from mintrl.envs.suites import Suite, TaskInfo

PUSH_ENV = "push-v3"
PUCK_LOW = (-0.2, 0.6)
PUCK_HIGH = (0.2, 0.7)
GOAL_LOW = (-0.2, 0.85)
GOAL_HIGH = (0.2, 0.95)
GOAL_DIM = 4
"""``(puck_x, puck_y, goal_x, goal_y)``."""
TABLE_Z = 0.02
NUM_BUCKETS = 200
BUCKET_SEED = 0
GOALS_PER_ROLLOUT = 9
PATHS_PER_GOAL = 3
GOALS_PER_UPDATE = 9
BATCH_PER_GOAL = 128
INDEPENDENT_GOALS = 10
SUCCESS_RADIUS = 0.05
"""``SawyerPushEnvV3.TARGET_RADIUS``: success when the puck is this close to the target."""
BUCKET_PREFIX = "push-goal-"
GOAL_SUITES: frozenset[str] = frozenset({"push"})
"""Suites whose transitions carry goals (``wire`` ``goal``) and train goal-conditioned networks:
the 200-bucket ``push`` suite. ``push10`` is task-indexed (each of its 10 buckets is a task with
a fixed goal: the independent baseline)."""
_MIN_PUSH = 0.15  # push-v3's reset redraws while puck and target are closer than this in (x, y)


def goal_low_high() -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the 4-d goal box ``(puck_x, puck_y, goal_x, goal_y)``."""
    return np.array([*PUCK_LOW, *GOAL_LOW]), np.array([*PUCK_HIGH, *GOAL_HIGH])


def goal_buckets(num: int = NUM_BUCKETS, seed: int = BUCKET_SEED) -> np.ndarray:
    """The ``num`` discrete goals, ``(num, 4)`` float64, uniform in the goal box (seeded)."""
    if num < 1:
        raise ValueError(f"num must be >= 1, got {num}")
    low, high = goal_low_high()
    return np.random.default_rng(seed).uniform(low, high, size=(num, GOAL_DIM))


def nearest_bucket(goals: np.ndarray, buckets: np.ndarray | None = None) -> np.ndarray:
    """Index of the nearest bucket (Euclidean, in the 4-d goal space) of each goal ``(n, 4)``."""
    b = goal_buckets() if buckets is None else np.asarray(buckets)
    g = np.atleast_2d(np.asarray(goals, dtype=np.float64))
    return np.argmin(((g[:, None, :] - b[None]) ** 2).sum(-1), axis=1)


def independent_buckets(n: int = INDEPENDENT_GOALS, seed: int = BUCKET_SEED,
                        num: int = NUM_BUCKETS) -> np.ndarray:
    """The ``n`` buckets (sorted, distinct) of the independent-SAC baseline."""
    return np.sort(np.random.default_rng([seed, 1]).choice(num, size=n, replace=False))


def rollout_buckets(rng: np.random.Generator, num: int = NUM_BUCKETS,
                    goals: int = GOALS_PER_ROLLOUT, paths: int = PATHS_PER_GOAL) -> np.ndarray:
    """One rollout step: ``goals`` distinct buckets, each repeated for ``paths`` paths
    (``(goals * paths,)``, bucket-major)."""
    return np.repeat(rng.choice(num, size=goals, replace=False), paths)


def update_buckets(rng: np.random.Generator, sizes: np.ndarray,
                   goals: int = GOALS_PER_UPDATE) -> np.ndarray:
    """One training step: ``goals`` distinct buckets among those holding data (``sizes > 0``);
    fewer when fewer hold data. Sample ``BATCH_PER_GOAL`` rows of each from its replay."""
    filled = np.flatnonzero(np.asarray(sizes) > 0)
    if not len(filled):
        raise ValueError("no bucket holds transitions yet")
    return np.sort(rng.choice(filled, size=min(goals, len(filled)), replace=False))


def bucket_name(k: int) -> str:
    return f"{BUCKET_PREFIX}{k:03d}"


def bucket_index(name: str) -> int:
    """``"push-goal-017"`` -> 17; ValueError if ``name`` is not a bucket name."""
    digits = name[len(BUCKET_PREFIX):] if name.startswith(BUCKET_PREFIX) else ""
    if not digits.isdigit():
        raise ValueError(f"{name!r} is not a push bucket name ({BUCKET_PREFIX}<k>)")
    return int(digits)


def bucket_goals(names: Sequence[str]) -> np.ndarray:
    """The goal ``(len(names), 4)`` float32 of each named bucket, as its env's ``goal_vector``."""
    table = goal_buckets()
    return table[[bucket_index(n) for n in names]].astype(np.float32)


def make_push_suite(num: int = NUM_BUCKETS, buckets: Sequence[int] | None = None) -> Suite:
    """The ``push`` suite: one task per bucket (all ``num``, or just ``buckets``)."""
    ks = list(range(num)) if buckets is None else [int(k) for k in buckets]
    return Suite(name="push", tasks=tuple(TaskInfo(index=i, name=bucket_name(k))
                                          for i, k in enumerate(ks)))


def bucket_task(goal: np.ndarray) -> Task:
    """A Meta-World ``Task`` that puts the puck and the target where ``goal`` says."""
    g = np.asarray(goal, dtype=np.float64)
    if g.shape != (GOAL_DIM,):
        raise ValueError(f"goal must have shape ({GOAL_DIM},), got {g.shape}")
    if np.linalg.norm(g[:2] - g[2:]) < _MIN_PUSH:  # push-v3's reset would loop forever
        raise ValueError(f"puck and target closer than {_MIN_PUSH} in (x, y): {g.tolist()}")
    rand_vec = np.array([g[0], g[1], TABLE_Z, g[2], g[3], TABLE_Z])
    cls = _env_dict.ALL_V3_ENVIRONMENTS[PUSH_ENV]
    data = {"rand_vec": rand_vec, "env_cls": cls, "partially_observable": False}
    return Task(env_name=PUSH_ENV, data=pickle.dumps(data))


class PushEnv(TaskEnv):
    """``push-v3`` with one fixed goal ``g`` (puck start and target); see the module docstring."""

    goal_vector: np.ndarray
    """The bucket's goal ``(4,)`` float32: what goal-conditioned networks are conditioned on."""

    def reset(self, goal: int | None = None) -> np.ndarray:
        obs = super().reset(goal)
        self.distance = self._distance()
        self.last_info = {"distance": self.distance, "success": self.distance <= SUCCESS_RADIUS}
        return obs

    def _distance(self) -> float:
        raw = self.raw_env
        return float(np.linalg.norm(raw._get_pos_objects() - raw._target_pos))

    def step(self, action: np.ndarray) -> StepResult:
        result = super().step(action)
        self.distance = self._distance()
        self.last_info = {"distance": self.distance, "success": result.success}
        return result

    def set_bucket(self, k: int, buckets: np.ndarray | None = None) -> None:
        """Make this env bucket ``k``'s (puck start and target) from its next ``reset`` on: one
        MuJoCo env serves every bucket (actors rotate buckets, the evaluator visits many)."""
        table = goal_buckets() if buckets is None else np.asarray(buckets)
        if not 0 <= int(k) < len(table):
            raise ValueError(f"bucket must be in [0, {len(table)}), got {k}")
        self._tasks = [bucket_task(table[int(k)])]
        self.name = bucket_name(int(k))
        self.goal_vector = table[int(k)].astype(np.float32)
        self._running = False

    def puck_position(self) -> np.ndarray:
        return np.asarray(self.raw_env._get_pos_objects(), dtype=np.float32).copy()


def _widen_goal_space(raw: object) -> None:
    """Give ``push-v3`` the paper's target box as its goal space. Meta-World clips every
    observation after a step to a box whose target part is the env's ``goal_space``
    (push-v3's own, x in [-0.1, 0.1], y in [0.8, 0.9]): without this, the target in the
    observation of most buckets was their true one at reset and the clipped one from the first
    step on (reward, success and distance use the true one either way)."""
    from gymnasium.spaces import Box

    low, high = raw.goal_space.low, raw.goal_space.high  # type: ignore[attr-defined]
    raw.goal_space = Box(np.array([*GOAL_LOW, low[2]]), np.array([*GOAL_HIGH, high[2]]),  # type: ignore[attr-defined]
                         dtype=np.float64)
    raw.__dict__.pop("sawyer_observation_space", None)  # a cached_property: built again from it
    raw.observation_space = raw.sawyer_observation_space  # type: ignore[attr-defined]


def make_push_env(bucket: int | str, *, seed: int = 0, buckets: np.ndarray | None = None,
                  reward_function_version: RewardVersion = "v2",
                  max_path_length: int = MAX_PATH_LENGTH) -> PushEnv:
    """The env of one bucket (an index, or its name ``push-goal-<k>``)."""
    k = bucket_index(bucket) if isinstance(bucket, str) else int(bucket)
    table = goal_buckets() if buckets is None else np.asarray(buckets)
    if not 0 <= k < len(table):
        raise ValueError(f"bucket must be in [0, {len(table)}), got {k}")
    if reward_function_version not in REWARD_VERSIONS:
        raise ValueError(f"reward_function_version must be one of {REWARD_VERSIONS}")
    raw = _env_dict.ALL_V3_ENVIRONMENTS[PUSH_ENV](reward_function_version=reward_function_version)
    _widen_goal_space(raw)
    raw.seed(int(seed))
    release_build_memory()
    env = PushEnv(PUSH_ENV, raw, [bucket_task(table[k])], seed=seed,
                  reward_function_version=reward_function_version,
                  max_path_length=max_path_length)
    env.name = bucket_name(k)
    env.goal_vector = table[k].astype(np.float32)
    return env


GoalPolicy = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A deterministic goal-conditioned batch policy: ``(obs (U, 39), goal (U, 4)) -> (U, 4)``."""


def eval_buckets(n: int, seed: int = 0, num: int = NUM_BUCKETS) -> np.ndarray:
    """The ``n`` buckets (sorted, distinct; fixed for a run's seed) an evaluation visits, one
    episode each: the goal of a bucket is fixed, so one deterministic episode says all."""
    if not 1 <= n <= num:
        raise ValueError(f"evaluation buckets must be in [1, {num}], got {n}")
    return np.sort(np.random.default_rng([int(seed), 2]).choice(num, size=n, replace=False))


def evaluate_goals(envs: Sequence[PushEnv], act: GoalPolicy, buckets: Sequence[int],
                   max_steps: int = MAX_PATH_LENGTH) -> dict[str, np.ndarray]:
    """One deterministic episode per bucket, ``len(envs)`` buckets at a time in lockstep (the
    envs are re-pointed with :meth:`PushEnv.set_bucket`, so a few envs serve any number of
    buckets). Returns arrays over ``buckets``: ``success`` (at any step), ``final_distance``
    (puck to target after the last step: the paper's metric) and ``returns``."""
    if not envs:
        raise ValueError("evaluate_goals needs at least one env")
    ks = [int(k) for k in buckets]
    out = {"success": np.zeros(len(ks), bool), "final_distance": np.zeros(len(ks)),
           "returns": np.zeros(len(ks))}
    for start in range(0, len(ks), len(envs)):
        group = list(zip(range(start, min(start + len(envs), len(ks))), envs, strict=False))
        for i, env in group:
            env.set_bucket(ks[i])
        obs = np.stack([env.reset() for _, env in group])
        goals = np.stack([env.goal_vector for _, env in group])
        running = np.ones(len(group), dtype=bool)
        for _ in range(max_steps):
            actions = act(obs, goals)
            for u in np.flatnonzero(running):
                i, env = group[u]
                o, r, terminated, truncated, s = env.step(actions[u])
                obs[u] = o
                out["returns"][i] += r
                out["success"][i] |= s
                running[u] = not (terminated or truncated)
            if not running.any():
                break
        for i, env in group:
            out["final_distance"][i] = env.distance
    return out
