"""The actor's params client: decodes the newest ``params`` off the env loop.

The bus delivers params on its own thread; the callback decodes the message and rebuilds the
numpy policy for the hosted tasks, then swaps one reference. The env loop only reads that
reference, so a new policy never stalls stepping. A version lower than the one held is taken
too: a learner resumed from a checkpoint counts from that checkpoint's update again.
"""

from __future__ import annotations

import logging
import threading

from mintrl import wire
from mintrl.policy import NumpyPolicy, PolicyError

log = logging.getLogger("mintrl.actor.params")


class ParamClient:
    def __init__(self, run: str) -> None:
        self.run = run
        self._lock = threading.Lock()
        self._msg: wire.Params | None = None
        self._policy: NumpyPolicy | None = None
        self._tasks: tuple[int, ...] = ()
        self.version = 0
        self.env_steps = 0

    def set_tasks(self, tasks: tuple[int, ...]) -> None:
        with self._lock:
            self._tasks = tasks
            self._policy = self._build(self._msg, tasks) if self._msg else None

    def on_params(self, _key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_params(payload, run=self.run)
        except wire.WireError as e:
            log.warning("ignoring bad params message: %s", e)
            return
        with self._lock:
            if self._msg is not None and msg.version <= self._msg.version:
                if msg.version == self._msg.version:
                    return  # the params this actor has
                # params arrive in order from the learner's one publisher: a lower version is a
                # learner that restarted from an older checkpoint; act with what it learns now
                log.info("params version %d after %d: the learner restarted", msg.version,
                         self._msg.version)
            tasks = self._tasks
        policy = self._build(msg, tasks)
        if policy is None and tasks:
            return
        with self._lock:
            if tasks != self._tasks:  # hosted tasks changed meanwhile (rare): rebuild for them
                policy = self._build(msg, self._tasks)
            self._msg, self._policy = msg, policy
            self.version, self.env_steps = msg.version, msg.env_steps

    def _build(self, msg: wire.Params | None, tasks: tuple[int, ...]) -> NumpyPolicy | None:
        if msg is None or not tasks:
            return None
        try:
            return NumpyPolicy(msg.net, msg.tensors, tasks=list(tasks))
        except (PolicyError, KeyError, ValueError, IndexError, TypeError) as e:
            log.warning("params version %d unusable: %s", msg.version, e)
            return None

    def current(self) -> tuple[NumpyPolicy | None, int]:
        """The policy for the hosted tasks (None until params arrive) and its version."""
        with self._lock:
            return self._policy, self.version
