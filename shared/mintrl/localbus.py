"""The in-process fake bus: several :class:`LocalBus` sharing a :class:`LocalNetwork`.

It gives the semantics of :class:`~mintrl.bus.ZenohBus` for our keys in one process, without
sockets, so the learner, actor and evaluator can be unit-tested. Import it from :mod:`mintrl.bus`.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from mintrl.busapi import (
    Bus,
    BusClosedError,
    Handle,
    LatestValue,
    LivelinessCallback,
    Publisher,
    QueryHandler,
    SampleCallback,
    _safe,
    _split_reply,
    check_key_expr,
    key_intersects,
)

log = logging.getLogger("mintrl.bus")  # the logger LocalBus always used


class _Entry:
    """One declaration on a LocalNetwork (subscriber, queryable, token or watcher)."""

    def __init__(self, bus: LocalBus, table: list[_Entry], expr: str, fn: Any = None) -> None:
        self.bus, self.table, self.expr, self.fn = bus, table, expr, fn
        self.active = True
        self.serial = threading.RLock()  # one callback at a time per declaration, as in zenoh

    def call(self, *args: Any) -> Any:
        with self.serial:
            return _safe(self.expr, self.fn, *args) if self.active else None

    def close(self) -> None:
        self.bus.network.undeclare(self)


class _LocalPublisher:
    def __init__(self, bus: LocalBus, key: str) -> None:
        self._bus, self._key, self._closed = bus, key, False

    def put(self, payload: bytes) -> None:
        if self._closed or self._bus.closed:
            raise BusClosedError(f"publisher on {self._key} is closed")
        self._bus.network.put(self._key, bytes(payload))

    def close(self) -> None:
        self._closed = True


class _LocalLatest:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: tuple[str, bytes] | None = None
        self.entry: _Entry | None = None

    def offer(self, key: str, payload: bytes) -> None:
        with self._lock:
            self._value = (key, payload)

    def take(self) -> tuple[str, bytes] | None:
        with self._lock:
            value, self._value = self._value, None
        return value

    def close(self) -> None:
        if self.entry is not None:
            self.entry.close()


class LocalNetwork:
    """What several :class:`LocalBus` share. Delivery is synchronous: ``put`` and ``get`` run the
    matching callbacks in the calling thread before they return (so ``get``'s timeout is moot);
    the callbacks of one declaration never run concurrently, as on zenoh's per-subscription
    thread."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self.subscribers: list[_Entry] = []
        self.queryables: list[_Entry] = []
        self.tokens: list[_Entry] = []
        self.watchers: list[_Entry] = []

    def declare(self, entry: _Entry) -> _Entry:
        with self._lock:
            entry.table.append(entry)
            entry.bus.entries.append(entry)
        return entry

    def undeclare(self, entry: _Entry) -> None:
        with self._lock:
            if not entry.active:
                return
            entry.active = False
            entry.table.remove(entry)
            entry.bus.entries.remove(entry)
            gone = entry.table is self.tokens and not self._alive(entry.expr)
            watchers = self._matching(self.watchers, entry.expr) if gone else []
        for w in watchers:
            w.call(entry.expr, False)

    def _alive(self, key: str) -> bool:
        return any(t.expr == key for t in self.tokens)

    def _matching(self, table: list[_Entry], key: str) -> list[_Entry]:
        return [e for e in table if key_intersects(e.expr, key)]

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = self._matching(self.subscribers, key)
        for sub in targets:
            sub.call(key, payload)

    def get(self, key_expr: str, payload: bytes) -> list[tuple[str, bytes]]:
        with self._lock:
            targets = self._matching(self.queryables, key_expr)
        out = []
        for q in targets:
            reply = _split_reply(q.call(key_expr, payload), key_expr)
            if reply is not None and key_intersects(reply[0], key_expr):
                out.append(reply)
            elif reply is not None:
                log.error("reply key %s does not match the query %s: dropped", reply[0], key_expr)
        return out

    def declare_token(self, entry: _Entry) -> None:
        with self._lock:
            born = not self._alive(entry.expr)
            self.declare(entry)
            watchers = self._matching(self.watchers, entry.expr) if born else []
        for w in watchers:
            w.call(entry.expr, True)

    def watch(self, entry: _Entry) -> None:
        with self._lock:
            self.declare(entry)
            alive = sorted({t.expr for t in self._matching(self.tokens, entry.expr)})
        for key in alive:
            entry.call(key, True)


class LocalBus(Bus):
    """A :class:`Bus` on a :class:`LocalNetwork`, with zenoh's semantics for our keys."""

    def __init__(self, network: LocalNetwork) -> None:
        self.network = network
        self.entries: list[_Entry] = []
        self.closed = False

    def _check(self, key_expr: str, concrete: bool = False) -> str:
        if self.closed:
            raise BusClosedError("bus is closed")
        return check_key_expr(key_expr, concrete)

    def publisher(self, key: str, *, block: bool, urgent: bool = False) -> Publisher:
        return _LocalPublisher(self, self._check(key, concrete=True))

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        net = self.network
        return net.declare(_Entry(self, net.subscribers, self._check(key_expr), callback))

    def subscribe_latest(self, key_expr: str) -> LatestValue:
        latest = _LocalLatest()
        net = self.network
        latest.entry = net.declare(_Entry(self, net.subscribers, self._check(key_expr),
                                          latest.offer))
        return latest

    def queryable(self, key_expr: str, handler: QueryHandler) -> Handle:
        net = self.network
        return net.declare(_Entry(self, net.queryables, self._check(key_expr), handler))

    def get(self, key_expr: str, payload: bytes, timeout: float) -> list[tuple[str, bytes]]:
        return self.network.get(self._check(key_expr), bytes(payload))

    def declare_token(self, key: str) -> Handle:
        entry = _Entry(self, self.network.tokens, self._check(key, concrete=True))
        self.network.declare_token(entry)
        return entry

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle:
        entry = _Entry(self, self.network.watchers, self._check(key_expr), callback)
        self.network.watch(entry)
        return entry

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for entry in list(self.entries):
            entry.close()
