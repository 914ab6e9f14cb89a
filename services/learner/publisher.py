"""Params publishing off the update loop.

The learner's update thread exports the actor's tensors (a numpy copy, so later updates cannot
change them) and hands the message to :class:`ParamsPublisher`; its own thread does the rest:
msgpack encoding and Zenoh's ``put`` of the 3.4 MB message, which together cost the update loop
~8-13 ms per publish, with stalls of up to 360 ms inside ``put`` (BENCHMARKS.md, bench params).

Latest wins: one message waits at most; a newer one replaces it. The encoded bytes of the last
message sent are kept for :meth:`resend` (late joiners).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections.abc import Callable, Iterator

from mintrl import wire

log = logging.getLogger("mintrl.learner")
_RESEND, _STOP = object(), object()


class ParamsPublisher:
    """``put(bytes)`` each submitted :class:`wire.Params` from a daemon thread, latest wins.

    ``on_sent(version)`` runs on that thread after each new message went out."""

    def __init__(self, put: Callable[[bytes], None],
                 on_sent: Callable[[int], None] | None = None) -> None:
        self._put = put
        self._on_sent = on_sent
        self._queue: queue.Queue[object] = queue.Queue(maxsize=1)
        self._cv = threading.Condition()
        self._pending = 0  # items queued or being sent
        self.payload: bytes | None = None  # the last message sent, encoded
        self.version = 0  # its version
        self._thread = threading.Thread(target=self._loop, name="params-publisher", daemon=True)
        self._thread.start()

    def submit(self, msg: wire.Params) -> None:
        """Encode and send ``msg`` soon, replacing a message still waiting."""
        self._enqueue(msg)

    def resend(self) -> None:
        """Send the last message's bytes again, unless something is already on its way."""
        with self._cv:
            if self._pending == 0 and self.payload is not None:
                self._enqueue(_RESEND)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until everything submitted has been sent; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: self._pending == 0, timeout)

    def close(self, timeout: float = 2.0) -> None:
        """Send what is waiting (up to ``timeout`` seconds), then end the thread."""
        self.flush(timeout)
        self._enqueue(_STOP)
        self._thread.join(timeout)

    def _enqueue(self, item: object) -> None:
        with self._cv:  # producers one at a time; the worker only ever takes
            try:
                self._queue.get_nowait()  # latest wins: drop what still waits
            except queue.Empty:
                self._pending += 1
            self._queue.put_nowait(item)

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is _STOP:
                    return
                self._send(item)
            except Exception:  # a failed publish must not end publishing
                log.exception("params publish failed")
            finally:
                with self._cv:
                    self._pending -= 1
                    self._cv.notify_all()

    def _send(self, item: object) -> None:
        if item is _RESEND:
            if self.payload is not None:
                self._put(self.payload)
            return
        assert isinstance(item, wire.Params)
        self.payload = item.encode()
        self._put(self.payload)
        self.version = item.version
        if self._on_sent is not None:
            self._on_sent(item.version)


@contextlib.contextmanager
def repeating(fn: Callable[[], None], period: float) -> Iterator[None]:
    """Call ``fn`` every ``period`` seconds from a thread while the block runs (the learner's
    control, while its loop writes a checkpoint)."""
    done = threading.Event()

    def loop() -> None:
        while not done.wait(period):
            fn()

    thread = threading.Thread(target=loop, name="repeating", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
