"""What ``control`` acks: per (actor, task) stream, the last ``seq`` the learner has dealt with.

An actor counts a sent chunk as in flight until control acks it (docs/protocol.md 4.3). A
stream's ack is the ``seq`` of its last chunk counted in ``received`` (a restarted stream's may
go down), or higher, up to a chunk of the same process refused since (a refused chunk never
counts: the actor may step its rows again), with the ``epoch`` of the process that sent it: an
actor uses only acks of its own epoch, so a process restarted under the same id never takes
its predecessor's ack for its own. Ingest records both on its delivery thread; control reads a
snapshot from any thread, before it reads ``received``, so every chunk acked is in the
``received`` it sends.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict

ACK_WINDOW_S = 10.0
"""Control acks the streams heard from in this many seconds (an actor's chunks in flight are
acked within a control period; a stream silent longer has nothing in flight to ack). Longer
than the actors' ``LOST_S``."""
MAX_ACKS = 8192
"""The most streams one control message acks (a stream per task and actor on it: 200 goal
buckets shared by 40 actors). With more heard in the window the message carries no acks, and
actors time their chunks instead, as under a learner that sends none; leaving some streams out
would hold their actors' chunks in flight for the actors' full timeout. 8,192 streams with
128-character ids and 63-bit epochs, with 65,536 tasks' counts, make a 2.4 MB message, within
control's 4 MiB."""

Stream = tuple[str, int]


class AckBook:
    def __init__(self) -> None:
        self._heard: OrderedDict[Stream, tuple[int, int, float]] = OrderedDict()
        """Each stream's ack, its epoch and when it was last heard, the latest last."""
        self._lock = threading.Lock()  # not the replay's: a checkpoint's copy never holds it

    def counted(self, stream: Stream, seq: int, epoch: int) -> None:
        """``stream``'s chunk ``seq`` is counted in ``received`` (call after counting it)."""
        self._set(stream, seq, epoch, refused=False)

    def refused(self, stream: Stream, seq: int, epoch: int) -> None:
        """``stream``'s chunk ``seq`` was refused: it never counts, nor does any of the same
        process before it that has not yet (chunks arrive in order). A refusal never lowers an
        ack, nor moves one of another epoch (a stray chunk under an actor's id)."""
        self._set(stream, seq, epoch, refused=True)

    def epoch_of(self, stream: Stream) -> int | None:
        """The epoch of ``stream``'s ack, heard in the last :data:`ACK_WINDOW_S`, or None."""
        with self._lock:
            old = self._heard.get(stream)
        return None if old is None or old[2] < time.monotonic() - ACK_WINDOW_S else old[1]

    def _set(self, stream: Stream, seq: int, epoch: int, refused: bool) -> None:
        now = time.monotonic()
        with self._lock:
            heard = self._heard
            old = heard.get(stream)
            if old is not None and old[2] < now - ACK_WINDOW_S:
                old = None  # expired: in no snapshot
            if refused and old is not None:
                if old[1] != epoch:
                    return
                seq = max(seq, old[0])
            heard[stream] = (seq, epoch, now)
            heard.move_to_end(stream)
            while len(heard) > MAX_ACKS + 1 or next(iter(heard.values()))[2] < now - ACK_WINDOW_S:
                heard.popitem(last=False)

    def snapshot(self) -> dict[str, dict[int, tuple[int, int]]] | None:
        """``{actor: {task: (ack, epoch)}}`` of the streams heard from in the last
        :data:`ACK_WINDOW_S`, or None when there were more than :data:`MAX_ACKS`."""
        old = time.monotonic() - ACK_WINDOW_S
        with self._lock:
            items = [(s, (a, e)) for s, (a, e, t) in self._heard.items() if t >= old]
        if len(items) > MAX_ACKS:
            return None
        out: dict[str, dict[int, tuple[int, int]]] = {}
        for (actor, task), ack in items:
            out.setdefault(actor, {})[task] = ack
        return out
