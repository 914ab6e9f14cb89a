"""Crashes: kill -9 of the learner (also in the middle of a checkpoint write) and the evaluator."""

import json
import signal
import subprocess
import sys
import time

import pytest

from mintrl import checkpoint
from tests.procs import ROOT, Service, by_task, free_port, metrics, total, wait_for

pytestmark = pytest.mark.slow

WRITER = """
import sys, numpy as np
from mintrl import checkpoint
d = sys.argv[1]
checkpoint.save(d, 1, {"x": np.ones(10)})
print("first", flush=True)
checkpoint.save(d, 2, {"x": np.ones(400_000_000 // 8)})  # ~400 MB: killed while writing
"""


def test_kill_during_checkpoint_write_never_tears(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], cwd=ROOT,
                            stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"first"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(tmp_path.glob(".ckpt-*.tmp")):
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    assert list(tmp_path.glob(".ckpt-*.tmp")), "the kill did not land mid-write"
    assert checkpoint.latest(tmp_path).name == "ckpt-000000000001.pt"
    assert checkpoint.load(checkpoint.latest(tmp_path), restore_rng=False)["x"].shape == (10,)
    assert checkpoint.clean_temporaries(tmp_path) == 1


def test_learner_and_evaluator_killed_and_resumed(tmp_path):
    run, port, lport = "crash", free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    args = ["--run", run, "--suite", "custom", "--tasks", "reach-v3,push-v3", "--listen",
            endpoint, "--metrics-port", lport, "--runs-dir", tmp_path, "--hidden", 32,
            "--depth", 1, "--batch-per-task", 16, "--warmup-steps", 100,
            "--checkpoint-minutes", 0.05, "--param-period", 5, "--resume", "true"]
    learner = Service("learner", args, tmp_path).start()
    actor = Service("actor", ["--run", run, "--connect", endpoint, "--slots", 2], tmp_path).start()
    ev_args = ["--run", run, "--connect", endpoint, "--runs-dir", tmp_path, "--eval-period", 40,
               "--episodes", 1, "--max-steps", 10]
    evaluator = Service("evaluator", ev_args, tmp_path).start()
    ckpts = tmp_path / run / "checkpoints"
    recoveries = []
    try:
        for round_ in range(3):
            wait_for(lambda r=round_: len(checkpoint.list_checkpoints(ckpts)) >= 1 and
                     total(metrics(lport), "mintrl_learner_run_updates") > 30 * (r + 1),
                     120, "updates and a checkpoint", [learner, actor])
            time.sleep(0.7 * round_)  # kill at different points of the checkpoint cycle
            learner.kill9()
            ckpt = checkpoint.load(checkpoint.latest(ckpts), restore_rng=False)
            received = ckpt["ingest"]["received"]
            assert (ckpt["replay"]["inserted"] == received).all()  # replay holds all it got
            t0 = time.monotonic()
            learner = Service("learner", args, tmp_path, f"learner{round_ + 1}").start()
            m = wait_for(lambda: metrics(lport), 60, "restarted learner", [learner])
            # the run's totals go on from the checkpoint (gauges); counters start at 0 in each
            # process, as Prometheus expects (a restored total below the last scrape read as
            # a reset, and its whole history as new in one window)
            assert total(m, "mintrl_learner_run_updates") >= ckpt["sac"]["updates"]
            steps = int(received.sum())
            wait_for(lambda got=steps: len([v for v in by_task(
                         metrics(lport), "mintrl_transitions_received_total").values() if v > 0])
                     == 2 and total(metrics(lport), "mintrl_learner_env_steps") > got,
                     60, "transitions of both tasks again", [learner, actor])
            recoveries.append(time.monotonic() - t0)
        evaluator.kill9()
        evaluator = Service("evaluator", ev_args, tmp_path, "evaluator2").start()
        lines = (tmp_path / run / "eval.jsonl").read_text().splitlines()
        wait_for(lambda: len((tmp_path / run / "eval.jsonl").read_text().splitlines())
                 > len(lines), 120, "an evaluation after the evaluator restart",
                 [learner, actor, evaluator])
        for line in (tmp_path / run / "eval.jsonl").read_text().splitlines():
            json.loads(line)
        print("learner recovery seconds:", [round(r, 1) for r in recoveries])
    finally:
        for s in (learner, actor, evaluator):
            s.stop(30)
