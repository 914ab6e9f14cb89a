"""The one entry-point routine of every service: CLI from its config, signals, run, close.

SIGINT and SIGTERM set the service's ``stop_event``; the service finishes its loop (the learner
writes a checkpoint) and closes its bus, so the process exits cleanly.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mintrl import logs
from mintrl.config import SettingError, add_arguments, from_namespace

PARENT_ENV = "MINTRL_PARENT_PID"
"""Set by a launcher (``mintrl up``) to its pid: the service stops (SIGTERM, handled as a stop
once it runs) when that process dies, however it dies, instead of running on unsupervised."""


def _stop_with_parent() -> None:
    want = os.environ.get(PARENT_ENV, "")
    if not want.isdigit() or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != int(want):  # it died before the request was made
        os.kill(os.getpid(), signal.SIGTERM)


def service_main(role: str, config_cls: type, build: Callable[[Any], Any],
                 check: Callable[[Any], Any], argv: Sequence[str] | None = None) -> int:
    _stop_with_parent()
    # no abbreviations: options come from scripts and launchers (--learner-arg, --actor-arg),
    # where ``--see 3`` taken as ``--seed 3`` would pass the launcher's own checks
    parser = argparse.ArgumentParser(prog=f"python -m services.{role}", allow_abbrev=False,
                                     description=(config_cls.__doc__ or "").strip())
    add_arguments(parser, config_cls)
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        log = logs.setup(role)
        cfg = from_namespace(config_cls, args)
        check(cfg)  # what one field alone cannot tell (suite names, sizes, method/suite, files)
    except ValueError as e:  # a bad setting: the message and exit status 2, no traceback
        parser.error(str(e))
    try:
        svc = build(cfg)  # errors from here on are failures (exit 1, with their traceback)
    except SettingError as e:  # found while building: still a bad setting (exit 2)
        print(f"{parser.prog}: error: {e}", file=sys.stderr, flush=True)
        os._exit(2)
    except Exception:
        # what the build opened before it failed (the Zenoh session, its subscribers and
        # threads) can keep the interpreter from ever exiting (seen: the metrics port in use),
        # and a hung process is never restarted: print the failure and leave at once
        traceback.print_exc()
        sys.stderr.flush()
        os._exit(1)

    def stop(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        svc.stop_event.set()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        svc.run()
    finally:
        svc.close()
    log.info("stopped")
    return 0


def check_common(cfg: Any) -> None:
    """The checks every service's settings need before its bus opens (each ``check`` starts
    with these): the run name, and the security file read and validated."""
    from mintrl import wire
    from mintrl.security import Security

    wire.check_run(cfg.run)
    runs_dir = getattr(cfg, "runs_dir", None)  # the learner's and the evaluator's
    if runs_dir is not None:
        for d in (Path(runs_dir), Path(runs_dir) / cfg.run):
            if d.exists() and not d.is_dir():
                raise ValueError(f"runs_dir: {d} is not a directory")
    listening = hasattr(cfg, "listen")  # the learner; actors and the evaluator connect
    Security.load(cfg.security).check_endpoints(cfg.listen if listening else cfg.connect,
                                                listening=listening)


NO_SHM_POOL: tuple[tuple[str, str], ...] = (
    ("transport/shared_memory/transport_optimization/enabled", "false"),)
"""Zenoh settings of a session that never copies its own puts into a shared-memory pool.

Zenoh 1.x copies every put of 3 kB or more into a 16 MiB shared-memory pool of the sending
process when the receiver is on the same host; the pool's pages, and ~10 MB of SHM machinery,
count in the sender's resident memory (27 MB of a one-task actor's, BENCHMARKS.md). An actor's
chunks (~17 kB at 50 steps) cost nothing to send over loopback TCP instead; shared-memory
buffers *from* the learner (params) are still received as such."""


def open_client_bus(connect: Sequence[str], security: Any = None, retry_s: float = 1.0,
                    give_up_s: float = float("inf"),
                    zenoh_json5: Sequence[tuple[str, str]] = ()) -> Any:
    """A Zenoh *client* session to the learner, retried until it opens.

    Actors and the evaluator connect as clients: the learner (a peer) forwards between its
    clients, and a client reconnects by itself when the learner restarts. A client fails at once
    when nobody listens yet, so opening is retried here. ``zenoh_json5``: extra settings (e.g.
    :data:`NO_SHM_POOL`), applied after the security ones.
    """
    import logging
    import time

    from mintrl.bus import BusConfig, BusError, ZenohBus

    log = logging.getLogger("mintrl.connect")
    start = time.monotonic()
    attempt = 0
    while True:
        try:
            extra = tuple(security.zenoh_settings(listening=False) if security else ())
            return ZenohBus(BusConfig(mode="client", connect=tuple(connect),
                                      zenoh_json5=extra + tuple(zenoh_json5)))
        except BusError as e:
            if time.monotonic() - start > give_up_s:
                raise
            if attempt % 10 == 0:
                log.info("waiting for the learner at %s (%s)", ",".join(connect), e)
            attempt += 1
            time.sleep(retry_s)
