"""The message bus: one small interface, a Zenoh 1.x adapter and an in-process fake.

Services talk only to :class:`Bus`. :class:`ZenohBus` is the real transport; :class:`LocalBus`
(several of them sharing a :class:`LocalNetwork`) gives the same semantics in one process, so the
learner, actor and evaluator can be unit-tested without sockets. Key expressions come from
:mod:`mintrl.wire`; ``*`` matches one chunk, ``**`` any number of chunks (zenoh's rules).
The interface and key rules live in :mod:`mintrl.busapi`, the fake in :mod:`mintrl.localbus`;
import every name from here.

Callbacks run on bus threads (zenoh: one Python thread per subscription; LocalBus: the thread that
calls ``put``), never on the caller's event loop: hand work over with a queue. A callback that
raises is logged and the subscription keeps running. Do not call :meth:`Bus.close` from inside a
callback; set an event and close from the main thread.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
from dataclasses import dataclass, replace
from typing import Any

import zenoh

from mintrl.busapi import (
    AddressInUseError,
    Bus,
    BusClosedError,
    BusError,
    Handle,
    LatestValue,
    LivelinessCallback,
    Publisher,
    QueryHandler,
    SampleCallback,
    T,
    _safe,
    _split_reply,
    check_key_expr,
    key_intersects,
)
from mintrl.localbus import LocalBus, LocalNetwork

__all__ = [
    "MODES", "AddressInUseError", "Bus", "BusClosedError", "BusConfig", "BusError", "Handle", "LatestValue",
    "LivelinessCallback", "LocalBus", "LocalNetwork", "Publisher", "QueryHandler",
    "SampleCallback", "T", "ZenohBus", "check_key_expr", "key_intersects", "zenoh_config",
]

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """How a process joins the network. Multicast scouting is always off."""

    mode: str = "peer"
    """Zenoh mode: ``"peer"``, ``"client"`` or ``"router"``. Connect without listening as a
    client: a hub (peer or router) forwards to clients but not between two peers."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. ``("tcp/0.0.0.0:7447",)``; empty: listen nowhere."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to, e.g. ``("tcp/learner:7447",)``."""
    connect_timeout_s: float | None = None
    """How long opening waits for ``connect`` (None: zenoh's default; a client fails at once,
    a peer goes on retrying in the background); ``math.inf``: wait forever."""
    # Authentication and TLS go here as typed fields (user, password, dictionary_file,
    # root_ca_certificate, listen_private_key, ...) mapped in zenoh_config(). Until then:
    zenoh_json5: tuple[tuple[str, str], ...] = ()
    """Raw extra settings ``(path, json5 value)`` applied last, e.g.
    ``("transport/auth/usrpwd/user", '"actor"')``."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"BusConfig.mode {self.mode!r} not in {MODES}")
        for name in ("listen", "connect", "zenoh_json5"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f"BusConfig.{name} must be a sequence, not the string {value!r}")
            object.__setattr__(self, name, tuple(value))


def _redacted(config: BusConfig) -> str:
    """``config`` for a message or log: the values of secret settings (passwords) replaced."""
    extra = tuple((k, '"***"' if k.rsplit("/", 1)[-1] == "password" else v)
                  for k, v in config.zenoh_json5)
    return repr(replace(config, zenoh_json5=extra))


