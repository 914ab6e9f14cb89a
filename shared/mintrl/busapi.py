"""The bus interface: the :class:`Bus` ABC, handle protocols, errors and key-expression rules.

:mod:`mintrl.bus` (the Zenoh adapter, :class:`~mintrl.bus.ZenohBus`) and :mod:`mintrl.localbus`
(the in-process fake) both implement it; import these names from :mod:`mintrl.bus`. Key
expressions follow zenoh's rules: ``*`` matches one chunk, ``**`` any number of chunks.
"""

from __future__ import annotations

import functools
import logging
from abc import ABC, abstractmethod
from collections.abc import Callable
from types import TracebackType
from typing import Any, Protocol, TypeVar

log = logging.getLogger("mintrl.bus")  # one logger for every bus module, as before the split

SampleCallback = Callable[[str, bytes], None]
QueryHandler = Callable[[str, bytes], Any]  # returns bytes, (reply_key, bytes) or None
LivelinessCallback = Callable[[str, bool], None]
T = TypeVar("T")


class BusError(RuntimeError):
    """The transport failed (could not open, could not send)."""


class BusClosedError(BusError):
    """The bus (or the session behind it) is closed."""


class AddressInUseError(BusError):
    """An endpoint to listen on is held by another process."""


class Handle(Protocol):
    def close(self) -> None: ...


class Publisher(Protocol):
    def put(self, payload: bytes) -> None: ...
    def close(self) -> None: ...


class LatestValue(Protocol):
    def take(self) -> tuple[str, bytes] | None:
        """The newest ``(key, payload)`` received since the last take, or None; never blocks."""
    def close(self) -> None: ...


class Bus(ABC):
    """Publish/subscribe, query/reply and liveliness over key expressions."""

    closed: bool

    @abstractmethod
    def publisher(self, key: str, *, block: bool, urgent: bool = False) -> Publisher:
        """A publisher on ``key``. ``block=True``: reliable and congestion BLOCK (never drops,
        ``put`` waits); ``block=False``: congestion DROP (for latest-wins data). ``urgent``:
        sent ahead of other traffic on a link (Zenoh's interactive priority): small control
        messages must not queue behind megabytes of params on a saturated link."""

    @abstractmethod
    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        """Call ``callback(key, payload)`` for every sample on ``key_expr``, in order."""

    @abstractmethod
    def subscribe_latest(self, key_expr: str) -> LatestValue:
        """Keep only the newest sample on ``key_expr`` (for params)."""

    @abstractmethod
    def queryable(self, key_expr: str, handler: QueryHandler) -> Handle:
        """Answer queries: ``handler(query_key, payload)`` returns the reply payload (sent on the
        query's key), ``(reply_key, payload)``, or None for no reply."""

    @abstractmethod
    def get(self, key_expr: str, payload: bytes, timeout: float) -> list[tuple[str, bytes]]:
        """Query every matching queryable; the ``(key, payload)`` replies within ``timeout`` s."""

    @abstractmethod
    def declare_token(self, key: str) -> Handle:
        """A liveliness token, alive until closed or until this bus closes (or dies)."""

    @abstractmethod
    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle:
        """``callback(key, alive)`` when tokens appear/disappear; tokens alive now are reported
        at once."""

    @abstractmethod
    def close(self) -> None:
        """Undeclare everything and leave; idempotent."""

    def __enter__(self: T) -> T:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _safe(what: str, fn: Callable[..., T], *args: Any) -> T | None:
    """Run a user callback on a bus thread: an exception is logged, never propagated."""
    try:
        return fn(*args)
    except Exception:
        log.exception("bus callback for %s failed", what)
        return None


def _split_reply(reply: Any, query_key: str) -> tuple[str, bytes] | None:
    """``(key, payload)`` of a handler's answer; None (logged) for anything malformed."""
    if isinstance(reply, (bytes, bytearray, memoryview)):
        return query_key, bytes(reply)
    if (isinstance(reply, tuple) and len(reply) == 2 and isinstance(reply[0], str)
            and isinstance(reply[1], (bytes, bytearray, memoryview))):
        return reply[0], bytes(reply[1])
    if reply is not None:
        log.error("query handler for %s returned %s, not bytes or (key, bytes)", query_key,
                  type(reply).__name__)
    return None


# ---------------------------------------------------------------------------- key expressions

def _chunks_intersect(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        return all(c == "**" for c in a + b)
    if a[0] == "**":
        return _chunks_intersect(a[1:], b) or _chunks_intersect(a, b[1:])
    if b[0] == "**":
        return _chunks_intersect(a, b[1:]) or _chunks_intersect(a[1:], b)
    if a[0] == b[0] or a[0] == "*" or b[0] == "*":
        return _chunks_intersect(a[1:], b[1:])
    return False


@functools.lru_cache(maxsize=4096)
def key_intersects(a: str, b: str) -> bool:
    """Whether key expressions ``a`` and ``b`` share a key (``*``: one chunk, ``**``: any)."""
    return _chunks_intersect(tuple(a.split("/")), tuple(b.split("/")))


def check_key_expr(key_expr: str, concrete: bool = False) -> str:
    """Raise ValueError unless ``key_expr`` is canonical for our use (what zenoh would accept)."""
    chunks = key_expr.split("/") if isinstance(key_expr, str) else [""]
    bad = any(c == "" or "#" in c or "?" in c or "$" in c or ("*" in c and c not in ("*", "**"))
              for c in chunks)
    doubled = any(x == y == "**" for x, y in zip(chunks, chunks[1:], strict=False))
    if bad or doubled or (concrete and any("*" in c for c in chunks)):
        raise ValueError(f"invalid {'key' if concrete else 'key expression'} {key_expr!r}")
    return key_expr
