"""Bad settings on a service's command line: one clear message, exit status 2, no traceback,
whether one field is wrong or a combination the service finds while building."""

import subprocess
import sys

import pytest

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
]


@pytest.mark.parametrize(("role", "args", "needle"), CASES)
def test_bad_setting_is_a_usage_error(tmp_path, role, args, needle):
    proc = subprocess.run(
        [sys.executable, "-m", f"services.{role}", "--run", "t", "--metrics-port", "0", *args],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert needle in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
