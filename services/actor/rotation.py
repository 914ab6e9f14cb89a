"""Goal-conditioned runs (suite ``push``): a fixed set of envs rotated over the owned buckets.

An actor of a 200-bucket run does not build one env per bucket it owns. It steps
``goals x paths`` *lanes* (paper appendix B: 9 goals x 3 paths per rollout step) in lockstep; at
every episode start each group of ``paths`` lanes is put on a bucket drawn (without replacement
while the actor owns enough) from those the learner assigned to it, with
:meth:`~mintrl.envs.push.PushEnv.set_bucket` (one MuJoCo env serves every bucket). Each row
carries its bucket's goal; chunks go to ``transitions/<bucket>`` with one ``seq`` counter per
(actor, bucket) shared by the lanes, so the learner's loss accounting stays exact.

Pacing is pooled: the actor steps while the ``control`` allowance of its owned buckets, summed,
exceeds what they received, summed, plus what it has in flight (the learner spreads its pooled
allowance over the buckets that have an actor; ``services/learner/schedule.py``), and acts at random while
its buckets hold less than their summed warm-up.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from mintrl import wire
from mintrl.envs.push import PushEnv
from services.actor.loop import EnvLoop, HostedTask, build_all, host


class RotatingLoop(EnvLoop):
    def __init__(self, *args: object, goals: int, paths: int, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        if goals < 1 or paths < 1:
            raise ValueError(f"goals and paths must be >= 1, got {goals}, {paths}")
        self.goals, self.paths = goals, paths
        self.owned: tuple[int, ...] = ()
        self.names: dict[int, str] = {}

    def tasks(self) -> tuple[int, ...]:
        return self.owned

    def set_owned(self, tasks: Mapping[int, str], make_env: Callable[[int], PushEnv]) -> None:
        """The buckets this actor owns from now on; builds the lanes on first use. Lanes on a
        bucket no longer owned finish their episode there (its rows are still useful data).
        Every lane is built before anything changes: a failure leaves the loop as it was."""
        owned = tuple(sorted(tasks))
        lanes: list[HostedTask] = []
        if owned and not self.hosted:
            def lane(k: int) -> HostedTask:
                env = make_env(k)
                return host(k, env.name, env, env.goal_vector)

            lanes = build_all(self._draw(self.goals * self.paths, owned), lane)
        self.owned, self.names = owned, dict(tasks)
        self.hosted.extend(lanes)

    def _draw(self, n: int, owned: Sequence[int] | None = None) -> list[int]:
        """Buckets for ``n`` lanes: ``ceil(n / paths)`` of the ``owned`` buckets (default: those
        owned now), each for ``paths`` lanes."""
        owned = self.owned if owned is None else owned
        need = -(-n // self.paths)
        picks = self.rng.choice(np.asarray(owned), size=need, replace=need > len(owned))
        return [int(k) for k in np.repeat(picks, self.paths)[:n]]

    # -- pooled pacing --------------------------------------------------------------------------
    def budgets(self, control: wire.Control | None) -> Sequence[int]:
        if control is None or control.state != "run" or not self.owned:
            return [0] * len(self.hosted)
        counted, acked = self.released(control)
        n = len(control.allowance)  # buckets beyond it have no allowance (another suite's learner)
        allowed = sum(control.allowance[k] - control.received[k] for k in self.owned if k < n)
        left = allowed - sum(h.in_flight(counted, acked) for h in self.hosted)
        return [left if h.task < n else 0 for h in self.hosted]

    def warm(self, control: wire.Control | None, active: Sequence[int]) -> list[int]:
        """Every lane, while the owned buckets together are in warm-up (paced as one pool)."""
        if control is None or not self.owned:
            return []
        covered = [k for k in self.owned if k < len(control.allowance)]
        pooled = sum(control.received[k] for k in covered) < control.warmup * len(covered)
        return list(active) if pooled else []

    # -- rotation -------------------------------------------------------------------------------
    def step(self, policy: object | None, version: int, control: wire.Control | None) -> int:
        try:
            stepped = super().step(policy, version, control)
        except Exception:
            # a lane's action failed part-way (PolicyActError): the lanes before it stepped,
            # the others did not. Every lane starts afresh on new buckets, so the lanes stay in
            # lockstep (the goals x paths schedule); left so, those that ended would have run
            # their bucket again and the rotation drawn buckets for a few lanes at a time. (A
            # failure before any lane stepped leaves them in step: their episodes go on.)
            if self.owned and len({h.env.episode_step for h in self.hosted}) > 1:
                self._rotate(list(self.hosted))
            raise
        ended = [h for h in self.hosted if not h.env.episode_step]  # reset after its last step
        if stepped and ended and self.owned:
            self._rotate(ended)
        return stepped

    def _rotate(self, lanes: list[HostedTask]) -> None:
        for h, k in zip(lanes, self._draw(len(lanes)), strict=True):
            if h.buffered():
                self._send(h)
            env: PushEnv = h.env  # type: ignore[assignment]
            env.set_bucket(k)
            h.retask(k, env.name, env.goal_vector)
