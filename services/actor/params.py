"""The actor's params client: decodes the newest ``params`` off the env loop.

The bus delivers params on its own thread; the callback decodes the message and rebuilds the
numpy policy for the hosted tasks, then swaps one reference. The env loop only reads that
reference, so a new policy never stalls stepping. A version lower than the one held is taken
too: a learner resumed from a checkpoint counts from that checkpoint's update again.

Params this actor cannot act with are rejected and counted
(``mintrl_actor_params_rejected_total{reason}``): ``decode``, a message the wire rejects;
``unusable``, a network that does not build, or that does not fit the hosted envs (observation,
action or goal sizes); ``act``, a policy that failed in the env loop (:meth:`reject`). A version
that is unusable leaves the actor acting with the policy it had (at random if it had none, as
before its first params); after a policy failed in the loop it acts at random. Either way until
a newer version arrives (or the hosted tasks change): a rejected version is not tried again.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from mintrl import wire
from mintrl.policy import NumpyPolicy, PolicyError

log = logging.getLogger("mintrl.actor.params")

Dims = tuple[int, int, int]
"""``(obs_dim, act_dim, goal_dim)`` of the hosted envs (``goal_dim`` 0 without goals)."""


class ParamClient:
    def __init__(self, run: str, rejected: Any = None) -> None:
        """``rejected``: a Prometheus counter with a ``reason`` label (or None)."""
        self.run = run
        self._rejected = rejected
        self._lock = threading.Lock()
        self._msg: wire.Params | None = None
        self._policy: NumpyPolicy | None = None
        self._tasks: tuple[int, ...] = ()
        self._dims: Dims | None = None
        self._refused: int | None = None  # the version last found unusable, not built again
        self.version = 0
        self.env_steps = 0

    def set_tasks(self, tasks: tuple[int, ...], dims: Dims | None = None) -> None:
        """The hosted tasks (every assign reply names them, every few seconds): the policy is
        rebuilt when they or their envs' sizes change."""
        with self._lock:
            if (tasks, dims) == (self._tasks, self._dims):
                return
            self._refused = None  # a version unusable for the old envs may fit the new
            self._tasks, self._dims = tasks, dims
            self._policy = self._build(self._msg, tasks, dims) if self._msg else None
            if self._policy is None and self._msg is not None and tasks:
                self._refused = self._msg.version

    def on_params(self, _key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_params(payload, run=self.run)
        except wire.WireError as e:
            self._count("decode")
            log.warning("ignoring bad params message: %s", e)
            return
        with self._lock:
            if msg.version == self._refused:
                return  # re-sent: still unusable
            if self._msg is not None and msg.version <= self._msg.version:
                if msg.version == self._msg.version:
                    return  # the params this actor has
                # params arrive in order from the learner's one publisher: a lower version is a
                # learner that restarted from an older checkpoint; act with what it learns now
                log.info("params version %d after %d: the learner restarted", msg.version,
                         self._msg.version)
            tasks, dims = self._tasks, self._dims
        policy = self._build(msg, tasks, dims)
        with self._lock:
            if (tasks, dims) != (self._tasks, self._dims):  # hosted tasks changed meanwhile
                tasks, dims = self._tasks, self._dims
                policy = self._build(msg, tasks, dims)
            if policy is None and tasks:
                self._refused = msg.version  # for the envs hosted now; not built again
                return
            self._msg, self._policy = msg, policy
            self.version, self.env_steps = msg.version, msg.env_steps

    def reject(self, policy: NumpyPolicy, reason: str) -> None:
        """``policy`` (from :meth:`current`) failed in the env loop: drop it. The actor acts at
        random until a newer version arrives (the same version re-sent is not built again)."""
        with self._lock:
            if self._policy is not policy:
                return  # replaced meanwhile
            self._policy = None
            version = self._refused = self.version
        self._count("act")
        log.warning("params version %d failed in the env loop (%s): acting at random until a "
                    "newer version arrives", version, reason)

    def _build(self, msg: wire.Params | None, tasks: tuple[int, ...], dims: Dims | None
               ) -> NumpyPolicy | None:
        if msg is None or not tasks:
            return None
        try:
            policy = NumpyPolicy(msg.net, msg.tensors, tasks=list(tasks))
            have = (policy.obs_dim, policy.act_dim, policy.goal_dim)
            if dims is not None and have != dims:
                raise PolicyError(f"the network takes (observation, action, goal) sizes {have}, "
                                  f"the hosted envs have {dims}")
            return policy
        except (PolicyError, KeyError, ValueError, IndexError, TypeError, OverflowError) as e:
            self._count("unusable")
            log.warning("params version %d unusable: %s", msg.version, e)
            return None

    def _count(self, reason: str) -> None:
        if self._rejected is not None:
            self._rejected.labels(reason).inc()

    def current(self) -> tuple[NumpyPolicy | None, int]:
        """The policy for the hosted tasks (None until params arrive) and its version."""
        with self._lock:
            return self._policy, self.version
