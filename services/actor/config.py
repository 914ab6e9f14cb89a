"""Actor settings (frozen); the CLI of ``python -m services.actor`` is generated from them."""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import socket

from mintrl import wire
from mintrl.config import check_endpoints, check_port, require, setting
from mintrl.envs.push import GOALS_PER_ROLLOUT, PATHS_PER_GOAL


@dataclasses.dataclass(frozen=True, kw_only=True)
class ActorConfig:
    """A stateless actor: asks the learner for tasks, steps their envs, streams transitions."""

    run: str = setting("default", "run name (must match the learner's)")
    connect: tuple[str, ...] = setting(("tcp/127.0.0.1:7447",), "learner endpoints to connect to")
    slots: int = setting(1, "how many tasks this actor hosts")
    security: str = setting("", "JSON file with Zenoh credentials: user/password, TLS (mintrl.security)")
    metrics_port: int = setting(0, "Prometheus /metrics port (0: off)")
    metrics_addr: str = setting("127.0.0.1", "address /metrics binds to")
    metrics_advertise: str = setting("", "host name or address Prometheus reaches /metrics at, told "
                                     "the learner for its /sd/actors (default: metrics_addr; for "
                                     "0.0.0.0 or ::, this machine's address towards the learner)")
    chunk_size: int = setting(50, "env steps per transitions message")
    flush_seconds: float = setting(1.0, "send a partial chunk after this long")
    reask_seconds: float = setting(2.0, "ask for tasks again this often while slots are free")
    ident: str = setting("", "actor id (default: a random one)")
    max_steps_per_s: float = setting(0.0, "cap on env steps per second per task (0: none)")
    goals_per_rollout: int = setting(GOALS_PER_ROLLOUT, "goal-conditioned runs: buckets stepped "
                                     "at once, each on paths_per_goal envs (paper: 9)")
    paths_per_goal: int = setting(PATHS_PER_GOAL, "goal-conditioned runs: envs per bucket (paper: 3)")

    def __post_init__(self) -> None:
        require(1 <= self.slots <= wire.MAX_TASKS,
                f"slots must be in [1, {wire.MAX_TASKS}], got {self.slots}")
        require(1 <= self.chunk_size <= 10_000, f"chunk_size must be in [1, 10000]: {self.chunk_size}")
        require(0 < self.flush_seconds < math.inf,
                f"flush_seconds must be > 0 and finite, got {self.flush_seconds}")
        require(0 < self.reask_seconds < math.inf,
                f"reask_seconds must be > 0 and finite, got {self.reask_seconds}")
        require(self.max_steps_per_s >= 0,
                f"max_steps_per_s must be >= 0 (0: no cap), got {self.max_steps_per_s}")
        check_endpoints("connect", self.connect)
        require(self.goals_per_rollout >= 1 and self.paths_per_goal >= 1,
                "goals_per_rollout and paths_per_goal must be >= 1")
        check_port("metrics_port", self.metrics_port)
        if self.metrics_advertise:  # a host only: the port is metrics_port
            require(bool(_told(self.metrics_advertise, 1)),
                    f"metrics_advertise {self.metrics_advertise!r} is not a host name or address "
                    "(without a port: that is metrics_port)")
        if self.metrics_port and self.metrics_addr not in WILDCARDS:  # told as it is
            require(is_loopback(self.metrics_addr) or bool(_told(self.metrics_addr, 1)),
                    f"metrics_addr {self.metrics_addr!r} cannot be told to Prometheus as this "
                    "actor's /metrics host: set metrics_advertise")


WILDCARDS = ("0.0.0.0", "::", "")
"""Bind addresses that name no host (every interface)."""


def metrics_address(cfg: ActorConfig) -> tuple[str, bool]:
    """``(HOST:PORT, guessed)``: where Prometheus finds this actor's ``/metrics``, sent in every
    ``assign_request`` so that the learner's ``/sd/actors`` lists it ("" to be listed nowhere),
    and whether that depends on a route to the learner not found yet (its first endpoint does
    not resolve yet: worth looking up again later). One route lookup, no packet sent.

    - ``metrics_advertise`` when set;
    - bound to every interface: the address its route to the learner leaves by, which the
      learner's side of the network (where Prometheus usually is) reaches; while that route is
      unknown, this machine's name ("" when that is no host name);
    - bound to a loopback address: that address when the learner is on this machine, else ""
      (a Prometheus next to a learner elsewhere could not reach it, and would scrape whatever
      serves that address on its own machine);
    - bound to another address: that address (the config checked that it can be told).
    """
    port, host = cfg.metrics_port, cfg.metrics_addr
    if port <= 0:
        return "", False
    if cfg.metrics_advertise:
        return host_port(cfg.metrics_advertise, port), False  # checked by the config
    wildcard = host in WILDCARDS
    if not (wildcard or is_loopback(host)):
        return host_port(host, port), False
    route = route_towards(cfg.connect[0], ipv4_only=host == "0.0.0.0")
    if route is None:
        return (_told(socket.gethostname(), port) if wildcard else ""), True
    source, dest = route
    if wildcard:
        return _told(source, port), False
    return (_told(host, port) if is_loopback(dest) or source == dest else ""), False


def _told(host: str, port: int) -> str:
    """``HOST:PORT`` if it passes the wire's check, else "" (a derived name: nothing to tell)."""
    try:
        return wire.check_host_port(host_port(host, port))
    except ValueError:
        return ""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def host_port(host: str, port: int) -> str:
    """``HOST:PORT``, an IPv6 address in brackets."""
    return f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"


def route_towards(endpoint: str, ipv4_only: bool = False) -> tuple[str, str] | None:
    """``(this machine's address, the destination's)`` on the route to a Zenoh ``endpoint``
    (``tcp/HOST:PORT``, with ``?metadata`` or ``#config`` or not), None when it cannot be told
    (no packet is sent: a UDP socket is only connected). ``ipv4_only``: for a server bound to
    ``0.0.0.0``."""
    try:
        where = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
        host, port = where.rsplit(":", 1)
        family = socket.AF_INET if ipv4_only else socket.AF_UNSPEC
        family, _, _, _, addr = socket.getaddrinfo(host.strip("[]"), int(port), family,
                                                   socket.SOCK_DGRAM)[0]
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.connect(addr)
            return (str(s.getsockname()[0]).split("%", 1)[0],  # no IPv6 scope
                    str(s.getpeername()[0]).split("%", 1)[0])
    except (OSError, ValueError, IndexError, UnicodeError):
        return None
