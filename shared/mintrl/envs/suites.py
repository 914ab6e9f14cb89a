"""Meta-World suites: which tasks a run trains on, in which order, under which names.

Task order for the named suites is Meta-World 3.x's own: the ordered dicts
``metaworld.env_dict.MT10_V3`` / ``MT25_V3`` / ``MT50_V3`` (the ``train_classes`` order of
``metaworld.MT10()`` etc.), read without constructing any benchmark. Note that MT50's order is
``ALL_V3_ENVIRONMENTS`` (``assembly-v3`` first), not alphabetical and not ``ENV_CLS_MAP``'s.

Task names and duplicates
-------------------------
A task's *name* is its Meta-World env name (``"reach-v3"``), except for repeated envs: the first
occurrence of an env keeps the plain name, the k-th further copy is named ``"<env>#<k>"``
(``"button-press-topdown-v3#2"``). Names are therefore unique within a suite and safe as metric
labels and map keys; :func:`env_name_of` strips the suffix to get back the Meta-World env.

Suites
------
- ``"MT10"``, ``"MT25"``, ``"MT50"``: Meta-World's benchmarks.
- ``"MT10-dup"``: MT10 with ``drawer-close-v3`` (index 5) replaced, in place, by a second copy of
  ``button-press-topdown-v3`` named ``"button-press-topdown-v3#2"``; the original copy keeps its
  plain name and its MT10 index (6). The copy is a distinct task index (own replay, own
  Mint parameters) and, because goals are seeded per task index (:func:`task_seed`), its own
  50 goal variations.
- ``"custom"``: an explicit list of Meta-World v3 env names, in the given order; repeats are
  allowed and suffixed as above.
- ``"push"``: goal-conditioned pushing (paper section 6.2): all 200 goal buckets of
  :mod:`mintrl.envs.push`, task ``k`` is bucket ``k`` (``"push-goal-<k>"``); its transitions carry
  the bucket's goal and it trains goal-conditioned networks (``goal_mint``).
- ``"push10"``: goal-conditioned pushing's independent baseline (paper section 6.2): the 10 goal
  buckets of :func:`mintrl.envs.push.independent_buckets`, each a task (``"push-goal-<k>"``, a
  ``push-v3`` with that bucket's fixed puck start and target).
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from dataclasses import dataclass

from metaworld import env_dict as _env_dict

DUP_SEPARATOR = "#"
"""Separates an env name from the copy number of a repeated task (``"push-v3#2"``)."""

ENV_NAMES: tuple[str, ...] = tuple(_env_dict.ALL_V3_ENVIRONMENTS)
"""All Meta-World v3 env names, in MT50 order."""

SUITES: tuple[str, ...] = ("MT10", "MT25", "MT50", "MT10-dup", "custom", "push", "push10")
"""Suite names accepted by :func:`suite_task_names` (matched case-insensitively)."""

_DUP_REMOVED = "drawer-close-v3"
_DUP_ADDED = "button-press-topdown-v3"


@dataclass(frozen=True, kw_only=True)
class TaskInfo:
    """One task of a suite."""

    index: int
    """Task index in ``[0, num_tasks)``: the ``task`` tensor value and the wire ``task`` field."""
    name: str
    """Unique task name (metric label, success-map key); see the module docstring."""

    @property
    def env_name(self) -> str:
        """The Meta-World env this task runs (``name`` without a ``#k`` suffix)."""
        return env_name_of(self.name)


@dataclass(frozen=True, kw_only=True)
class Suite:
    """An ordered, named set of tasks."""

    name: str
    """Canonical suite name (one of :data:`SUITES`)."""
    tasks: tuple[TaskInfo, ...]
    """The tasks, ``tasks[i].index == i``."""

    @property
    def names(self) -> list[str]:
        """Task names in index order."""
        return [t.name for t in self.tasks]

    def __len__(self) -> int:
        return len(self.tasks)

    def index_of(self, name: str) -> int:
        """Index of the task called ``name``; ValueError if the suite has none."""
        for t in self.tasks:
            if t.name == name:
                return t.index
        raise ValueError(f"task {name!r} is not in suite {self.name!r}")


def canonical_suite(suite: str) -> str:
    """The canonical spelling of ``suite`` (``"mt10"`` -> ``"MT10"``); ValueError if unknown."""
    by_lower = {s.lower(): s for s in SUITES}
    try:
        return by_lower[suite.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)}") from None


