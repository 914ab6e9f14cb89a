"""Task assignment behind the ``assign`` queryable.

Actors ask for up to ``slots`` tasks, again every few seconds. Tasks go first to those with no
actor, then (up to ``max_actors_per_task``) to those with the fewest, lowest index first, so every
task has an actor before any task gets a second. No actor holds more than its fair share: the
smallest number of tasks per actor at which the actors counted, each held to its slots, cover
``num_tasks * max_actors_per_task`` (``ceil(num_tasks * max_actors_per_task / actors)`` when
every actor has slots for it; an actor with fewer slots leaves its part to the others, so
``actors x slots >= tasks`` is all coverage needs). An actor counts once its liveliness token is
seen, as able to take the share until it asks and says its slots; one that never asks within
:data:`NO_TOKEN_GRACE_S` of its token no longer counts. When a second actor joins, the first
gives up tasks on its next request and the newcomer takes them. When an actor's liveliness token
disappears its tasks are free again and the fair share grows, so the remaining actors pick them up
on their next request. Assignment coordinates actors; it is not access control.

Only an actor whose liveliness token is seen keeps its tasks. One that asks without a token
(a stray query, an actor that died before its token reached the learner, or a request that
arrives after its token went) holds what it got for :data:`NO_TOKEN_GRACE_S` at most: without a
token by then, its tasks are free again and it no longer counts in the fair share.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

from mintrl import wire

SD_ACTORS_PATH = "/sd/actors"
"""Where the learner's metrics port lists its actors' ``/metrics`` for Prometheus
(``http_sd_configs``; each actor says where in its ``assign_request``)."""

NO_TOKEN_GRACE_S = 10.0
"""How long an actor without a liveliness token keeps the tasks it asked for (actors declare
their token before they first ask; the learner sees it within milliseconds)."""


class TaskCoordinator:
    def __init__(self, task_names: Sequence[str], *, max_actors_per_task: int = 1,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.task_names = list(task_names)
        self.max_per_task = max_actors_per_task
        self._lock = threading.Lock()
        self._by_actor: dict[str, list[int]] = {}
        self._tokens: set[str] = set()
        self._token_at: dict[str, float] = {}  # actor -> when its token appeared
        self._slots: dict[str, int] = {}  # actor -> the slots of its last request
        self._untokened: dict[str, float] = {}  # actor -> when it first asked without a token
        self._metrics: dict[str, str] = {}  # actor -> HOST:PORT of its /metrics, as it said
        self._clock = clock

    def alive(self, actor: str) -> None:
        """``actor``'s liveliness token appeared."""
        with self._lock:
            self._tokens.add(actor)
            self._token_at.setdefault(actor, self._clock())
            self._untokened.pop(actor, None)

    def share(self) -> int:
        """The most tasks one actor may hold now (module docstring)."""
        need = len(self.task_names) * self.max_per_task
        now = self._clock()
        caps: list[int | None] = []  # None: takes whatever the share is (has not asked yet)
        for actor in self._tokens | self._untokened.keys():
            if actor in self._slots:
                caps.append(self._slots[actor])
            elif now - self._token_at.get(actor, now) <= NO_TOKEN_GRACE_S:
                caps.append(None)
        lo, hi = 1, need  # the smallest share that covers; all of it when none does
        while lo < hi:
            mid = (lo + hi) // 2
            if sum(mid if c is None else min(c, mid) for c in caps) >= need:
                hi = mid
            else:
                lo = mid + 1
        return max(1, lo)

    def request(self, actor: str, slots: int, prefer: Sequence[int] = (),
                metrics: str = "") -> list[int]:
        """Tasks of ``actor`` after this request: what it has, plus free ones up to ``slots``.

        ``prefer``: tasks the actor already hosts (after a learner restart), kept when free.
        ``metrics``: where its ``/metrics`` is (``HOST:PORT``; "" none), for :meth:`targets`.
        """
        with self._lock:
            self._expire()
            if actor not in self._tokens:
                self._untokened.setdefault(actor, self._clock())
            self._slots[actor] = slots
            if metrics:  # an actor without a token claiming the same address: a dead one's
                for other in [a for a, m in self._metrics.items()
                              if m == metrics and a != actor and a not in self._tokens]:
                    del self._metrics[other]
                self._metrics[actor] = metrics
            else:
                self._metrics.pop(actor, None)
            current = self._by_actor.setdefault(actor, [])
            slots = min(slots, self.share())
            del current[slots:]
            counts = self._counts()
            for task in prefer:
                if len(current) >= slots:
                    break
                if 0 <= task < len(counts) and task not in current and counts[task] == 0:
                    current.append(task)
                    counts[task] += 1
            order = sorted(range(len(counts)), key=lambda t: (counts[t], t))
            for task in order:
                if len(current) >= slots or counts[task] >= self.max_per_task:
                    break
                if task not in current:
                    current.append(task)
                    counts[task] += 1
            return sorted(current)

    def release(self, actor: str) -> list[int]:
        """Forget ``actor`` (its liveliness token is gone); returns the tasks it held."""
        with self._lock:
            self._tokens.discard(actor)
            self._token_at.pop(actor, None)
            self._slots.pop(actor, None)
            self._untokened.pop(actor, None)
            self._metrics.pop(actor, None)
            return self._by_actor.pop(actor, [])

    def _expire(self) -> None:
        """Forget the actors that asked without a token more than the grace period ago."""
        now = self._clock()
        for actor in [a for a, t in self._untokened.items() if now - t > NO_TOKEN_GRACE_S]:
            del self._untokened[actor]
            self._by_actor.pop(actor, None)
            self._slots.pop(actor, None)
            self._metrics.pop(actor, None)

    def _counts(self) -> list[int]:
        counts = [0] * len(self.task_names)
        for tasks in self._by_actor.values():
            for t in tasks:
                counts[t] += 1
        return counts

    def alive_count(self) -> int:
        with self._lock:
            self._expire()
            return self._alive_count()

    def _alive_count(self) -> int:
        """Actors counted in the fair share: those with a token, and those without one in
        their grace period."""
        return len(self._tokens | self._untokened.keys())

    def uncovered(self) -> list[int]:
        with self._lock:
            self._expire()
            return [t for t, c in enumerate(self._counts()) if c == 0]

    def assignment(self) -> dict[str, list[int]]:
        with self._lock:
            self._expire()
            return {a: sorted(t) for a, t in self._by_actor.items()}

    def targets(self) -> dict[str, str]:
        """``/metrics`` address of each actor that holds (or waits for) tasks and said where."""
        with self._lock:
            self._expire()
            return dict(sorted(self._metrics.items()))

    def sd_groups(self) -> list[dict[str, object]]:
        """:meth:`targets` as Prometheus HTTP service discovery target groups (the learner's
        ``/sd/actors``), each labelled with its actor's id."""
        return [{"targets": [m], "labels": {"actor": a}} for a, m in self.targets().items()]

    def refs(self, tasks: Sequence[int]) -> tuple[wire.TaskRef, ...]:
        return tuple(wire.TaskRef(t, self.task_names[t]) for t in tasks)
