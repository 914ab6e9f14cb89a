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
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from typing import Any

# the command's options: parsed and checked there, each actor's argv, an actor's memory
from mintrl.ray_options import actor_argv, actor_memory_mb, parse  # noqa: F401

NAMESPACE = "mintrl"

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
    try:
        ray = _connect(args.address)
    except (ConnectionError, ValueError, RuntimeError) as e:  # no cluster there
        print(f"ray-actors: error: cannot join the Ray cluster at {args.address!r}: "
              f"{type(e).__name__}: {e}", file=sys.stderr, flush=True)
        return 1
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
