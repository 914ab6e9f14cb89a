"""Frozen, keyword-only configuration dataclasses and the CLI generated from them.

Every configurable value is a field declared with :func:`setting`, which carries its help text.
:func:`add_arguments` turns a dataclass into argparse options (``--field-name``) and
:func:`from_namespace` builds the frozen instance back, so the command line, the defaults and the
documentation can never drift apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


def setting(default: Any, help: str, *, choices: tuple[Any, ...] | None = None) -> Any:  # noqa: A002
    """A dataclass field with its help text (and optional choices) attached as metadata."""
    meta = {"help": help, "choices": choices}
    if isinstance(default, (list, dict, set)):
        raise TypeError("use tuples for sequence defaults: configs are frozen")
    return dataclasses.field(default=default, metadata=meta)


def check_choices(cfg: Any) -> None:
    """Every field declared with ``choices`` holds one of them (what argparse checks on the
    command line, for configs built in code)."""
    for f in dataclasses.fields(cfg):
        choices, value = f.metadata.get("choices"), getattr(cfg, f.name)
        if choices is not None and value not in choices:
            raise ValueError(f"{f.name} must be one of {', '.join(map(str, choices))}; "
                             f"got {value!r}")


def _option_name(prefix: str, name: str) -> str:
    return "--" + (prefix + name).replace("_", "-")


def _base_type(tp: Any) -> tuple[Any, bool]:
    """Strip ``X | None``; returns (type, optional)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0], True
    return tp, False


def _parser_for(tp: Any) -> Callable[[str], Any]:
    if tp is bool:
        return _parse_bool
    if typing.get_origin(tp) is tuple:
        (item,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        return lambda s: tuple(item(v) for v in s.split(",") if v != "")
    return tp


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {text!r}")


def add_arguments(parser: argparse.ArgumentParser, cls: type, prefix: str = "") -> None:
    """Add one ``--option`` per field of the dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(cls.__name__, (cls.__doc__ or "").strip().split("\n")[0])
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp, optional = _base_type(hints[f.name])
        conv = _parser_for(tp)
        if optional:
            conv = _optional(conv)
        help_text = f.metadata.get("help", "")
        group.add_argument(
            _option_name(prefix, f.name),
            dest=prefix + f.name,
            type=conv,
            default=dataclasses.MISSING,
            choices=f.metadata.get("choices"),
            help=f"{help_text} (default: {f.default!r})",
        )


def _optional(conv: Callable[[str], Any]) -> Callable[[str], Any]:
    return lambda s: None if s.lower() in ("none", "") else conv(s)


def from_namespace(cls: type[T], ns: argparse.Namespace, prefix: str = "", **overrides: Any) -> T:
    """Build ``cls`` from parsed arguments; unspecified options keep the dataclass default."""
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        v = getattr(ns, prefix + f.name, dataclasses.MISSING)
        if v is not dataclasses.MISSING:
            values[f.name] = v
    values.update(overrides)
    return cls(**values)


def as_dict(cfg: Any) -> dict[str, Any]:
    """A JSON/msgpack-friendly dict of a config dataclass (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


class SettingError(ValueError):
    """A bad setting found only while a service builds (e.g. against a checkpoint): a service
    exits 2 with its message, as for a bad option, and is not restarted."""


def require(ok: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``ok``: config validation with a clear message."""
    if not ok:
        raise ValueError(message)


_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/\S+")  # tcp/host:port, tls/..., unixsock-stream//path
_PORT = re.compile(r":(-?\d+)(?:[?#].*)?$")  # an IP endpoint's port (before Zenoh's ?metadata, #config)


def check_endpoints(name: str, endpoints: tuple[str, ...]) -> None:
    """At least one endpoint, each ``<protocol>/<address>`` as Zenoh reads them (a malformed
    one made a client retry for ever, and a listener fail with a traceback once built)."""
    require(bool(endpoints), f"{name} needs at least one endpoint")
    require(len(set(endpoints)) == len(endpoints), f"{name} names an endpoint twice: {endpoints}")
    for e in endpoints:
        require(bool(_ENDPOINT.fullmatch(e)),
                f"{name} endpoint {e!r} is not <protocol>/<address> (e.g. tcp/127.0.0.1:7447)")
        port = _PORT.search(e) if e.split("/", 1)[0] in ("tcp", "tls", "udp", "quic", "ws") else None
        require(port is None or 0 <= int(port.group(1)) <= 65535,
                f"{name} endpoint {e!r}: the port must be in [0, 65535]")


def check_port(name: str, port: int) -> None:
    """A TCP port to bind, 0 turning the server off."""
    require(0 <= port <= 65535, f"{name} must be in [0, 65535] (0: off), got {port}")