def zenoh_config(config: BusConfig) -> zenoh.Config:
    """The ``zenoh.Config`` for ``config`` (values are JSON5 text)."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(config.mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(config.connect)))
    if config.connect_timeout_s is not None:
        t = config.connect_timeout_s
        c.insert_json5("connect/timeout_ms", "-1" if math.isinf(t) else str(int(t * 1000)))
    for path, value in config.zenoh_json5:
        c.insert_json5(path, value)
    return c


# ---------------------------------------------------------------------------- zenoh

class _ZenohHandle:
    def __init__(self, entity: Any) -> None:
        self._entity: Any = entity

    def close(self) -> None:
        entity, self._entity = self._entity, None
        if entity is not None:
            with contextlib.suppress(zenoh.ZError):  # session already closed: nothing to undeclare
                entity.undeclare()


class _ZenohPublisher(_ZenohHandle):
    def __init__(self, bus: ZenohBus, publisher: zenoh.Publisher) -> None:
        super().__init__(publisher)
        self._bus, self._pub = bus, publisher

    def put(self, payload: bytes) -> None:
        if self._entity is None or self._bus.closed:
            raise BusClosedError(f"publisher on {self._pub.key_expr} is closed")
        try:
            self._pub.put(payload)
        except zenoh.ZError as exc:
            raise (BusClosedError if self._bus.closed else BusError)(str(exc)) from exc


class _ZenohLatest(_ZenohHandle):
    def __init__(self, subscriber: zenoh.Subscriber[Any]) -> None:
        super().__init__(subscriber)
        self._sub = subscriber

    def take(self) -> tuple[str, bytes] | None:
        if self._entity is None:
            return None
        try:
            sample = self._sub.try_recv()
        except zenoh.ZError:
            return None
        if sample is None:
            return None
        return str(sample.key_expr), sample.payload.to_bytes()


class ZenohBus(Bus):
    """A :class:`Bus` over one zenoh session."""

    def __init__(self, config: BusConfig) -> None:
        self.config = config
        self._lock = threading.Lock()
        self.closed = False
        try:
            self._session = zenoh.open(zenoh_config(config))
        except zenoh.ZError as exc:
            in_use = "Address already in use" in str(exc)  # zenoh's words for os error 98
            raise (AddressInUseError if in_use else BusError)(
                f"cannot open a zenoh session with {_redacted(config)}: {exc}") from exc

    def _live(self, key_expr: str | None = None, concrete: bool = False) -> zenoh.Session:
        if self.closed:
            raise BusClosedError("bus is closed")
        if key_expr is not None:
            check_key_expr(key_expr, concrete)  # the same ValueError as LocalBus
        return self._session

    def publisher(self, key: str, *, block: bool, urgent: bool = False) -> Publisher:
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        priority = zenoh.Priority.INTERACTIVE_HIGH if urgent else zenoh.Priority.DATA
        pub = self._live(key, concrete=True).declare_publisher(key, congestion_control=cc,
                                             reliability=zenoh.Reliability.RELIABLE,
                                             priority=priority)
        return _ZenohPublisher(self, pub)

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                _safe(key_expr, callback, str(sample.key_expr), sample.payload.to_bytes())

        return _ZenohHandle(self._live(key_expr).declare_subscriber(key_expr, on_sample))

    def subscribe_latest(self, key_expr: str) -> LatestValue:
        ring = zenoh.handlers.RingChannel(1)
        return _ZenohLatest(self._live(key_expr).declare_subscriber(key_expr, ring))

    def queryable(self, key_expr: str, handler: QueryHandler) -> Handle:
        def on_query(query: zenoh.Query) -> None:
            with query:  # dropping the query sends the final reply: the get returns at once
                key = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else b""
                reply = _split_reply(_safe(key_expr, handler, key, payload), key)
                if reply is not None:
                    try:
                        query.reply(*reply)
                    except zenoh.ZError:
                        log.exception("reply on %s to a query on %s failed", reply[0], key)

        return _ZenohHandle(self._live(key_expr).declare_queryable(key_expr, on_query))

    def get(self, key_expr: str, payload: bytes, timeout: float) -> list[tuple[str, bytes]]:
        replies = self._live(key_expr).get(key_expr, payload=payload, timeout=timeout,
                                   target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        out = []
        for reply in replies:  # ends when every queryable has answered, or at the timeout
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            elif reply.err is not None:
                log.warning("error reply to %s: %s", key_expr, reply.err.payload.to_bytes())
        return out

    def declare_token(self, key: str) -> Handle:
        return _ZenohHandle(self._live(key, concrete=True).liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle:
        def on_sample(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            _safe(key_expr, callback, str(sample.key_expr), alive)

        liveliness = self._live(key_expr).liveliness()
        return _ZenohHandle(liveliness.declare_subscriber(key_expr, on_sample, history=True))

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
        try:
            self._session.close()  # undeclares everything; callback threads end
        except zenoh.ZError:
            log.exception("closing the zenoh session failed")
