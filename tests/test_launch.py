"""``mintrl up``'s child environments (shared/mintrl/launch.py)."""

import os

import pytest

from mintrl import launch
from mintrl.launch import _learner_env


def test_learner_env_sets_a_short_openmp_spin_unless_the_user_set_one():
    env = _learner_env({"OMP_NUM_THREADS": "1", "PATH": "/bin"})
    assert env["GOMP_SPINCOUNT"] == "30000"
    assert env["OMP_NUM_THREADS"] == str(os.cpu_count() or 1)
    assert env["PATH"] == "/bin"
    assert _learner_env({"GOMP_SPINCOUNT": "1000"})["GOMP_SPINCOUNT"] == "1000"


def _supervise_a_learner_that_exits_0(tmp_path, state):
    """``supervise`` with a learner (and evaluator) process that exits 0 at once."""
    import signal

    from mintrl import rundir
    from mintrl.launch import Child, supervise
    from mintrl.monitor import Monitor

    run_dir = tmp_path / "run"
    if state is not None:
        rundir.write_learner_status(run_dir, state, updates=5, env_steps=100)
    children = [Child(role, ["this"], tmp_path / f"{role}.log", 0) for role in ("learner", "evaluator")]
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return supervise(children, Monitor("run", {}, run_dir / rundir.EVAL_LOG), True, run_dir)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)


def test_launcher_tells_a_finished_learner_from_one_a_signal_stopped(tmp_path):
    """A learner exits 0 both when its budget is reached and when SIGINT/SIGTERM from elsewhere
    stops it; ``mintrl up`` reads its ``learner.json`` to report which (and does not restart it)."""
    assert _supervise_a_learner_that_exits_0(tmp_path / "a", "finished") == "finished"
    assert _supervise_a_learner_that_exits_0(tmp_path / "b", "stopped") == "learner stopped"
    assert _supervise_a_learner_that_exits_0(tmp_path / "c", None) == "learner stopped"


def test_a_failing_live_view_does_not_end_the_run(tmp_path, monkeypatch, capsys):
    """The view is only a display: an error in it (once a scrape cut short) is said once and
    the run goes on until its learner ends."""
    import signal

    from mintrl import launch, rundir
    from mintrl.monitor import Monitor

    class Broken:
        updates = 0

        def update(self):
            Broken.updates += 1
            raise ValueError("the view broke")

        def close(self):
            pass

    monkeypatch.setattr(launch, "render", lambda monitor, no_ui: Broken())
    run_dir = tmp_path / "run"
    rundir.write_learner_status(run_dir, "finished", updates=5, env_steps=100)
    # a learner that lives ~2.5 s, then exits 0
    children = [launch.Child("learner", ["timeit", "-n", "1", "-r", "1", "import time; time.sleep(2.5)"],
                             tmp_path / "l.log", 0),
                launch.Child("evaluator", ["this"], tmp_path / "e.log", 0)]
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        why = launch.supervise(children, Monitor("r", {}, run_dir / rundir.EVAL_LOG), True, run_dir)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    assert why == "finished" and Broken.updates >= 2
    assert capsys.readouterr().err.count("the live view failed (ValueError: the view broke)") == 1


def test_learner_status_file(tmp_path):
    import pytest

    from mintrl import rundir

    assert rundir.learner_state(tmp_path) is None
    rundir.write_learner_status(tmp_path, "running", 0, 0)
    assert rundir.learner_state(tmp_path) == "running"
    (tmp_path / rundir.LEARNER_STATUS).write_text("{not json")
    assert rundir.learner_state(tmp_path) is None
    (tmp_path / rundir.LEARNER_STATUS).write_text('{"state": "exploded"}')
    assert rundir.learner_state(tmp_path) is None
    with pytest.raises(ValueError, match="learner state"):
        rundir.write_learner_status(tmp_path, "done", 0, 0)


def test_launcher_ends_the_run_when_a_child_rejects_its_settings(tmp_path, capsys):
    """A service exits 2 for a bad setting; restarting it would fail the same way forever, so
    ``mintrl up`` ends the run and says which one (an unknown suite fails before any start)."""
    import signal

    from mintrl import launch
    from mintrl.monitor import Monitor

    children = [launch.Child("learner", ["json.tool", "--no-such-option"], tmp_path / "l.log", 0),
                launch.Child("evaluator", ["this"], tmp_path / "e.log", 0)]
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        why = launch.supervise(children, Monitor("r", {}, tmp_path / "eval.jsonl"), True, tmp_path)
        assert launch.main(["--suite", "MT11", "--runs-dir", str(tmp_path)]) == 2
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    assert why.startswith("learner rejected its settings (exit 2") and children[0].restarts == 0
    assert "unknown suite 'MT11'" in capsys.readouterr().err


