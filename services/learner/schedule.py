"""What one update samples, and how env steps count towards the update-to-data ratio.

Task-indexed suites (MT10, MT50, push10): every update samples ``batch_per_task`` rows of every
task, and each task is paced on its own (:class:`~services.learner.ratelimit.UpdateToData` sees
the per-task counts; the least-filled task holds the learner back).

Goal-conditioned suites (``push``, 200 goal buckets; paper appendix B): an update samples
``goals_per_update`` buckets (9) among those holding data, ``batch_per_task`` (128) rows each
(:func:`mintrl.envs.push.update_buckets`). Buckets are visited at random by the actors' rotation,
so pacing on the least-filled of 200 buckets would stall the run: instead env steps are pooled,
and ``pooled_steps`` of them (the paper's rollout step, 9 goals x 3 paths = 27) count as one step
for ``updates_per_step``, ``warmup_steps`` and ``lead_steps``. The pooled allowance and warm-up
are shared over the buckets that have an actor, in ``control`` (:meth:`Schedule.allowances`:
each covered bucket's allowance is what it received plus an even share of what the pool may
still take); an actor steps while the allowance of the buckets it owns, summed, exceeds what they
received (see ``services/actor/rotation.py``), so several actors share the pool in proportion to
their buckets. Spread over all 200 (the pooled allowance divided evenly), the owned buckets'
allowance fell short of the pool whenever some had no actor (compose's push default, 10 actors
x 7 slots, owns 70), and learner and actors waited for each other for good.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mintrl.envs.push import update_buckets


class Schedule:
    def __init__(self, num_tasks: int, *, goal_conditioned: bool, goals_per_update: int = 9,
                 pooled_steps: int = 27, seed: int = 0) -> None:
        if goals_per_update < 1 or pooled_steps < 1:
            raise ValueError(f"goals_per_update and pooled_steps must be >= 1, got "
                             f"{goals_per_update}, {pooled_steps}")
        self.num_tasks = int(num_tasks)
        self.pooled = bool(goal_conditioned)
        self.goals_per_update = int(goals_per_update)
        self.unit = int(pooled_steps) if self.pooled else 1
        self.rng = np.random.default_rng([int(seed), 7])

    @property
    def paced_count(self) -> int:
        """How many counts the pacing sees: one per task, or one pool."""
        return 1 if self.pooled else self.num_tasks

    def tasks(self, sizes: np.ndarray) -> np.ndarray | None:
        """Tasks the next update samples: None for all in order, else sorted bucket indices."""
        if not self.pooled:
            return None
        return update_buckets(self.rng, sizes, self.goals_per_update)

    def paced(self, received: np.ndarray) -> np.ndarray:
        """The counts :class:`UpdateToData` paces on (``received``, or the pool in units)."""
        if not self.pooled:
            return received
        return np.array([int(received.sum()) // self.unit], dtype=np.int64)

    def budget(self, env_steps: int) -> int:
        """Per paced count share of a total env step budget (0: unlimited)."""
        return -(-int(env_steps) // (self.paced_count * self.unit)) if env_steps else 0

    def allowances(self, paced_allowance: int, received: np.ndarray,
                   uncovered: Sequence[int] = ()) -> tuple[int, ...]:
        """Each task's allowance in ``control``. Pooled, what the pool may still take is
        shared over the buckets that have an actor, on top of what each received (so the
        owners' room, summed, is the pool's whatever the coverage, and an actor that dies
        hands no extra room to the others); the buckets without one get none."""
        if not self.pooled:
            return (int(paced_allowance),) * self.num_tasks
        covered = np.ones(self.num_tasks, bool)
        covered[[k for k in uncovered if 0 <= k < self.num_tasks]] = False
        if not covered.any():
            covered[:] = True
        room = max(0, int(paced_allowance) * self.unit - int(received.sum()))
        share = -(-room // int(covered.sum()))
        return tuple(int(r) + (share if c else 0) for r, c in zip(received.tolist(), covered,
                                                                   strict=True))

    def per_task(self, paced_steps: int, covered: int | None = None) -> int:
        """A paced cumulative count (allowance, warm-up) as each task's share in ``control``;
        pooled, spread over the ``covered`` buckets that have an actor (all when None or 0)."""
        if not self.pooled:
            return int(paced_steps)
        over = covered if covered else self.num_tasks
        return int(math.ceil(paced_steps * self.unit / over))
