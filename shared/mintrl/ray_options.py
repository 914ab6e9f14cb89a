"""The options of ``mintrl ray-actors`` (:mod:`mintrl.ray_actors`), checked before Ray places
anything: a bad one inside a Ray actor would end its process, and Ray would restart it for ever.
Imports no Ray and no torch."""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Sequence


def parse(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="mintrl ray-actors", description=(
        "Place mintrl actor processes on a Ray cluster: Ray places and restarts them, their "
        "data goes over Zenoh to the learner."))
    p.add_argument("--address", default=os.environ.get("RAY_ADDRESS", "auto"),
                   help="Ray cluster to join: HEAD_IP:PORT, or auto (default: $RAY_ADDRESS or auto)")
    p.add_argument("--num-actors", type=int, default=1, help="actor processes to place")
    p.add_argument("--slots", type=int, default=1, help="tasks each actor hosts")
    p.add_argument("--learner", action="append", default=[], metavar="ENDPOINT",
                   help="the learner's Zenoh endpoint, e.g. tcp/10.0.0.5:7447 (repeatable)")
    p.add_argument("--run", default="default", help="run name (must match the learner's)")
    p.add_argument("--num-cpus", type=float, default=1.0, help="CPUs Ray reserves per actor")
    p.add_argument("--memory-mb", type=float, default=None,
                   help="memory Ray reserves per actor, MB (default: 160 + 25 per slot, the "
                   "measured size of an actor; 0: none)")
    p.add_argument("--resources", default="{}",
                   help='custom Ray resources per actor as JSON, e.g. \'{"mintrl": 1}\'')
    p.add_argument("--metrics-port", type=int, default=0,
                   help="/metrics of actor i on this port + i (0: off); the learner's /sd/actors "
                   "lists them for Prometheus (with --metrics-addr 0.0.0.0: at their node's "
                   "address towards the learner)")
    p.add_argument("--metrics-addr", default="127.0.0.1", help="address /metrics binds to")
    p.add_argument("--actor-arg", action="append", default=[],
                   help="extra actor option, e.g. --actor-arg=--chunk-size=100 (repeatable)")
    p.add_argument("--status-seconds", type=float, default=5.0, help="how often to poll actors")
    p.add_argument("--detach", action="store_true",
                   help="leave the actors running (detached named actors) and return")
    p.add_argument("--stop", action="store_true", help="stop the (detached) actors of --run")
    args = p.parse_args(list(argv))
    if args.num_actors < 1 or args.slots < 1:
        p.error("--num-actors and --slots must be >= 1")
    if args.metrics_port and args.metrics_port + args.num_actors - 1 > 65535:
        p.error(f"--metrics-port {args.metrics_port} + {args.num_actors} actors runs past port "
                "65535 (actor i serves /metrics on --metrics-port + i)")
    if args.memory_mb is None:
        args.memory_mb = actor_memory_mb(args.slots)
    if not 0 <= args.memory_mb < 1e7:
        p.error(f"--memory-mb must be >= 0, got {args.memory_mb}")
    if not args.learner and not args.stop:
        p.error("--learner ENDPOINT is required (the learner's Zenoh listen endpoint)")
    _check_amounts(p, args)
    if not args.stop:
        _check_actor_options(p, args)
    return args


def _check_amounts(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``--resources`` a JSON object of amounts, CPUs and the status period finite."""
    try:
        args.resources = json.loads(args.resources)
    except json.JSONDecodeError as e:
        p.error(f"--resources is not JSON: {e}")
    if not (isinstance(args.resources, dict) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < math.inf
            for v in args.resources.values())):
        p.error(f"--resources must be a JSON object of amounts >= 0, got {args.resources!r}")
    if not (0 <= args.num_cpus < math.inf):
        p.error(f"--num-cpus must be >= 0 and finite, got {args.num_cpus}")
    if not (0 < args.status_seconds < math.inf):
        p.error(f"--status-seconds must be > 0 and finite, got {args.status_seconds}")
    if args.stop and args.detach:
        p.error("--stop and --detach do not go together")


def _check_actor_options(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The actors' options as each actor will parse them, checked here: a bad one inside a Ray
    actor would end the process, and Ray would restart it for ever. Files they name (the
    security file) are the cluster nodes' and are not looked for here."""
    from mintrl import wire
    from mintrl.config import add_arguments, from_namespace
    from services.actor.config import ActorConfig

    inner = argparse.ArgumentParser(prog="actor options", allow_abbrev=False)
    add_arguments(inner, ActorConfig)
    try:
        cfg = from_namespace(ActorConfig, inner.parse_args(actor_argv(args, 0)))
        wire.check_run(cfg.run)
        if cfg.ident:  # each actor gets a fresh one per process (ActorHost): this was ignored
            raise ValueError("--actor-arg=--ident: each Ray actor gets its own id; leave it out")
    except SystemExit:  # the actor's own parser said what is wrong
        p.error("bad --actor-arg (above)")
    except ValueError as e:
        p.error(f"bad actor option: {e}")


def actor_argv(args: argparse.Namespace, index: int) -> list[str]:
    """The ``services.actor`` options of actor ``index`` (pure)."""
    port = args.metrics_port + index if args.metrics_port else 0
    return ["--run", args.run, "--connect", ",".join(args.learner), "--slots", str(args.slots),
            "--metrics-port", str(port), "--metrics-addr", args.metrics_addr, *args.actor_arg]


def actor_memory_mb(slots: int) -> float:
    """What an actor process hosting ``slots`` tasks holds, with room: 139 MB with one task and
    227 MB with five measured (BENCHMARKS.md, "actor"), peaks ~40 MB above while envs build."""
    return 160.0 + 25.0 * slots
