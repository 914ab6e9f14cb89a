"""Network faults: an actor in its own network namespace loses its link for 30 s; a hung actor."""

import os
import signal
import time

import pytest

from tests import netns
from tests.procs import Service, by_task, free_port, metrics, received_by_task, total, wait_for

pytestmark = pytest.mark.slow
TASKS = "reach-v3,push-v3"


def _learner(tmp_path, run, listen, lport):
    return Service("learner", [
        "--run", run, "--suite", "custom", "--tasks", TASKS, "--listen", *listen,
        "--metrics-port", lport, "--runs-dir", tmp_path, "--hidden", 16, "--depth", 1,
        "--batch-per-task", 8, "--warmup-steps", 50, "--checkpoint-minutes", 0], tmp_path).start()


def _settled(lport):
    """The learner's metrics once two scrapes 0.5 s apart agree on what was received."""
    first = metrics(lport)
    time.sleep(0.5)
    second = metrics(lport)
    key = "mintrl_transitions_received_total"
    return second if by_task(first, key) == by_task(second, key) else None


@pytest.mark.skipif(not netns.available() and not os.environ.get("CI"), reason="needs root + ip")
def test_link_cut_for_30s_loses_nothing_silently_and_resumes(tmp_path):
    run, port, lport = "netcut", free_port(), free_port()
    with netns.Netns() as ns:
        listen = [f"tcp/{ns.host_ip}:{port}"]
        learner = _learner(tmp_path, run, listen, lport)
        actor = Service("actor", ["--run", run, "--connect", listen[0], "--slots", 2,
                                  "--metrics-port", 0], tmp_path, prefix=ns.prefix()).start()
        try:
            wait_for(lambda: total(metrics(lport), "mintrl_learner_updates_total") > 20, 120,
                     "training over the veth link", [learner, actor])
            ns.link(False)
            time.sleep(30)
            cut = received_by_task(lport, [learner])
            ns.link(True)
            wait_for(lambda: all(v > cut[t] + 100 for t, v in by_task(
                metrics(lport), "mintrl_transitions_received_total").items()),
                120, "the actor streaming again by itself", [learner, actor])
            m = metrics(lport)
            rejected = {dict(k).get("reason"): v
                        for k, v in m.get("mintrl_messages_rejected_total", {}).items()}
            # chunks were either delivered or counted lost by seq; none went into replay twice
            assert set(rejected) <= {"duplicate"}, rejected
            lost = total(m, "mintrl_transitions_lost_total")
            print(f"lost (missing seqs) {lost:.0f}, duplicates dropped {rejected}")
            # compare once nothing is in flight: a scrape mid-ingest may see one chunk on one side
            assert actor.stop(30) == 0
            m = wait_for(lambda: _settled(lport), 30, "ingest to settle", [learner])
            replay = by_task(m, "mintrl_replay_size")
            received = by_task(m, "mintrl_transitions_received_total")
            assert replay == received  # capacity not reached: replay holds exactly what came
        finally:
            actor.stop(30)
            learner.stop(30)


def test_hung_actor_tasks_reassigned_after_lease(tmp_path):
    run, port, lport = "hung", free_port(), free_port()
    aports = [free_port(), free_port()]
    endpoint = f"tcp/127.0.0.1:{port}"
    learner = _learner(tmp_path, run, [endpoint], lport)
    actors = [Service("actor", ["--run", run, "--connect", endpoint, "--slots", 2,
                                "--metrics-port", p], tmp_path, f"actor{i}").start()
              for i, p in enumerate(aports)]
    try:
        wait_for(lambda: [total(metrics(p), "mintrl_actor_tasks") for p in aports] == [1, 1],
                 90, "one task per actor", [learner, *actors])
        actors[0].proc.send_signal(signal.SIGSTOP)
        t0 = time.monotonic()
        wait_for(lambda: total(metrics(aports[1]), "mintrl_actor_tasks") == 2, 40,
                 "the hung actor's task moving after the liveliness lease", [learner, actors[1]])
        print(f"reassigned {time.monotonic() - t0:.1f} s after SIGSTOP")
        before = received_by_task(lport, [learner])
        wait_for(lambda: all(v > before[t] for t, v in by_task(
            metrics(lport), "mintrl_transitions_received_total").items()), 60,
            "both tasks flowing from the remaining actor", [learner, actors[1]])
    finally:
        actors[0].proc.send_signal(signal.SIGCONT)
        for s in (*actors, learner):
            s.stop(30)
