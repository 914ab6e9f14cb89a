"""External tools and processes of the deployment tests (Docker, Prometheus, Ray).

A missing tool skips a test on a developer's machine and fails it in CI (env ``CI=true``): CI
installs every tool in ``.ci/run``, so a tool missing there is a broken set-up, never a reason to
skip.
"""

import os
import shutil
import signal
import subprocess

import pytest

from tests.procs import ROOT, stop_process


def in_ci():
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def missing(what):
    """Skip (developer machine) or fail (CI) because ``what`` is not available."""
    if in_ci():
        pytest.fail(f"{what} is missing in CI (.ci/run installs it)")
    pytest.skip(f"{what} is not available")


def tool(name, *candidates):
    """The path of executable ``name`` (or the first of ``candidates`` that exists)."""
    for c in candidates:
        if os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    path = shutil.which(name)
    if path is None:
        missing(f"the {name!r} command")
    return path


class Proc:
    """A subprocess with its output in ``<log_dir>/<name>.log``; the interface of
    ``tests.procs.wait_for``'s ``services`` (``name``, ``alive``, ``tail``)."""

    def __init__(self, name, argv, log_dir, cwd=ROOT, env=None, new_session=False):
        self.name, self.log = name, log_dir / f"{name}.log"
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen([str(a) for a in argv], stdout=out,
                                         stderr=subprocess.STDOUT, cwd=cwd, env=env,
                                         start_new_session=new_session)
        self.pid = self.proc.pid

    def alive(self):
        return self.proc.poll() is None

    def text(self):
        return self.log.read_text(errors="replace")

    def tail(self, n=30):
        return "\n".join(self.text().splitlines()[-n:])

    def stop(self, sig=signal.SIGTERM, timeout=90):
        """Signal the process, wait, kill it if it does not end; returns its exit code."""
        return stop_process(self.proc, sig, timeout)
