"""Helpers for multi-process tests: free ports, service subprocesses, metric polling."""

import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from mintrl.monitor import scrape

ROOT = Path(__file__).resolve().parents[1]


def _ephemeral_low():
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


# Test servers listen on ports the kernel never hands out by itself: above Ray's worker ports
# (10002-19999) and below the kernel's ephemeral range. A port found by binding to 0 comes from
# that range, so any outgoing connection (a Zenoh client, a scrape, Ray) could take it between the
# pick and the service's own bind: a rare `Address already in use` in CI. One cursor per process,
# starting at a pid-seeded offset, so ports are not reused within a run and two runs rarely meet.
_PORTS_LOW = 20000
_PORTS_SPAN = _ephemeral_low() - _PORTS_LOW
_cursor = random.Random(os.getpid()).randrange(max(_PORTS_SPAN, 1))  # the next port's offset


def _bindable(port):
    with contextlib.closing(socket.socket()) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_ports(n):
    """The first of ``n`` consecutive ports on 127.0.0.1 that are free now and that no outgoing
    connection can take before a server binds them (see above)."""
    global _cursor
    if _PORTS_SPAN < 1000:  # an unusual ip_local_port_range: fall back to the kernel's pick
        for _ in range(100):
            with contextlib.closing(socket.socket()) as s:
                s.bind(("127.0.0.1", 0))
                base = s.getsockname()[1]
            if base + n <= 65536 and all(_bindable(p) for p in range(base, base + n)):
                return base
        raise RuntimeError(f"no {n} consecutive free ports")
    for _ in range(_PORTS_SPAN):
        if _cursor + n > _PORTS_SPAN:  # a run never wraps: go on from the start of the range
            _cursor = 0
        base, _cursor = _PORTS_LOW + _cursor, _cursor + n  # past every port of the run
        if all(_bindable(p) for p in range(base, base + n)):
            return base
    raise RuntimeError(f"no {n} consecutive free ports in {_PORTS_LOW}-{_PORTS_LOW + _PORTS_SPAN}")


def free_port():
    return free_ports(1)


def stop_process(proc, sig, timeout):
    """Signal ``proc`` if it still runs, wait, kill it if it does not end; its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class Service:
    def __init__(self, role, args, log_dir, name=None, prefix=()):
        self.role, self.args, self.prefix = role, [str(a) for a in args], list(prefix)
        self.name = name or role
        self.log = Path(log_dir) / f"{self.name}.log"
        self.proc = None

    def start(self):
        self.log.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen([*self.prefix, sys.executable, "-m", f"services.{self.role}",
                                          *self.args],
                                         stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        return self

    def alive(self):
        return self.proc is not None and self.proc.poll() is None

    def kill9(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, timeout=60):
        return stop_process(self.proc, signal.SIGINT, timeout)

    def tail(self, n=40):
        try:
            return "\n".join(self.log.read_text().splitlines()[-n:])
        except OSError:
            return "(no log)"


def by_task(samples, name):
    return {dict(k).get("task"): v for k, v in samples.get(name, {}).items()}


def total(samples, name):
    return sum(samples.get(name, {}).values())


def wait_for(predicate, timeout, what, services=(), interval=0.5):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        for s in services:
            assert s.alive(), f"{s.name} died:\n{s.tail()}"
        time.sleep(interval)
    logs = "\n\n".join(f"--- {s.name}\n{s.tail()}" for s in services)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}; last={last!r}\n{logs}")


def metrics(port):
    return scrape(port, timeout=2.0)


def sd_actors(port):
    """The learner's ``/sd/actors`` on its metrics port: {actor id: HOST:PORT} (None: no answer)."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/sd/actors", timeout=2.0) as r:
            groups = json.loads(r.read())
    except OSError:
        return None
    return {g["labels"]["actor"]: t for g in groups for t in g["targets"]}


def received_by_task(port, services=(), timeout=30):
    """Transitions received per task, from a scrape that answered (one may time out under load:
    an empty answer is retried, never taken for zero)."""
    return wait_for(lambda: by_task(metrics(port), "mintrl_transitions_received_total"), timeout,
                    "a scrape of the learner's counts", services)
