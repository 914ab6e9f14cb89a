"""Update-to-data control (Reverb's SampleToInsertRatio, per task).

The target is ``updates_per_step`` gradient updates per env step of each task. After every task
holds ``warmup`` transitions, the learner may run update ``u + 1`` only while
``u + 1 <= ratio * min_k fresh_k`` (``fresh_k``: transitions of task k beyond warm-up), so slow
actors make the learner wait. Actors may take env steps on task k up to the allowance
``warmup + lead + ceil((u + 1) / ratio)``, so fast actors wait for the learner, and the steps
that update ``u + 1`` needs are always allowed (with ``ceil(u / ratio)`` instead, a ratio below
``1 / lead`` deadlocked both: actors at their allowance, the learner short of one step). Between the two
bounds the measured ratio ``u / mean_k fresh_k`` stays within ``lead / fresh`` of the target.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

import numpy as np

from mintrl.logs import RateLimited

STALL_S = 30.0  # waiting this long for data, the learner says why (once a minute)


class UpdateToData:
    def __init__(self, ratio: float, warmup: int, lead: int, budget_per_task: int = 0) -> None:
        self.ratio = float(ratio)
        self.warmup = int(warmup)
        self.lead = int(lead)
        self.budget_per_task = int(budget_per_task)  # 0: unlimited

    def fresh(self, received: np.ndarray) -> np.ndarray:
        return received - self.warmup

    def can_update(self, updates: int, received: np.ndarray) -> bool:
        fresh = self.fresh(received)
        return bool(fresh.min() >= 0) and updates + 1 <= self.ratio * float(fresh.min())

    def allowance(self, updates: int) -> int:
        """Cumulative env steps each task may have taken."""
        allowed = self.warmup + self.lead + int(math.ceil((updates + 1) / self.ratio))
        return min(allowed, self.budget_per_task) if self.budget_per_task else allowed

    def measured(self, updates: int, received: np.ndarray) -> float:
        fresh = float(self.fresh(received).mean())
        return updates / fresh if fresh > 0 else 0.0

    def finished(self, updates: int, received: np.ndarray) -> bool:
        """Budget spent: every task reached its share and the updates caught up with the data."""
        if not self.budget_per_task:
            return False
        done = bool((received >= self.budget_per_task).all())
        return done and not self.can_update(updates, received)

    def starved_tasks(self, received: np.ndarray, updates: int) -> list[int]:
        """Tasks holding the learner back (for the log)."""
        need = self.warmup + (updates + 1) / self.ratio
        return [int(k) for k in np.nonzero(received < need)[0]]


class StallReport:
    """Says why the learner has waited :data:`STALL_S` or more for data, once a minute: the
    tasks without an actor (fewer slots than tasks, an actor that cannot host them) and those
    short of data. A run paced by a task nobody steps used to wait without a word."""

    def __init__(self, logger: logging.Logger) -> None:
        self._since: float | None = None
        self._log = RateLimited(logger, 60.0)

    def updated(self) -> None:
        self._since = None

    def waiting(self, now: float, why: Callable[[], tuple[Sequence[str], Sequence[str]]]) -> None:
        """Another wait; ``why()``: the tasks without an actor, those short of data."""
        if self._since is None:
            self._since = now
        if now - self._since < STALL_S:
            return
        idle, short = (list(x) for x in why())
        self._log.warning("stall", "no update for %.0f s, waiting for data; tasks without an "
                          "actor: %s; tasks short of data: %s", now - self._since,
                          ", ".join(idle[:20]) or "none", ", ".join(short[:20]) or "none")
