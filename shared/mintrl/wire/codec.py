"""msgpack framing of v1 payloads and the checked field readers the decoders share."""

from __future__ import annotations

import math
import re
import threading
from typing import Any

import msgpack

from mintrl.wire.base import (
    _MAX_CONTAINER,
    _MAX_STR,
    _RUN_RE,
    MAX_NAME_LEN,
    MAX_OBJECTS,
    MAX_TASKS,
    PROTOCOL_VERSION,
    WireError,
    _short,
)


def _header_table() -> tuple[list[int], list[int]]:
    """Per msgpack first byte: bytes of a length field (str, bin, ext) and bytes after it
    besides the body it gives (ext's type), or for every other header the bytes it spans."""
    length, after = [0] * 256, [0] * 256
    for first in range(0xa0, 0xc0):  # fixstr
        after[first] = first & 0x1F
    for first, n in ((0xca, 4), (0xcb, 8), (0xcc, 1), (0xcd, 2), (0xce, 4), (0xcf, 8), (0xd0, 1),
                     (0xd1, 2), (0xd2, 4), (0xd3, 8), (0xd4, 2), (0xd5, 3), (0xd6, 5), (0xd7, 9),
                     (0xd8, 17), (0xdc, 2), (0xdd, 4), (0xde, 2), (0xdf, 4)):
        after[first] = n  # numbers, fixext (type + data), array and map counts
    for firsts, extra in (((0xc4, 0xc5, 0xc6), 0), ((0xd9, 0xda, 0xdb), 0), ((0xc7, 0xc8, 0xc9), 1)):
        for first, n in zip(firsts, (1, 2, 4), strict=True):
            length[first], after[first] = n, extra  # bin, str, ext: a length, then the body
    return length, after


_LENGTH, _AFTER = _header_table()


def _objects_over(payload: memoryview, limit: int) -> bool:
    """Whether ``payload`` holds more than ``limit`` msgpack objects, found without building
    any: each object is one header, and a container's entries are the headers after it, so
    walking the headers (skipping str, bin and ext bodies) counts them all, the unfinished
    containers' values included. Without this, unknown fields of one-byte empty maps made a
    64 MiB payload about 4.5 GB of Python objects before any field was checked. A payload cut
    short or malformed ends the walk; msgpack then refuses it."""
    pos, end = 0, len(payload)
    for _ in range(limit):
        if pos >= end:
            return False
        first = payload[pos]
        n = _LENGTH[first]
        if n:
            pos += 1 + n + int.from_bytes(payload[pos + 1:pos + 1 + n], "big") + _AFTER[first]
        else:
            pos += 1 + _AFTER[first]
    return pos < end


def _refuse_ext(code: int, _data: bytes) -> None:
    """msgpack's hook for extension types: the protocol has none (``max_ext_len=0`` alone still
    lets an extension with an empty body through)."""
    raise ValueError(f"extension type {code}: the protocol uses none")


def _unpack(payload: bytes, kind: str, limit: int, max_container: int = _MAX_CONTAINER
            ) -> dict[str, Any]:
    """msgpack-decode a v1 map of ``kind``, bounded by ``limit`` bytes and :data:`MAX_OBJECTS`
    objects (counted only in payloads longer than that: each object takes a byte at least)."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("decode", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > limit:
        raise WireError("too_large", f"{len(payload)} bytes > {limit}")
    if len(payload) > MAX_OBJECTS and _objects_over(memoryview(payload).cast("B"), MAX_OBJECTS):
        raise WireError("too_large", f"more than {MAX_OBJECTS} msgpack objects")
    try:
        m = msgpack.unpackb(payload, max_bin_len=limit, max_str_len=_MAX_STR,
                            max_array_len=max_container, max_map_len=max_container,
                            max_ext_len=0, ext_hook=_refuse_ext)
    except Exception as exc:  # msgpack raises several types (ValueError, StackError, ...)
        raise WireError("decode", f"{type(exc).__name__}: {_short(str(exc))}") from None
    if type(m) is not dict:
        raise WireError("decode", f"payload is a {type(m).__name__}, not a map")
    v = m.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise WireError("version", f"v={_short(v)}, expected {PROTOCOL_VERSION}")
    if m.get("kind") != kind:
        raise WireError("kind", f"kind={_short(m.get('kind'))}, expected {kind!r}")
    if not all(type(k) is str and len(k) <= MAX_NAME_LEN for k in m):
        raise WireError("field", f"field names must be strings of <= {MAX_NAME_LEN} characters")
    return m


def _get(m: dict[str, Any], name: str) -> Any:
    try:
        return m[name]
    except KeyError:
        raise WireError("field", f"missing field {name!r}") from None


def _uint(m: dict[str, Any], name: str, lo: int = 0, hi: int | None = None) -> int:
    v = _get(m, name)
    if type(v) is not int or v < lo or (hi is not None and v > hi):
        bound = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise WireError("field", f"{name}={_short(v)}: must be an integer {bound}")
    return v


def _text(m: dict[str, Any], name: str, pattern: re.Pattern[str] | None = None,
          max_len: int = MAX_NAME_LEN) -> str:
    v = _get(m, name)
    if type(v) is not str or len(v) > max_len or (pattern is not None and not pattern.fullmatch(v)):
        raise WireError("field", f"{name}={_short(v)}: must be a string" +
                        (f" matching {pattern.pattern}" if pattern else f" of <= {max_len} chars"))
    return v


def _check_run_field(m: dict[str, Any], run: str | None) -> str:
    value = _text(m, "run", _RUN_RE)
    if run is not None and value != run:
        raise WireError("key_mismatch", f"payload run={value!r} on run {run!r}")
    return value


def _finite(v: Any, name: str) -> float:
    if type(v) is not float and type(v) is not int:
        raise WireError("field", f"{name}={_short(v)}: must be a number")
    if not math.isfinite(v):
        raise WireError("nonfinite", f"{name}={v!r}")
    return float(v)


def _str_map(m: dict[str, Any], name: str) -> dict[str, Any]:
    v = _get(m, name)
    if type(v) is not dict or not all(type(k) is str and len(k) <= MAX_NAME_LEN for k in v):
        raise WireError("field", f"{name}: must be a map with string keys")
    return v


def _entries(v: Any, name: str) -> None:
    """``too_large`` for a list or map of more than :data:`MAX_TASKS` entries (one per task)."""
    if len(v) > MAX_TASKS:
        raise WireError("too_large", f"{name}: {len(v)} entries > {MAX_TASKS}")


def _number_map(m: dict[str, Any], name: str, unit_interval: bool = False) -> dict[str, float]:
    v = _str_map(m, name)
    _entries(v, name)
    out = {k: _finite(x, f"{name}[{k!r}]") for k, x in v.items()}
    if unit_interval and not all(0.0 <= x <= 1.0 for x in out.values()):
        raise WireError("field", f"{name}: values must lie in [0, 1]")
    return out


def _counts(m: dict[str, Any], name: str) -> tuple[int, ...]:
    v = _get(m, name)
    if type(v) is not list or any(type(a) is not int or a < 0 for a in v):
        raise WireError("field", f"{name}: must be a list of non-negative integers")
    _entries(v, name)
    return tuple(v)


_local = threading.local()


def _pack(body: dict[str, Any]) -> bytes:
    """msgpack with one reused Packer per thread (10x faster than packb for big payloads)."""
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True)
    try:
        return packer.pack(body)
    except BaseException:
        packer.reset()
        raise
