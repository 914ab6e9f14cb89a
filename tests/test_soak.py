"""Soak: a run with memory, file descriptors and threads sampled; nothing may grow or be lost.

``test_soak_short`` (2 minutes) runs in CI; ``test_soak_long`` (20 minutes) is marked ``soak``:
``pytest -m soak tests/test_soak.py``.
"""

import os
import time
from pathlib import Path

import pytest

from tests.procs import Service, free_port, metrics, total, wait_for


def _sample(pid):
    text = Path(f"/proc/{pid}/status").read_text()
    status = dict(line.split(":", 1) for line in text.splitlines())
    return {"rss_mb": int(status["VmRSS"].split()[0]) / 1024, "threads": int(status["Threads"]),
            "fds": len(os.listdir(f"/proc/{pid}/fd"))}


def _soak(tmp_path, seconds, settle=60):
    run, port, lport = "soak", free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    learner = Service("learner", [
        "--run", run, "--suite", "MT10", "--listen", endpoint, "--metrics-port", lport,
        "--runs-dir", tmp_path, "--hidden", 32, "--depth", 1, "--batch-per-task", 16,
        "--warmup-steps", 50, "--capacity", 500, "--checkpoint-minutes", 0.5,
        "--param-period", 5], tmp_path).start()
    actors = [Service("actor", ["--run", run, "--connect", endpoint, "--slots", 5], tmp_path,
                      f"actor{i}").start() for i in range(2)]
    evaluator = Service("evaluator", ["--run", run, "--connect", endpoint, "--runs-dir", tmp_path,
                                      "--eval-period", 200, "--episodes", 1, "--max-steps", 20],
                        tmp_path).start()
    everyone = [learner, *actors, evaluator]
    try:
        # the replay (500 per task) is full after warm-up: memory must be flat from here on
        wait_for(lambda: total(metrics(lport), "mintrl_replay_size") >= 5000, 180,
                 "a full replay", everyone)
        evals = tmp_path / run / "eval.jsonl"  # the evaluator builds its envs on its first eval
        wait_for(lambda: evals.exists() and evals.read_text().count("\n") >= 1, 180,
                 "a first evaluation", everyone)
        time.sleep(settle)
        first = {s.name: _sample(s.proc.pid) for s in everyone}
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for s in everyone:
                assert s.alive(), f"{s.name} died:\n{s.tail()}"
            time.sleep(5)
        last = {s.name: _sample(s.proc.pid) for s in everyone}
        m = metrics(lport)
        print({n: (first[n], last[n]) for n in first})
        for name in first:
            assert last[name]["rss_mb"] - first[name]["rss_mb"] < 25, (name, first, last)
            assert last[name]["fds"] <= first[name]["fds"] + 2, (name, first, last)
            assert last[name]["threads"] <= first[name]["threads"] + 2, (name, first, last)
        assert total(m, "mintrl_transitions_lost_total") == 0
        assert total(m, "mintrl_messages_rejected_total") == 0
        assert total(m, "mintrl_learner_updates_total") > 0
    finally:
        for s in everyone:
            s.stop(60)


@pytest.mark.slow
def test_soak_short(tmp_path):
    _soak(tmp_path, seconds=120, settle=30)


@pytest.mark.soak
@pytest.mark.slow
@pytest.mark.timeout(20 * 60 + 600)  # the 20 minutes, plus warm-up and settling (the default: 900 s)
def test_soak_long(tmp_path):
    _soak(tmp_path, seconds=20 * 60)
