"""Goal variations ("train tasks") for one Meta-World env, without building a benchmark.

How Meta-World 3.1.1 makes them (``metaworld._make_tasks``): it saves the *global* numpy RNG
state, calls ``np.random.seed(seed)`` once, then for each env of the benchmark in order builds
the env, unfreezes its random vector and resets it 50 times, recording ``env._last_rand_vec``
(drawn with the global ``np.random.uniform``); each vector becomes a pickled ``Task``
(``rand_vec``, ``env_cls``, ``partially_observable=False`` for MT) and the global RNG is restored.

Consequences:

- The goals of the k-th env of ``MT10(seed=s)`` depend on everything the k-1 envs before it drew,
  so only the *first* env of a benchmark (MT10/MT25: ``reach-v3``, MT50: ``assembly-v3``) gets the
  same goals from a single-env call with seed ``s``. :func:`make_goal_tasks` calls
  ``_make_tasks`` on one class (what ``metaworld.MT1(name, seed)`` does, without building test
  tasks): about 0.65 s.
- :func:`benchmark_goal_tasks` reproduces the benchmark's goals for any env exactly by replaying
  the generation of the envs before it (one env alive at a time; about 0.65 s per preceding env,
  up to ~30 s for the last MT50 env).
"""

from __future__ import annotations

import pickle
from typing import Any

import metaworld
import numpy as np
from metaworld import env_dict as _env_dict
from metaworld.types import Task

from mintrl.envs.memory import release_build_memory
from mintrl.envs.suites import validate_env_name

NUM_GOALS = 50
"""Goal variations per env (``metaworld._N_GOALS``)."""

_BENCHMARKS: dict[str, Any] = {
    "MT10": _env_dict.MT10_V3,
    "MT25": _env_dict.MT25_V3,
    "MT50": _env_dict.MT50_V3,
}


def _args_kwargs(names: list[str]) -> dict[str, Any]:
    return {n: _env_dict.MT50_V3_ARGS_KWARGS[n] for n in names}


def _generate(names: list[str], seed: int) -> list[Task]:
    classes = {n: _env_dict.ALL_V3_ENVIRONMENTS[n] for n in names}
    # Looked up on the module (not imported by name) so tests can spy on it.
    tasks: list[Task] = metaworld._make_tasks(
        classes, _args_kwargs(names), dict(metaworld._MT_OVERRIDE), seed=int(seed)
    )
    release_build_memory()  # the goal envs are closed: give their memory back
    return [t for t in tasks if t.env_name == names[-1]]


def make_goal_tasks(env_name: str, seed: int) -> list[Task]:
    """The 50 goal variations of ``env_name`` seeded with ``seed`` (as ``MT1(env_name, seed)``).

    Deterministic in ``seed``; leaves the global numpy RNG state as it found it.
    """
    return _generate([validate_env_name(env_name)], seed)


def benchmark_goal_tasks(benchmark: str, env_name: str, seed: int) -> list[Task]:
    """Exactly the goal variations ``metaworld.<benchmark>(seed=seed)`` gives ``env_name``.

    ``benchmark`` is ``"MT10"``, ``"MT25"`` or ``"MT50"``. Replays goal generation of the envs
    before ``env_name`` in the benchmark's order (see the module docstring for the cost).
    """
    if benchmark not in _BENCHMARKS:
        raise ValueError(f"unknown benchmark {benchmark!r}; expected one of {list(_BENCHMARKS)}")
    order = list(_BENCHMARKS[benchmark])
    if validate_env_name(env_name) not in order:
        raise ValueError(f"env {env_name!r} is not part of {benchmark}")
    return _generate(order[: order.index(env_name) + 1], seed)


def goal_vectors(tasks: list[Task]) -> np.ndarray:
    """The random vectors (object/goal positions) of ``tasks``, shape ``(len(tasks), d)``."""
    return np.array([pickle.loads(t.data)["rand_vec"] for t in tasks])