def test_a_child_that_keeps_crashing_is_restarted_less_and_less_often():
    """At once after its first crash (or after one that followed a stable run), then after 1,
    3, 7, 15, 30, 30 s while it keeps crashing soon after each start."""
    from mintrl.launch import STABLE_S, Child

    c = Child("actor0", ["this"], None, 0)  # type: ignore[arg-type]
    waits, now = [], 1000.0
    for _ in range(7):
        c.started_at, c.down_since = now, None  # what start() records
        now += 2.0  # crashed 2 s after its start
        t = now
        while not c.restart_due(t):
            t += 0.5
        waits.append(t - now)
        now = t
    assert waits == [0.0, 1.0, 3.0, 7.0, 15.0, 30.0, 30.0]
    c.started_at, c.down_since = now, None
    assert c.restart_due(now + STABLE_S + 1)  # ran long enough: at once again
    assert c.crashes == 0


def test_a_learner_that_keeps_failing_ends_the_run(tmp_path, monkeypatch):
    """Restarting cannot mend a failure that repeats at every start (a port another process
    holds, a disk that stays full): after MAX_CRASHES quick failures in a row the run ends,
    and ``mintrl up`` exits 1 (``mintrl experiment`` then records the run as failed)."""
    import signal

    from mintrl import launch
    from mintrl.monitor import Monitor

    monkeypatch.setattr(launch, "MAX_CRASHES", 3)
    monkeypatch.setattr(launch, "RESTART_MAX_S", 0.0)  # no waiting between restarts here
    children = [launch.Child("learner", ["mintrl_no_such_module"],  # exits 1 at once
                             tmp_path / "l.log", 0),
                launch.Child("evaluator", ["this"], tmp_path / "e.log", 0)]
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        why = launch.supervise(children, Monitor("r", {}, tmp_path / "eval.jsonl"), True, tmp_path)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    assert why == (f"learner failed 3 times in a row, each within 60 s of its start "
                   f"(see {tmp_path / 'l.log'})")
    assert children[0].restarts == 2


def test_a_service_stops_when_its_launcher_dies_without_stopping_it(tmp_path):
    """``kill -9`` of ``mintrl up`` (or a closed terminal before it handled SIGHUP) left its
    learner, actors and evaluator running unsupervised, writing to the run."""
    import signal
    import subprocess
    import sys
    import time

    from tests.procs import free_port

    parent = subprocess.Popen([sys.executable, "-c", f"""
import os, subprocess, sys, time
env = {{**os.environ, "MINTRL_PARENT_PID": str(os.getpid())}}
child = subprocess.Popen([sys.executable, "-m", "services.evaluator", "--run", "t",
                          "--metrics-port", "0", "--runs-dir", {str(tmp_path)!r},
                          "--connect", "tcp/127.0.0.1:{free_port()}"], env=env,
                         start_new_session=True)
print(child.pid, flush=True)
time.sleep(600)
"""], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    time.sleep(3.0)  # it runs (waiting for a learner that never comes)
    os.kill(child, 0)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        raise AssertionError("the service outlived its launcher")


def test_a_run_started_under_nohup_keeps_ignoring_sighup():
    """``nohup mintrl up &`` (or ``nohup mintrl experiment``): a closed terminal must not stop
    the run; without nohup, SIGHUP stops it cleanly as Ctrl-C does."""
    import signal

    from mintrl import launch

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
        launch.catch_signals()
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
        signal.signal(signal.SIGHUP, signal.SIG_DFL)
        launch.catch_signals()
        assert callable(signal.getsignal(signal.SIGHUP))
    finally:
        for s, h in before.items():
            signal.signal(s, h)


@pytest.mark.parametrize(("argv", "needle"), [
    (["--actors", "0"], "--actors must be in [1, 512]"),  # a learner nothing fed, for ever
    (["--port", "70000"], "--port must be in [1, 65535]"),  # the learner failed 8 times
    (["--metrics-port", "0"], "--metrics-port 0"),  # evaluator and actors got ports 1, 2, ...
    (["--metrics-port", "65534"], "take ports up to 65537"),
    (["--eval-grace", "nan"], "--eval-grace must be >= 0 and finite"),
    (["--eval-episodes", "0"], "--eval-episodes must be in [1, 50]"),
    (["--run", ".."], "--run"),  # logs written beside the runs dir
    (["--suite", "custom", "--tasks", "reach-v3,,push-v3"], "an empty item"),
    (["--learner-arg=--run=other"], "--run is mintrl up's own"),  # a split run
    (["--learner-arg=--listen=tcp/127.0.0.1:9"], "--listen is mintrl up's own"),
])
def test_bad_options_are_refused_before_anything_starts(tmp_path, capsys, argv, needle):
    with pytest.raises(SystemExit) as info:
        launch.main(["--runs-dir", str(tmp_path), *argv])
    assert info.value.code == 2
    assert needle in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no run directory, no log
