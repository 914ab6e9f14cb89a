"""``mintrl ray-actors``: place mintrl actor processes on a Ray cluster.

Ray only places and restarts the actors: each Ray actor (one CPU by default, ``max_restarts=-1``)
runs one ordinary actor service (``services.actor``), which connects to the learner over Zenoh
(``--learner tcp/HOST:7447``), asks it for tasks and streams transitions to it, exactly like an
actor started by hand or by ``docker compose``. When an actor process dies, Ray starts a new one
and it rejoins by itself (the learner hands its tasks out again).

    mintrl ray-actors --address HEAD:6379 --num-actors 10 --slots 7 --learner tcp/LEARNER:7447

The command stays in the foreground and prints a line whenever an actor changes (started, pid,
node, tasks, restarting); Ctrl-C stops the actors. ``--detach`` leaves them running as detached
named actors instead, and ``--stop`` removes them later. Imports no torch.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from typing import Any

NAMESPACE = "mintrl"


def parse(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="mintrl ray-actors", description=__doc__.split("\n\n")[0])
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
    try:
        args.resources = json.loads(args.resources)
    except json.JSONDecodeError as e:
        p.error(f"--resources is not JSON: {e}")
    if not args.stop:
        _check_actor_options(p, args)
    return args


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
        if cfg.ident:
            wire.check_ident(cfg.ident, "actor")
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


FAIL_FAST_S = 60.0  # an actor process failing this soon after its start ...
FAIL_FAST_WAIT_S = 10.0  # ... waits this long before it exits for Ray to restart it


def actor_name(run: str, index: int) -> str:
    return f"mintrl-{run}-actor{index}"


class ActorHost:
    """One actor service inside a Ray actor process; Ray restarts the process when it dies.

    The service runs on a thread started here, so a restarted process (Ray runs ``__init__``
    again) is back at work without the driver doing anything. A service that fails ends the
    process, so that Ray restarts it; one that finishes (the learner said stop) stays finished.
    """

    def __init__(self, index: int, argv: list[str], log_level: str = "INFO") -> None:
        # a fresh id per process: a restarted actor is a new actor to the learner
        self.index, self.argv = index, [*argv, "--ident", f"ray{index}-{uuid.uuid4().hex[:8]}"]
        self.log_level = log_level  # the driver's MINTRL_LOG: its environment stays there
        self.svc: Any = None
        self.state = "connecting"
        self.started = time.time()
        _log_to_stderr(self.log_level)
        failed: BaseException | None = None
        try:
            cfg = self._settings()  # before anything starts: the first status call tells
        except Exception as e:  # noqa: BLE001 - not a setting (an import failing on this node)
            cfg, failed = None, e  # the thread ends the process for Ray to restart it
        self.thread = threading.Thread(target=self._main, args=(cfg, failed),
                                       name="mintrl-actor", daemon=True)
        if cfg is not None or failed is not None:
            self.thread.start()

    def _settings(self) -> Any:
        """The actor's settings, checked as ``python -m services.actor`` checks them (its
        ``check``: the security file and its endpoints too, on this node); None, with the
        state saying why, for a bad setting, which would fail again on every restart."""
        from mintrl.config import add_arguments, from_namespace
        from services.actor.config import ActorConfig
        from services.actor.service import check

        parser = argparse.ArgumentParser(prog=f"mintrl actor {self.index}", allow_abbrev=False)
        add_arguments(parser, ActorConfig)
        try:
            cfg = from_namespace(ActorConfig, parser.parse_args(self.argv))
            check(cfg)
            return cfg
        except (ValueError, SystemExit) as e:  # a bad setting (exit 2 for a service)
            self._reject("a bad option (its log says which)" if isinstance(e, SystemExit) else e)
            return None

    def _reject(self, why: object) -> None:
        self.state = f"rejected: {why}"  # stays: the driver's status says so
        print(f"mintrl actor {self.index}: {self.state}", file=sys.stderr, flush=True)

    def _main(self, cfg: Any, failed: BaseException | None) -> None:
        if failed is not None:  # a constructor that raised would not be restarted by Ray
            self._exit_for_restart(failed)
            return
        from services.actor.service import build

        try:
            self.svc = build(cfg)
        except ValueError as e:  # a bad setting found while building (a metrics port in use)
            self._reject(e)
            return
        except BaseException as e:  # noqa: BLE001 - any failure: let Ray restart the process
            self._exit_for_restart(e)
        try:
            self.state = "running"
            self.svc.run()
            self.state = "finished" if self._finished() else "stopped"
        except BaseException as e:  # noqa: BLE001 - any failure: let Ray restart the process
            self._exit_for_restart(e)
        finally:
            self.svc.close()

    def _exit_for_restart(self, e: BaseException) -> None:
        """End the process for Ray to restart it; one that failed soon after it started waits
        :data:`FAIL_FAST_WAIT_S` first (Ray restarts at once: a failure that repeats would
        reload the simulator in a loop on its CPU)."""
        wait = FAIL_FAST_WAIT_S if time.time() - self.started < FAIL_FAST_S else 0.0
        print(f"mintrl actor {self.index} failed: {e!r}; exiting in {wait:.0f} s for Ray to "
              "restart it", file=sys.stderr, flush=True)
        time.sleep(wait)
        os._exit(1)

    def _finished(self) -> bool:
        control = self.svc.control() if self.svc is not None else None
        return control is not None and control.state == "stop"

    def status(self) -> dict[str, Any]:
        import ray

        hosted = [h.name for h in self.svc.loop.hosted] if self.svc is not None else []
        return {"index": self.index, "pid": os.getpid(), "host": socket.gethostname(),
                "node_ip": ray.util.get_node_ip_address(),
                "node_id": ray.get_runtime_context().get_node_id(),
                "ident": self.svc.ident if self.svc is not None else "", "state": self.state,
                "tasks": hosted, "started": self.started, "argv": self.argv[:-2]}

    def stop(self, timeout: float = 20.0) -> str:
        if self.svc is not None:
            self.svc.stop_event.set()
        if self.thread.is_alive():
            self.thread.join(timeout)
        if self.state == "running":
            self.state = "stopped"
        return self.state


def _log_to_stderr(level: str) -> None:
    """The service's log lines on stderr (Ray forwards them to the driver), once each."""
    import logging

    log = logging.getLogger("mintrl")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s actor %(levelname)s %(name)s: %(message)s"))
    log.addHandler(handler)
    try:
        log.setLevel(level.upper())
    except ValueError:  # not a level name: the default, said once
        log.setLevel("INFO")
        log.warning("MINTRL_LOG=%r is not a log level; logging at INFO", level)
    log.propagate = False


