"""End-to-end benchmark: a ``mintrl up`` run of fixed length, measured in steady state.

Starts ``mintrl up`` (learner, actors, evaluator on loopback), waits until updates begin (warm-up
done), then measures over ``--seconds``: env steps/s, updates/s, the fraction of the learner's wall
time spent inside SAC updates, and the learner's measured update-to-data ratio. Prints JSON.

    python -m bench.e2e --suite MT10 --method mint --seconds 600
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time

from mintrl.monitor import scrape


def _total(samples: dict, name: str) -> float:
    return sum(samples.get(name, {}).values())


def _wait(port: int, pred, timeout: float, proc: subprocess.Popen) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError("mintrl up exited early")
        s = scrape(port)
        if s and pred(s):
            return s
        time.sleep(1.0)
    raise TimeoutError("learner did not start updating")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="MT10")
    p.add_argument("--method", default="mint")
    p.add_argument("--seconds", type=float, default=600)
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--port", type=int, default=7747)
    p.add_argument("--metrics-port", type=int, default=9750)
    p.add_argument("--up-arg", action="append", default=[], help="extra mintrl up option")
    args = p.parse_args(argv)
    runs = tempfile.mkdtemp(prefix="mintrl-bench-")
    cmd = [sys.executable, "-m", "mintrl.cli", "up", "--suite", args.suite, "--method", args.method,
           "--actors", str(args.actors), "--port", str(args.port), "--metrics-port",
           str(args.metrics_port), "--runs-dir", runs, "--run", "bench", "--no-ui", *args.up_arg]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lp = args.metrics_port
    try:
        s0 = _wait(lp, lambda s: _total(s, "mintrl_learner_updates_total") > 0, 600, proc)
        t0 = time.monotonic()
        time.sleep(args.seconds)
        s1 = scrape(lp)
        t1 = time.monotonic()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(180)
    dt = t1 - t0

    def delta(name: str) -> float:
        return _total(s1, name) - _total(s0, name)

    print(json.dumps({
        "bench": "e2e", "suite": args.suite, "method": args.method, "actors": args.actors,
        "seconds": round(dt, 1),
        "env_steps_per_s": delta("mintrl_transitions_received_total") / dt,
        "updates_per_s": delta("mintrl_learner_updates_total") / dt,
        "update_time_fraction": delta("mintrl_update_seconds_sum") / dt,
        "update_to_data_ratio": _total(s1, "mintrl_update_to_data_ratio"),
        "update_to_data_target": _total(s1, "mintrl_update_to_data_target"),
        "rejected": _total(s1, "mintrl_messages_rejected_total"),
        "lost": _total(s1, "mintrl_transitions_lost_total"),
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