def _unknown_env_error(name: object) -> ValueError:
    hint = ""
    if isinstance(name, str):
        close = difflib.get_close_matches(name, ENV_NAMES, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ValueError(f"unknown Meta-World v3 env {name!r}{hint}")


def validate_env_name(name: str) -> str:
    """Return ``name`` if it is a Meta-World v3 env name, else raise ValueError naming it."""
    if not isinstance(name, str) or name not in _env_dict.ALL_V3_ENVIRONMENTS:
        raise _unknown_env_error(name)
    return name


def env_name_of(task_name: str) -> str:
    """The Meta-World env name of a task name: ``"push-v3#2"`` -> ``"push-v3"``.

    Raises ValueError if the env is unknown or the copy suffix is malformed (not an int >= 2).
    """
    if not isinstance(task_name, str):
        raise _unknown_env_error(task_name)
    base, sep, copy = task_name.partition(DUP_SEPARATOR)
    if sep and not (copy.isdigit() and int(copy) >= 2 and str(int(copy)) == copy):
        raise ValueError(f"bad task name {task_name!r}: copy suffix must be '#<k>' with k >= 2")
    return validate_env_name(base)


def _dedupe(env_names: Sequence[str]) -> list[str]:
    """Suffix repeated env names: the k-th occurrence (k >= 2) becomes ``name#k``."""
    seen: dict[str, int] = {}
    out = []
    for n in env_names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}{DUP_SEPARATOR}{seen[n]}")
    return out


def _custom_names(tasks: Sequence[str] | None) -> list[str]:
    if tasks is None or isinstance(tasks, str) or len(tasks) == 0:
        raise ValueError("suite 'custom' needs a non-empty list of Meta-World v3 env names")
    for n in tasks:
        if isinstance(n, str) and DUP_SEPARATOR in n:
            raise ValueError(
                f"custom task {n!r}: list plain env names; repeats are suffixed automatically"
            )
        validate_env_name(n)
    return _dedupe(list(tasks))


def suite_task_names(suite: str, tasks: Sequence[str] | None = None) -> list[str]:
    """Task names of ``suite`` in task-index order.

    ``tasks`` is the env list of the ``"custom"`` suite and must be None for the others.
    Raises ValueError for an unknown suite, an unknown env name (naming it), or a misplaced
    or empty ``tasks``. See the module docstring for the duplicate naming scheme.
    """
    canon = canonical_suite(suite)
    if canon == "custom":
        return _custom_names(tasks)
    if tasks is not None:
        raise ValueError(f"suite {canon!r} has a fixed task list; pass tasks only with 'custom'")
    if canon in ("push", "push10"):
        from mintrl.envs import push  # push builds on this module

        ks = range(push.NUM_BUCKETS) if canon == "push" else push.independent_buckets()
        return [push.bucket_name(int(k)) for k in ks]
    if canon == "MT10-dup":
        names = list(_env_dict.MT10_V3)
        names[names.index(_DUP_REMOVED)] = f"{_DUP_ADDED}{DUP_SEPARATOR}2"
        return names
    ordered = {"MT10": _env_dict.MT10_V3, "MT25": _env_dict.MT25_V3, "MT50": _env_dict.MT50_V3}
    return list(ordered[canon])


def make_suite(suite: str, tasks: Sequence[str] | None = None) -> Suite:
    """A :class:`Suite` for ``suite`` (arguments as :func:`suite_task_names`)."""
    names = suite_task_names(suite, tasks)
    infos = tuple(TaskInfo(index=i, name=n) for i, n in enumerate(names))
    return Suite(name=canonical_suite(suite), tasks=infos)


def task_seed(run_seed: int, index: int) -> int:
    """Seed of task ``index`` in a run seeded ``run_seed``: ``run_seed + index``.

    This is Meta-World's own convention for custom multi-task envs (each env built as
    ``MT1(name, seed=seed + idx)``). Task 0 gets ``run_seed`` itself, so its goal variations
    equal those of ``metaworld.MT10(seed=run_seed)`` / ``MT50(seed=run_seed)`` for that env.
    """
    if index < 0:
        raise ValueError(f"task index must be >= 0, got {index}")
    return int(run_seed) + int(index)
