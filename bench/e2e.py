"""End-to-end benchmark: a ``mintrl up`` run of fixed length, measured in steady state.

Starts ``mintrl up`` (learner, actors, evaluator as processes on loopback), waits until the
learner has done ``--warmup-updates`` updates (replay warm-up over, first updates and any
compilation behind it), then measures over ``--seconds`` from the services' own metrics:

- ``busy_fraction``: the share of the learner's wall time spent inside SAC updates
  (``mintrl_update_seconds_sum`` delta / wall time);
- ``updates_per_s``, ``env_steps_per_s`` (transitions accepted into replay);
- ``update_to_data_ratio`` measured by the learner (its gauge: cumulative since the replay's
  warm-up) and its target; ``update_to_data_ratio_window``: the same over the measured window
  only (updates over env steps per task; task-indexed suites), ``lost``, ``rejected``.

    mintrl bench e2e --suite MT10 --method mint --seconds 300 --json
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

from bench.common import at_least, port
from mintrl.monitor import Samples, scrape


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", default="MT10")
    p.add_argument("--method", default="mint")
    p.add_argument("--seconds", type=at_least(float, 0, above=True), default=300.0,
                   help="measuring time after warm-up")
    p.add_argument("--actors", type=at_least(int, 1), default=2)
    p.add_argument("--warmup-updates", type=at_least(int, 0), default=20)
    p.add_argument("--start-timeout", type=at_least(float, 0, above=True), default=900.0)
    p.add_argument("--port", type=port, default=7747)
    p.add_argument("--metrics-port", type=port, default=9750)
    p.add_argument("--up-arg", action="append", default=[], help="extra mintrl up option")


def _total(samples: Samples, name: str) -> float:
    return sum(samples.get(name, {}).values())


def _wait(port: int, pred: Callable[[Samples], bool], timeout: float,
          proc: subprocess.Popen) -> Samples:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError("mintrl up exited early")
        s = scrape(port)
        if s and pred(s):
            return s
        time.sleep(0.5)
    raise TimeoutError("the learner did not reach its warm-up updates in time")


def run(args: argparse.Namespace) -> dict[str, Any]:
    runs = tempfile.mkdtemp(prefix="mintrl-bench-")
    cmd = [sys.executable, "-m", "mintrl.cli", "up", "--suite", args.suite, "--method",
           args.method, "--actors", str(args.actors), "--port", str(args.port),
           "--metrics-port", str(args.metrics_port), "--runs-dir", runs, "--run", "bench",
           "--no-ui", *args.up_arg]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lp = args.metrics_port
    warm = args.warmup_updates
    try:
        s0 = _wait(lp, lambda s: _total(s, "mintrl_learner_updates_total") >= warm,
                   args.start_timeout, proc)
        t0 = time.monotonic()
        time.sleep(args.seconds)
        s1 = scrape(lp)
        t1 = time.monotonic()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(180)
        except subprocess.TimeoutExpired:
            proc.kill()
    dt = t1 - t0

    def delta(name: str) -> float:
        return _total(s1, name) - _total(s0, name)

    updates = delta("mintrl_learner_updates_total")
    tasks = len(s1.get("mintrl_transitions_received_total", {})) or 1  # one series per task
    per_task = delta("mintrl_transitions_received_total") / tasks
    return {
        "suite": args.suite, "method": args.method, "actors": args.actors,
        "seconds": round(dt, 1), "busy_fraction": delta("mintrl_update_seconds_sum") / dt,
        "updates_per_s": updates / dt,
        "update_ms": 1e3 * delta("mintrl_update_seconds_sum") / updates if updates else None,
        "env_steps_per_s": delta("mintrl_transitions_received_total") / dt,
        "update_to_data_ratio": _total(s1, "mintrl_update_to_data_ratio"),
        "update_to_data_ratio_window": updates / per_task if per_task else None,
        "update_to_data_target": _total(s1, "mintrl_update_to_data_target"),
        "waiting_fraction": delta("mintrl_learner_wait_seconds_total") / dt,
        "rejected": _total(s1, "mintrl_messages_rejected_total"),
        "lost": _total(s1, "mintrl_transitions_lost_total"),
        "learner_threads": _total(s1, "mintrl_learner_threads"),  # ThreadTuner's choice at the end
        "learner_compiled": bool(_total(s1, "mintrl_learner_update_compiled")),
        "compile_seconds": _total(s1, "mintrl_learner_compile_seconds"),
    }


if __name__ == "__main__":
    from bench.cli import main

    sys.exit(main(["e2e", *sys.argv[1:]]))
