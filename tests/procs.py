"""Helpers for multi-process tests: free ports, service subprocesses, metric polling."""

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from mintrl.monitor import scrape

ROOT = Path(__file__).resolve().parents[1]


def free_port():
    with contextlib.closing(socket.socket()) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def received_by_task(port, services=(), timeout=30):
    """Transitions received per task, from a scrape that answered (one may time out under load:
    an empty answer is retried, never taken for zero)."""
    return wait_for(lambda: by_task(metrics(port), "mintrl_transitions_received_total"), timeout,
                    "a scrape of the learner's counts", services)
