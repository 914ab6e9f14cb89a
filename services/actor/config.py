"""Actor settings (frozen); the CLI of ``python -m services.actor`` is generated from them."""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import socket

from mintrl import wire
from mintrl.config import require, setting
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
        require(self.slots >= 1, f"slots must be >= 1, got {self.slots}")
        require(1 <= self.chunk_size <= 10_000, f"chunk_size must be in [1, 10000]: {self.chunk_size}")
        require(0 < self.flush_seconds < math.inf,
                f"flush_seconds must be > 0 and finite, got {self.flush_seconds}")
        require(0 < self.reask_seconds < math.inf,
                f"reask_seconds must be > 0 and finite, got {self.reask_seconds}")
        require(self.max_steps_per_s >= 0,
                f"max_steps_per_s must be >= 0 (0: no cap), got {self.max_steps_per_s}")
        require(bool(self.connect), "connect needs at least one endpoint")
        require(self.goals_per_rollout >= 1 and self.paths_per_goal >= 1,
                "goals_per_rollout and paths_per_goal must be >= 1")
        if self.metrics_advertise:  # a host only: the port is metrics_port
            try:
                if ":" in self.metrics_advertise:
                    ipaddress.IPv6Address(self.metrics_advertise.strip("[]"))
                wire.check_host_port(host_port(self.metrics_advertise, 1))
            except ValueError:
                raise ValueError(f"metrics_advertise {self.metrics_advertise!r} is not a host name "
                                 "or address (without a port: that is metrics_port)") from None


WILDCARDS = ("0.0.0.0", "::", "")
"""Bind addresses that name no host (every interface)."""


def metrics_address(cfg: ActorConfig) -> str:
    """``HOST:PORT`` where Prometheus finds this actor's ``/metrics``, sent in every
    ``assign_request`` so that the learner's ``/sd/actors`` lists it; "" to be listed nowhere.

    ``metrics_advertise`` when set. Bound to every interface: the address its route to the
    learner leaves by, which the learner's side of the network (where Prometheus usually is)
    reaches; while that route is unknown (the learner's name does not resolve yet:
    :func:`metrics_guessed`) this machine's name, or "" when that is no host name. Bound to a
    loopback address: listed only when the learner is on this machine too (a Prometheus next to
    a learner elsewhere could not reach it, and would scrape whatever serves that address on its
    own machine). Bound to another address: that address."""
    if cfg.metrics_port <= 0:
        return ""
    if cfg.metrics_advertise:
        return host_port(cfg.metrics_advertise, cfg.metrics_port)  # checked by the config
    host = cfg.metrics_addr
    route = local_address_towards(cfg.connect[0], ipv4_only=host == "0.0.0.0")
    if host in WILDCARDS:
        host = route or socket.gethostname()
    elif is_loopback(host) and not (route and is_loopback(route)):
        return ""
    try:
        return wire.check_host_port(host_port(host, cfg.metrics_port))
    except ValueError:
        if cfg.metrics_addr in WILDCARDS:  # a derived name that cannot be told: none
            return ""
        raise ValueError(f"metrics_addr {host!r} cannot be told to Prometheus as this actor's "
                         "/metrics host: set metrics_advertise") from None


def metrics_guessed(cfg: ActorConfig) -> bool:
    """Whether :func:`metrics_address` depends on a route to the learner it could not find
    (its first endpoint does not resolve, yet): worth asking again later."""
    return (cfg.metrics_port > 0 and not cfg.metrics_advertise
            and (cfg.metrics_addr in WILDCARDS or is_loopback(cfg.metrics_addr))
            and local_address_towards(cfg.connect[0]) is None)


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


def local_address_towards(endpoint: str, ipv4_only: bool = False) -> str | None:
    """This machine's address on the route to a Zenoh ``endpoint`` (``tcp/HOST:PORT``, with
    ``?metadata`` or ``#config`` or not), None when it cannot be told (no packet is sent: a UDP
    socket is only connected). ``ipv4_only``: for a server bound to ``0.0.0.0``."""
    try:
        where = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
        host, port = where.rsplit(":", 1)
        family = socket.AF_INET if ipv4_only else socket.AF_UNSPEC
        family, _, _, _, addr = socket.getaddrinfo(host.strip("[]"), int(port), family,
                                                   socket.SOCK_DGRAM)[0]
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.connect(addr)
            return str(s.getsockname()[0]).split("%", 1)[0]  # no IPv6 scope
    except (OSError, ValueError, IndexError):
        return None