def describe(st: dict[str, Any]) -> str:
    tasks = ",".join(st["tasks"]) or "-"
    return (f"actor {st['index']}: {st['state']}, pid {st['pid']} on {st['node_ip']} "
            f"(node {st['node_id'][:12]}), ident {st['ident'] or '-'}, tasks {tasks}")


class Placement:
    """The driver's view of the placed actors: who answers, what changed, who is finished."""

    def __init__(self, handles: list[Any], expected: list[list[str]] | None = None) -> None:
        self.handles = handles
        self.expected = expected  # each actor's argv as this call would place it
        self.foreign: set[int] = set()  # found running with other settings
        self.pending: dict[int, Any] = {}
        self.last: dict[int, str] = {}
        self.states: dict[int, str] = {}

    def poll(self, timeout: float) -> list[str]:
        """Ask every actor for its status (one call in flight per actor); return changes."""
        import ray

        for i, h in enumerate(self.handles):
            if i not in self.pending:
                self.pending[i] = h.status.remote()
        refs = list(self.pending.values())
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=timeout)
        changes = []
        for i, ref in list(self.pending.items()):
            if ref not in ready:
                line = f"actor {i}: not answering (starting or restarting)"
            else:
                del self.pending[i]
                try:
                    st = ray.get(ref)
                    self.states[i], line = st["state"], describe(st)
                    if self.expected is not None and st.get("argv") != self.expected[i]:
                        self.foreign.add(i)
                        line = (f"actor {i}: already placed by an earlier ray-actors with other "
                                f"settings ({' '.join(st.get('argv') or [])})")
                except ray.exceptions.ActorDiedError:  # killed for good (--stop elsewhere)
                    self.states[i], line = "gone", f"actor {i}: gone for good (stopped elsewhere)"
                except ray.exceptions.RayError as e:
                    line = f"actor {i}: unavailable ({type(e).__name__}), Ray restarts it"
            if self.last.get(i) != line:
                self.last[i] = line
                changes.append(line)
        return changes

    def all_done(self) -> bool:
        """Every actor finished, stopped, gone for good or rejected its settings (it stays so)."""
        return len(self.states) == len(self.handles) and all(
            s in ("finished", "stopped", "gone") or s.startswith("rejected")
            for s in self.states.values())

    def rejected(self) -> list[int]:
        return [i for i, s in self.states.items() if s.startswith("rejected")]


