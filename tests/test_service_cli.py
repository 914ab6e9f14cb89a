"""Bad settings on a service's command line: one clear message, exit status 2, no traceback,
whether one field is wrong or a combination the service finds while building."""

import subprocess
import sys

import pytest

from tests.procs import free_port

CASES = [
    ("learner", ["--suite", "MT11"], "unknown suite 'MT11'"),
    ("learner", ["--hidden", "-5"], "hidden must be >= 1"),
    ("learner", ["--batch-per-task", "0"], "batch_per_task must be >= 1"),
    ("learner", ["--suite", "push", "--method", "mint"], "is goal-conditioned"),
    ("learner", ["--capacity", "-1"], "capacity must be >= 0"),
    ("learner", ["--reward-version", "v3"], "invalid choice: 'v3'"),
    ("actor", ["--slots", "-1"], "slots must be >= 1, got -1"),
    ("evaluator", ["--episodes", "51"], "episodes must be in [1, 50], got 51"),
    ("evaluator", ["--max-steps", "0"], "max_steps"),
    # checked before the bus opens: no connecting to a learner first (there is none here)
    ("actor", ["--ident", "bad ident!"], "invalid actor 'bad ident!'"),
    ("actor", ["--security", "/nonexistent.json5"], "nonexistent"),
    ("evaluator", ["--run", "bad/run"], "invalid run name"),
    ("learner", ["--replay-on", "gpu"], "invalid choice: 'gpu'"),
]


@pytest.mark.parametrize(("role", "args", "needle"), CASES)
def test_bad_setting_is_a_usage_error(tmp_path, role, args, needle):
    proc = subprocess.run(
        [sys.executable, "-m", f"services.{role}", "--run", "t", "--metrics-port", "0", *args,
         *(["--listen", f"tcp/127.0.0.1:{free_port()}"] if role == "learner" else [])],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert needle in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]


def test_a_failure_after_the_settings_is_not_a_usage_error(tmp_path):
    """A corrupt checkpoint is a failure, not a bad setting: exit 1 with its traceback (so
    ``mintrl up`` restarts or reports it instead of ending with "rejected its settings")."""
    ckpts = tmp_path / "t" / "checkpoints"
    ckpts.mkdir(parents=True)
    (ckpts / "ckpt-000000000001.pt").write_bytes(b"not a checkpoint")
    proc = subprocess.run(
        [sys.executable, "-m", "services.learner", "--run", "t", "--metrics-port", "0",
         "--runs-dir", str(tmp_path), "--resume", "true", "--suite", "custom", "--tasks",
         "reach-v3", "--listen", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" in proc.stderr


def test_a_failure_after_wiring_up_exits_instead_of_hanging(tmp_path):
    """The metrics port taken by another process: the learner has opened its Zenoh session and
    declared its subscribers by then. It must exit 1 with the traceback (so ``mintrl up`` and
    compose restart it), not hang on what it opened."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        proc = subprocess.run(
            [sys.executable, "-m", "services.learner", "--run", "t", "--suite", "custom",
             "--tasks", "reach-v3", "--hidden", "16", "--depth", "1", "--runs-dir", str(tmp_path),
             "--metrics-addr", "127.0.0.1", "--metrics-port", str(taken.getsockname()[1]),
             "--listen", f"tcp/127.0.0.1:{free_port()}"],
            capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" in proc.stderr and "Address already in use" in proc.stderr
