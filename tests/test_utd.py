"""The learner keeps the update-to-data ratio within 10% of its target, fast or slow actors."""

import pytest

from tests.procs import Service, free_port, metrics, total, wait_for

pytestmark = pytest.mark.slow
TASKS = "reach-v3,push-v3,window-open-v3"


def _run(tmp_path, learner_extra, actor_extra, target, min_updates):
    run, port, lport, aport = "utd", free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    learner = Service("learner", [
        "--run", run, "--suite", "custom", "--tasks", TASKS, "--listen", endpoint,
        "--metrics-port", lport, "--runs-dir", tmp_path, "--checkpoint-minutes", 0,
        "--warmup-steps", 50, "--lead-steps", 20, "--updates-per-step", target,
        *learner_extra], tmp_path).start()
    actor = Service("actor", ["--run", run, "--connect", endpoint, "--slots", 3,
                              "--metrics-port", aport, "--chunk-size", 10, *actor_extra],
                    tmp_path).start()
    try:
        wait_for(lambda: total(metrics(lport), "mintrl_learner_updates_total") >= min_updates,
                 240, f"{min_updates} updates", [learner, actor])
        m, a = metrics(lport), metrics(aport)
        return (total(m, "mintrl_update_to_data_ratio"), total(m, "mintrl_learner_wait_seconds_total"),
                total(a, "mintrl_actor_throttled_seconds_total"))
    finally:
        actor.stop(30)
        learner.stop(60)


def test_fast_actors_wait_for_the_learner(tmp_path):
    ratio, _learner_wait, actor_wait = _run(
        tmp_path, ["--hidden", 64, "--depth", 2, "--batch-per-task", 64], [], 1.0, 1200)
    assert abs(ratio - 1.0) <= 0.1, ratio
    assert actor_wait > 1.0, actor_wait  # the actor was held back by its allowance


def test_slow_actor_makes_the_learner_wait(tmp_path):
    ratio, learner_wait, _ = _run(
        tmp_path, ["--hidden", 16, "--depth", 1, "--batch-per-task", 8],
        ["--max-steps-per-s", 40], 2.0, 1000)
    assert abs(ratio - 2.0) <= 0.2, ratio
    assert learner_wait > 1.0, learner_wait  # the learner was held back by missing data
