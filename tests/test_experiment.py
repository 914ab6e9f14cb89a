"""``mintrl experiment`` end to end: two methods on the distributed runtime, then the report."""

import json

import pytest

from mintrl import experiment, rundir
from tests.procs import free_port
from tests.test_report import assert_png

TASKS = ["reach-v3", "button-press-topdown-v3", "drawer-close-v3"]
TINY = ["--hidden=32", "--depth=1", "--batch-per-task=32", "--warmup-steps=200",
        "--max-path-length=150", "--checkpoint-minutes=0", "--capacity=5000"]


def test_grid_and_dry_run(tmp_path, capsys):
    args = experiment.parse(["--methods", "all", "--preset", "paper,same_depth", "--seeds", "0,3"])
    runs = experiment.grid(args)
    assert len(runs) == 2 * 7 * 2 and runs[0] == {"run": "paper-mint-s0", "method": "mint",
                                                  "preset": "paper", "seed": 0, "suite": "MT10"}
    assert {r["method"] for r in runs} == set(experiment.METHODS)
    one = experiment.grid(experiment.parse(["--methods", "mint,concat", "--seeds", "1"]))
    assert [r["run"] for r in one] == ["mint-s1", "concat-s1"]
    with pytest.raises(SystemExit):
        experiment.grid(experiment.parse(["--preset", "huge"]))
    argv = ["--suite", "MT10-dup", "--methods", "mint", "--seeds", "0,1", "--name", "dry",
            "--runs-dir", str(tmp_path), "--dry-run", "--learner-arg=--hidden=64"]
    assert experiment.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("mintrl up --suite MT10-dup --method mint --preset paper") == 2
    assert "--learner-arg=--seed=1 --learner-arg=--reward-version=v2 --learner-arg=--hidden=64" in out
    assert not (tmp_path / "dry").exists()
    push = experiment.grid(experiment.parse(["--suite", "push", "--methods", "all"]))
    assert [(r["method"], r["suite"]) for r in push] == [
        ("goal_mint", "push"), ("goal_film", "push"), ("goal_concat", "push"),
        ("goal_concat_all", "push"),
        ("independent", "push10")]
    meta = experiment.manifest(experiment.parse(argv), one[0], "dry", ["py", "-m", "x", "up"], argv)
    assert meta["hidden"] == 64 and meta["depth"] == 0 and meta["command"] == ["mintrl", "up"]


def test_mint_runs_once_when_paper_and_matched_are_compared(capsys):
    """``matched`` sizes the other methods against Mint's paper network: Mint under matched is
    that network, and ran twice (hours each) as two groups of the report."""
    runs = experiment.grid(experiment.parse(["--methods", "mint,concat", "--preset",
                                             "paper,matched"]))
    assert [r["run"] for r in runs] == ["paper-mint-s0", "paper-concat-s0", "matched-concat-s0"]
    assert "mint: --preset matched is its paper network" in capsys.readouterr().out
    alone = experiment.grid(experiment.parse(["--methods", "mint", "--preset", "matched"]))
    assert [r["run"] for r in alone] == ["mint-s0"]  # matched alone still runs it


@pytest.mark.parametrize(("argv", "needle"), [
    (["--methods", "bogus"], "unknown method 'bogus'"),
    (["--methods", "goal_mint"], "unknown method 'goal_mint'"),  # no goals in MT10
    (["--methods", "mint,mint"], "names one more than once"),
    (["--methods", ""], "an empty item"),
    (["--methods", "mint,,concat"], "an empty item"),
    (["--seeds", "0,0"], "names one more than once"),
    (["--seeds", "abc"], "not a comma list of integers"),
    (["--seeds", "-1"], "--seeds must be in [0, 2**32)"),
    (["--preset", "paper,paper"], "names one more than once"),
    (["--preset", "huge"], "unknown preset 'huge'"),
    (["--env-steps", "0"], "--env-steps must be in [1,"),
    (["--actors", "0"], "--actors must be in [1, 512]"),
    (["--port", "70000"], "--port must be in [1, 65535]"),
    (["--eval-episodes", "51"], "--eval-episodes must be in [1, 50]"),
    (["--tasks", "reach-v3"], "--tasks goes with --suite custom"),
    (["--suite", "custom"], "--suite custom needs --tasks"),
    (["--suite", "MT11"], "unknown suite"),
    (["--name", "../x"], "--name"),
    (["--learner-arg=--suite=MT50"], "is the experiment's own (--suite)"),
    (["--learner-arg=--env-steps=5"], "is the experiment's own (--env-steps)"),
])
def test_bad_arguments_are_refused_before_any_run_dir_is_touched(tmp_path, capsys, argv, needle):
    """Unchecked, a bad method name set the earlier attempt's directory aside and then failed
    the run (exit 0 with --no-report); --env-steps 0, the learner's "unlimited", never ended."""
    (tmp_path / "e" / "mint-s0").mkdir(parents=True)
    (tmp_path / "e" / "mint-s0" / "eval.jsonl").write_text("{}\n")
    with pytest.raises(SystemExit) as info:
        experiment.main(["--name", "e", "--runs-dir", str(tmp_path), "--no-report", *argv])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "mintrl experiment: error: " in err and needle in err, err
    assert sorted(p.name for p in (tmp_path / "e").iterdir()) == ["mint-s0"]


