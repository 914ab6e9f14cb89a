"""Ingest: validate transition chunks, count loss by ``seq``, insert into per-task replay.

Runs on the bus's delivery thread. A chunk that fails validation, or whose ``seq`` is not above
the last one accepted from that (actor, task) (``duplicate``; ``seq`` 0 always starts the stream
afresh: an actor restarted under the same id; so does a chunk of another ``epoch`` than the
stream's last counted one, heard lately; after a resume, so does the first chunk of each
stream the checkpoint knew that is not above its last), or that jumps more than :data:`MAX_SEQ_GAP`
chunks ahead, is dropped (the last ``seq`` of :data:`MAX_STREAMS` streams at most is kept) and counted in
``mintrl_messages_rejected_total{reason}``; replay is only touched by a fully valid chunk, under
the lock the update loop samples with. Each stream's chunks counted or refused go to
:class:`~services.learner.acks.AckBook`, what control acks.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np

from mintrl import wire
from mintrl.logs import RateLimited
from mintrl.metrics import LearnerMetrics
from mintrl.replay import TaskReplay
from services.learner.acks import AckBook

log = logging.getLogger("mintrl.learner.ingest")
GOAL_TOL = 1e-5
"""How far a chunk's goal may be from its bucket's (float32 rounding of another client's)."""
RESTART_BELOW = 64
"""A ``seq`` more than this many chunks below its stream's last starts the stream afresh, as
``seq`` 0 does: an actor restarted under its id whose first chunks never counted (a failed put,
a chunk refused as ``nonfinite``) would otherwise have every chunk refused as a ``duplicate``
until its new stream passed the old one, hours of data on a long run, and the whole learner
paced by that task. A repeat delivered again lies within a few chunks of the last."""
MAX_SEQ_GAP = 1_000_000
"""The most chunks a ``seq`` may jump past the last one accepted from its (actor, task); a
larger jump is rejected (``field``). Unbounded, one stray ``seq`` of 2**64 - 1 added 1.8e19 to
the lost counter and made every later chunk of that stream a ``duplicate``."""
MAX_STREAMS = 65_536
"""The most (actor, task) streams whose last ``seq`` is kept; beyond, the one that sent least
recently is forgotten (its next chunk starts it afresh: a gap there goes uncounted). An actor
started without ``--ident`` takes a new id per start, so a long run adds streams for ever; a
client inventing ids adds them fast."""

class Ingest:
    def __init__(self, run: str, task_names: Sequence[str], replay: TaskReplay,
                 lock: threading.Lock, metrics: LearnerMetrics,
                 version: Callable[[], int], goals: np.ndarray | None = None) -> None:
        """``goals``: goal-conditioned suites, each task's (bucket's) goal ``(num_tasks,
        goal_dim)``; every row of a chunk must carry its task's goal (within ``GOAL_TOL``), and
        replay stores that goal exactly (the update conditions each group on one goal)."""
        self.run = run
        self.goals = None if goals is None else np.asarray(goals, dtype=np.float32)
        self.task_names = list(task_names)
        self.replay = replay
        self.lock = lock
        self.metrics = metrics
        self.version = version
        spec = replay.spec
        self._dims = {"num_tasks": spec.num_tasks, "obs_dim": spec.obs_dim,
                      "act_dim": spec.act_dim, "goal_dim": spec.goal_dim or None}
        self.received = np.zeros(spec.num_tasks, dtype=np.int64)
        # least recently used first (an OrderedDict: evicting from a plain dict's front scans
        # past the deleted entries, ~40x slower at the cap, under the replay lock)
        self.last_seq: OrderedDict[tuple[str, int], int] = OrderedDict()
        self.max_streams = MAX_STREAMS
        self._resumed: set[tuple[str, int]] = set()  # restored streams not heard from since
        self.acks = AckBook()  # what control acks of each stream
        self.rejected: dict[str, int] = {}
        self._log = RateLimited(log)

    def handle(self, key: str, payload: bytes) -> bool:
        """Process one sample of ``transitions/<task>``; True if it went into replay."""
        try:
            task = wire.parse_transitions_key(self.run, key)
            msg = wire.decode_transitions(payload, key_task=task, run=self.run, **self._dims)
        except wire.WireError as e:
            if e.stream is not None:  # refused past its header: the actor may step it again
                self.acks.refused(e.stream[:2], *e.stream[2:])
            return self._reject(e.reason, f"{key}: {e}")
        except Exception as e:  # a decoder bug must never stop ingest
            return self._reject("decode", f"{key}: unexpected {type(e).__name__}: {e}")
        batch = self._batch(key, msg)
        if batch is None:
            return False
        seq_key = (msg.actor, msg.task)
        last = self.last_seq.get(seq_key)
        if last is not None and msg.seq > last + MAX_SEQ_GAP:
            return self._reject("field", f"{key}: seq {msg.seq} jumps more than {MAX_SEQ_GAP} "
                                         f"chunks past the last, {last}")  # no ack: a bad seq
        if last is not None and msg.epoch and self.acks.epoch_of(seq_key) not in (None, 0, msg.epoch):
            self._log_restart(key, msg, last)  # another process under this id
            last = None
        if last is not None and msg.seq <= last:
            if (msg.seq != 0 and seq_key not in self._resumed
                    and last - msg.seq <= RESTART_BELOW):
                return self._refuse(msg, "duplicate", f"{key}: seq {msg.seq} <= last {last}")
            # seq 0 starts a stream: the actor restarted under its id; so does a seq far below
            # the last (the new stream's first chunks did not count). After a resume, the
            # actor may have restarted since the checkpoint (its new stream is past 0 now):
            # its first chunk starts the stream too. Nothing between is countable
            self._log_restart(key, msg, last)
            last = None
        name = self.task_names[msg.task]
        with self.lock:
            self.replay.insert(msg.task, batch)
            self.received[msg.task] += msg.n
            self._remember(seq_key, msg.seq)
            self.acks.counted(seq_key, msg.seq, msg.epoch)  # after counting (control reads it first)
            self._resumed.discard(seq_key)
        if last is not None and msg.seq > last + 1:
            self.metrics.transitions_lost.labels(name).inc(msg.seq - last - 1)
        self.metrics.transitions_received.labels(name).inc(msg.n)
        self.metrics.policy_lag.observe(max(0, self.version() - msg.policy_version))
        return True

    def _log_restart(self, key: str, msg: wire.Transitions, last: int) -> None:
        self._log.warning("restart", "%s: actor %s restarted its stream (seq %d after %d)",
                          key, msg.actor, msg.seq, last)

    def _batch(self, key: str, msg: wire.Transitions) -> dict[str, np.ndarray] | None:
        """The chunk's rows as replay stores them; None, refused, for a goal not its task's."""
        batch = {"obs": msg.obs, "action": msg.action, "reward": msg.reward,
                 "next_obs": msg.next_obs, "terminated": msg.terminated}
        if msg.goal is not None and self.goals is None:
            batch["goal"] = msg.goal
        elif msg.goal is not None:
            want = self.goals[msg.task]
            if not np.allclose(msg.goal, want, rtol=0.0, atol=GOAL_TOL):
                self._refuse(msg, "field", f"{key}: goal is not task {msg.task}'s {want.tolist()}")
                return None
            batch["goal"] = np.broadcast_to(want, msg.goal.shape)
        return batch

    def _remember(self, stream: tuple[str, int], seq: int) -> None:
        """``seq`` as ``stream``'s last, the stream moved to the end (the dict is in order of
        use); beyond :attr:`max_streams` the least recently used one is forgotten."""
        self.last_seq[stream] = seq
        self.last_seq.move_to_end(stream)
        self._trim()

    def _trim(self) -> None:
        while len(self.last_seq) > self.max_streams:
            self.last_seq.popitem(last=False)

    def _refuse(self, msg: wire.Transitions, reason: str, detail: str) -> bool:
        """:meth:`_reject` a decoded chunk, acked as refused."""
        self.acks.refused((msg.actor, msg.task), msg.seq, msg.epoch)
        return self._reject(reason, detail)

    def _reject(self, reason: str, detail: str) -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.metrics.messages_rejected.labels(reason).inc()
        self._log.warning(reason, "rejected chunk (%s): %s", reason, detail[:300])
        return False

    def state_dict(self) -> dict[str, object]:
        return {"received": self.received.copy(),
                "last_seq": [[a, t, s] for (a, t), s in self.last_seq.items()]}

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.received[...] = state["received"]
        self.last_seq = OrderedDict(((a, int(t)), int(s)) for a, t, s in state["last_seq"])  # type: ignore[union-attr]
        self._trim()  # a checkpoint from before the bound may hold more
        self._resumed = set(self.last_seq)