def _connect(address: str) -> Any:
    import ray

    ray.init(address=address, namespace=NAMESPACE, log_to_driver=True,
             logging_level="WARNING")
    return ray


def place(args: argparse.Namespace, argvs: list[list[str]]) -> list[Any]:
    """Create (or find, when already running) the named Ray actors."""
    import ray

    remote = ray.remote(ActorHost)
    return [remote.options(name=actor_name(args.run, i), get_if_exists=True,
                           num_cpus=args.num_cpus, resources=args.resources or None,
                           memory=int(args.memory_mb * 2**20) or None,
                           max_restarts=-1, max_task_retries=-1,
                           lifetime="detached" if args.detach else None).remote(
        i, argv, os.environ.get("MINTRL_LOG", "INFO")) for i, argv in enumerate(argvs)]


def stop_actors(handles: list[Any]) -> None:
    import ray

    refs = [h.stop.remote() for h in handles]
    ray.wait(refs, num_returns=len(refs), timeout=30)
    for h in handles:
        ray.kill(h, no_restart=True)


def _stop_detached(args: argparse.Namespace) -> int:
    """Stop every actor of ``--run`` that this command placed (detached or not)."""
    import ray

    prefix = actor_name(args.run, 0)[:-1]
    handles = []
    for name in ray.util.list_named_actors():
        if name.startswith(prefix) and name[len(prefix):].isdigit():
            try:
                handles.append(ray.get_actor(name, namespace=NAMESPACE))
            except ValueError:  # gone meanwhile
                continue
    stop_actors(handles)
    print(f"ray-actors: stopped {len(handles)} actors of run {args.run}", flush=True)
    return 0


def supervise(placement: Placement, interval: float) -> str:
    """Print changes every ``interval`` seconds until every actor is finished, some actor was
    found placed with other settings, or a signal arrives (SIGHUP too: the driver runs in a
    terminal that may close); returns why it ended."""
    interrupted: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda s, _f: interrupted.append(s))
    while not interrupted:
        t0 = time.monotonic()
        for line in placement.poll(timeout=interval):
            print(f"ray-actors: {line}", flush=True)
        if placement.foreign:
            return "other settings"
        if placement.all_done():
            return "finished"
        while not interrupted and time.monotonic() - t0 < interval:
            time.sleep(0.2)
    return "interrupted"


def _refuse_foreign(args: argparse.Namespace, created: list[Any]) -> int:
    """Refuse (exit 2): stop the actors this call created, leave those it found running."""
    stop_actors(created)
    print(f"ray-actors: error: actors of run {args.run} run already with other settings; stop "
          f"them first (mintrl ray-actors --address {args.address} --run {args.run} --stop)",
          file=sys.stderr, flush=True)
    return 2


def main(argv: Sequence[str]) -> int:
    args = parse(argv)
    ray = _connect(args.address)
    try:
        if args.stop:
            return _stop_detached(args)
        found = set(ray.util.list_named_actors())  # running already: not this call's to stop
        argvs = [actor_argv(args, i) for i in range(args.num_actors)]
        handles = place(args, argvs)
        created = [h for i, h in enumerate(handles) if actor_name(args.run, i) not in found]
        print(f"ray-actors: {len(handles)} actors of run {args.run} ({args.slots} slots, "
              f"{args.num_cpus:g} CPU, {args.memory_mb:g} MB each) connecting to "
              f"{','.join(args.learner)}", flush=True)
        placement = Placement(handles, argvs)
        if args.detach:
            for line in placement.poll(timeout=30):
                print(f"ray-actors: {line}", flush=True)
            if placement.foreign:
                return _refuse_foreign(args, created)
            if rejected := placement.rejected():  # settings are checked as an actor starts
                stop_actors(created)
                print(f"ray-actors: error: actors {rejected} rejected their settings (their "
                      "status lines above say why); stopped the actors this call placed",
                      file=sys.stderr, flush=True)
                return 2
            print(f"ray-actors: detached; stop them with: mintrl ray-actors --address "
                  f"{args.address} --run {args.run} --stop")
            return 0
        why = supervise(placement, args.status_seconds)
        if why == "other settings":  # those found running: left as they are
            return _refuse_foreign(args, created)
        stop_actors(handles)
        print(f"ray-actors: {why}; actors stopped", flush=True)
        if rejected := placement.rejected():
            print(f"ray-actors: error: actors {rejected} rejected their settings (their status "
                  "lines above say why)", file=sys.stderr, flush=True)
            return 2
        return 0
    finally:
        ray.shutdown()