def test_an_experiment_whose_runs_did_not_all_finish_exits_1(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(experiment, "run_one", lambda cmd, run_dir, meta: (
        "finished" if "mint-s0" in str(run_dir) else "failed (1)"))
    argv = ["--methods", "mint,concat", "--name", "e", "--runs-dir", str(tmp_path), "--no-report"]
    assert experiment.main(argv) == 1
    assert "runs not finished: concat-s0" in capsys.readouterr().err


@pytest.mark.parametrize("arg", ["--seed=3", "--seed 3", "--reward-version=v1", "--run=x"])
def test_learner_args_the_experiment_sets_itself_are_refused(arg):
    """A --learner-arg=--seed=N came after the experiment's own --seed and won, while the
    manifest (and the report's seeds) recorded the experiment's."""
    with pytest.raises(SystemExit, match="is the experiment's own"):
        experiment.grid(experiment.parse(["--methods", "mint", f"--learner-arg={arg}"]))


def test_runs_made_before_under_other_settings_are_refused(tmp_path):
    """Run again under its name, an experiment skipped the runs that had finished, whatever
    their budget, preset or learner options: one curve would mix them."""
    base = ["--methods", "mint,concat", "--seeds", "0", "--name", "e", "--runs-dir", str(tmp_path),
            "--env-steps", "1000", "--dry-run", "--no-report"]
    args = experiment.parse(base)
    spec = experiment.grid(args)[0]
    run_dir = tmp_path / "e" / spec["run"]
    run_dir.mkdir(parents=True)
    meta = experiment.manifest(args, spec, "e", ["py", "-m", "x", "up"], base)
    rundir.write_json(run_dir / rundir.MANIFEST, {**meta, "status": "finished"})
    assert experiment.main(base) == 0  # the same settings: it goes on (skips the run)
    assert experiment.main([*base, "--actors", "3"]) == 0  # actors do not change what is learnt
    for change, needle in ((["--env-steps", "2000"], "env_steps 1000 -> 2000"),
                           (["--eval-episodes", "10"], "eval "),
                           (["--learner-arg=--hidden=64"], "learner_args [] -> ['--hidden=64']")):
        with pytest.raises(SystemExit, match="had other settings") as info:
            experiment.main([*base, *change])
        assert "mint-s0: " in str(info.value) and needle in str(info.value)
    assert experiment.main([*base[:-4], "--suite", "mt10", *base[-4:]]) == 0  # one suite
    old = {k: v for k, v in meta.items() if k != "eval"}  # a manifest of an older version
    rundir.write_json(run_dir / rundir.MANIFEST, {**old, "status": "finished"})
    assert experiment.main([*base, "--eval-episodes", "10"]) == 0  # its eval is not known
    # a start that failed before any checkpoint is set aside and made afresh: a corrected
    # setting is what the rerun is for
    rundir.write_json(run_dir / rundir.MANIFEST, {**meta, "status": "failed (1)"})
    assert experiment.plan(run_dir) == "fresh"
    assert experiment.main([*base, "--learner-arg=--hidden=64"]) == 0
    (run_dir / "checkpoints").mkdir()
    (run_dir / "checkpoints" / "ckpt-000000000010.pt").write_bytes(b"x")
    assert experiment.plan(run_dir) == "resume"  # resumed: its settings must hold
    with pytest.raises(SystemExit, match="had other settings"):
        experiment.main([*base, "--learner-arg=--hidden=64"])


@pytest.mark.slow
def test_experiment_mint_vs_concat_produces_curves_and_tables(tmp_path, capsys):
    argv = ["--suite", "custom", "--tasks", ",".join(TASKS), "--methods", "mint,concat",
            "--seeds", "0", "--env-steps", "3600", "--name", "ci", "--runs-dir", str(tmp_path),
            "--actors", "1", "--eval-period", "250", "--eval-episodes", "2",
            "--eval-max-steps", "100", "--port", str(free_port()),
            "--metrics-port", str(free_port()), *[f"--learner-arg={a}" for a in TINY]]
    assert experiment.main(argv) == 0
    out = capsys.readouterr().out
    exp = tmp_path / "ci"
    updates = 0
    for run in ("mint-s0", "concat-s0"):
        meta = json.loads((exp / run / "run.json").read_text())
        assert meta["status"] == "finished", (out, (exp / run / "up.log").read_text()[-3000:])
        assert rundir.learner_state(exp / run) == "finished"
        assert meta["method"] == run.split("-")[0] and meta["seed"] == 0 and meta["hidden"] == 32
        evals = [json.loads(line) for line in (exp / run / "eval.jsonl").read_text().splitlines()]
        # the budget stops the run (an actor may overshoot by a chunk if ingest stalls > 0.5 s)
        assert len(evals) >= 2 and 3600 <= evals[-1]["env_steps"] <= 3960
        assert set(evals[-1]["success"]) == set(TASKS)
        updates += evals[-1]["version"]
    assert updates >= 1500  # a few thousand updates in all
    md = (exp / "report" / "summary.md").read_text()
    assert_png(exp / "report" / "curves.png")
    assert (exp / "report" / "sharing_mint.png").is_file()
    for task in TASKS:
        assert f"| {task} |" in md
    assert "| mint | 32 | 1 |" in md and "| concat | 32 | 1 |" in md  # parameter table
    assert "2 episodes per task" in md and "**differs from it**" in md
    # a second call skips what finished and only rewrites the report
    assert experiment.main(argv) == 0
    assert capsys.readouterr().out.count("finished before, skipped") == 2


@pytest.mark.slow
def test_push_experiment_goal_mint_on_200_buckets_and_the_independent_baseline(tmp_path, capsys):
    """Section 6.2 on the distributed runtime: goal_mint on the 200-bucket suite (actors rotate
    9 goals x 3 paths, the learner samples 9 buckets per update), independent SAC on push10, with
    V1 rewards; the report carries final distances and states the reward version."""
    argv = ["--suite", "push", "--methods", "all", "--seeds", "0", "--env-steps", "8100",
            "--name", "push", "--runs-dir", str(tmp_path), "--actors", "1",
            "--eval-period", "100", "--eval-episodes", "4", "--eval-max-steps", "60",
            "--reward-version", "v1", "--port", str(free_port()),
            "--metrics-port", str(free_port()),
            *[f"--learner-arg={a}" for a in [*TINY[:3], "--warmup-steps=100",
                                             "--max-path-length=60", "--checkpoint-minutes=0"]]]
    assert experiment.main(argv) == 0
    out = capsys.readouterr().out
    exp = tmp_path / "push"
    for run, suite, n_eval in (("goal_mint-s0", "push", 4), ("independent-s0", "push10", 10)):
        meta = json.loads((exp / run / "run.json").read_text())
        assert meta["status"] == "finished", (out, (exp / run / "up.log").read_text()[-3000:])
        assert meta["suite"] == suite and meta["reward_version"] == "v1"
        evals = [json.loads(line) for line in (exp / run / "eval.jsonl").read_text().splitlines()]
        assert len(evals) >= 2 and 8100 <= evals[-1]["env_steps"] <= 8910
        assert len(evals[-1]["success"]) == n_eval
        assert evals[-1]["reward_function_version"] == "v1" and evals[-1]["episodes_per_task"] == 1
    for run, n in (("goal_mint-s0", 4), ("independent-s0", 10)):
        last = json.loads((exp / run / "eval.jsonl").read_text().splitlines()[-1])
        assert 0 < last["final_distance"] < 1.5 and len(last["final_distance_per_goal"]) == n
    log = (exp / "goal_mint-s0" / "logs" / "actor0.log").read_text()
    assert "owns 200 goal buckets, steps 27 envs" in log
    md = (exp / "report" / "summary.md").read_text()
    assert "final distance (m)" in md and "Reward function: v1" in md
    assert "one episode on each of 4, 10 goal buckets" in md and "goal variation i" not in md
    assert_png(exp / "report" / "curves.png")


CHILD = """
import signal, sys, time
signal.signal(signal.SIGINT, lambda *_: (print("mintrl up: interrupted", flush=True), sys.exit(0)))
print("ready", flush=True)
time.sleep(60)
print("mintrl up: finished", flush=True)
"""

DRIVER = """
import signal, sys
from pathlib import Path
from mintrl import experiment
print(experiment.run_one([sys.executable, "-c", sys.argv[2]], Path(sys.argv[1]), {"run": "x"}),
      flush=True)
"""


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_to_the_experiment_stops_its_run_even_with_sigint_ignored(tmp_path, sig):
    """``kill -INT``/``-TERM`` of ``mintrl experiment`` alone (started with & or nohup, which
    leaves SIGINT ignored and Python without KeyboardInterrupt) reaches the run's launcher
    as SIGINT, and the manifest says interrupted."""
    import signal
    import subprocess
    import sys
    import time

    run_dir = tmp_path / "run"
    driver = subprocess.Popen(
        [sys.executable, "-c", DRIVER, str(run_dir), CHILD], stdout=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 30
        while "ready" not in ((run_dir / "up.log").read_text() if (run_dir / "up.log").exists()
                              else ""):
            assert time.monotonic() < deadline and driver.poll() is None
            time.sleep(0.05)
        driver.send_signal(getattr(signal, sig))
        out, _ = driver.communicate(timeout=20)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode == 0 and out.strip() == "interrupted"
    assert json.loads((run_dir / "run.json").read_text())["status"] == "interrupted"


def test_a_custom_suite_may_repeat_a_task():
    """Repeats are the custom suite's duplicate tasks (suffixed #2), not the same run twice."""
    runs = experiment.grid(experiment.parse(["--suite", "custom", "--tasks",
                                             "reach-v3,reach-v3,push-v3", "--methods", "mint"]))
    assert [r["run"] for r in runs] == ["mint-s0"]
