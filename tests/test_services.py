"""Multi-process tests of the distributed runtime: real processes, real Zenoh on loopback."""

import threading
import time

import pytest
import torch

from mintrl import checkpoint, rundir, wire
from mintrl.service_main import open_client_bus
from tests.procs import (
    Service,
    by_task,
    free_port,
    metrics,
    received_by_task,
    sd_actors,
    total,
    wait_for,
)

pytestmark = pytest.mark.slow

SMALL_LEARNER = ["--hidden", 32, "--depth", 1, "--batch-per-task", 16, "--warmup-steps", 100,
                 "--param-period", 5, "--checkpoint-minutes", 0, "--capacity", 20000]


class Recorder:
    """A Zenoh client that records eval reports and the policy_version of every chunk."""

    def __init__(self, run, endpoint):
        self.bus = open_client_bus([endpoint])
        self.versions, self.evals, self.lock = [], [], threading.Lock()
        self.bus.subscribe(wire.transitions_wildcard(run), self._chunk)
        self.bus.subscribe(wire.eval_key(run), self._eval)

    def _chunk(self, _key, payload):
        with self.lock:
            self.versions.append(wire.decode_transitions(
                payload, key_task=None, num_tasks=10, obs_dim=39, act_dim=4).policy_version)

    def _eval(self, _key, payload):
        with self.lock:
            self.evals.append(wire.decode_eval(payload))


def test_mt10_two_actors_kill_and_learner_restart(tmp_path):
    run, port, lport, eport = "e2e", free_port(), free_port(), free_port()
    aports = [free_port(), free_port()]
    endpoint = f"tcp/127.0.0.1:{port}"
    learner_args = ["--run", run, "--suite", "MT10", "--method", "mint", "--listen", endpoint,
                    "--metrics-port", lport, "--runs-dir", tmp_path, *SMALL_LEARNER]
    learner = Service("learner", learner_args, tmp_path).start()
    actors = [Service("actor", ["--run", run, "--connect", endpoint, "--slots", 10,
                                "--metrics-port", p], tmp_path, f"actor{i}").start()
              for i, p in enumerate(aports)]
    evaluator = Service("evaluator", ["--run", run, "--connect", endpoint, "--metrics-port", eport,
                                      "--runs-dir", tmp_path, "--eval-period", 100,
                                      "--episodes", 1, "--max-steps", 20], tmp_path).start()
    everyone = [learner, *actors, evaluator]
    rec = Recorder(run, endpoint)
    try:
        # transitions of all 10 tasks reach the learner; both actors share the tasks
        wait_for(lambda: len([v for v in by_task(metrics(lport),
                                                 "mintrl_transitions_received_total").values()
                              if v > 0]) == 10, 120, "transitions for all 10 tasks", everyone)
        # an actor that asked before it saw the other may hold all 10 for a moment: fair share
        wait_for(lambda: [total(metrics(p), "mintrl_actor_tasks") for p in aports] == [5, 5],
                 60, "five tasks per actor", everyone)
        # the learner lists both actors' /metrics for Prometheus (http_sd_configs)
        listed = wait_for(lambda: (sd := sd_actors(lport)) and len(sd) == 2 and sd, 30,
                          "both actors in the learner's /sd/actors", everyone)
        assert sorted(listed.values()) == sorted(f"127.0.0.1:{p}" for p in aports)
        # params flow back: actors act with rising versions, an eval report comes out
        wait_for(lambda: total(metrics(lport), "mintrl_learner_updates_total") > 50, 120,
                 "updates", everyone)
        wait_for(lambda: rec.evals, 120, "an eval report", everyone)
        assert (tmp_path / run / "eval.jsonl").read_text().count("\n") >= 1
        wait_for(lambda: max(rec.versions, default=0) > 0, 60, "chunks stamped with params",
                 everyone)
        wait_for(lambda: all(total(metrics(p), "mintrl_actor_policy_version") > 0
                             for p in aports), 30, "both actors acting with params", everyone)
        assert total(metrics(lport), "mintrl_messages_rejected_total") == 0

        # kill -9 one actor: the other takes its tasks (5.7 s on a quiet machine: it re-asks
        # every 2 s and builds 5 envs; the limit leaves room for a loaded one) and every task
        # keeps flowing
        actors[0].kill9()
        t0 = time.monotonic()
        wait_for(lambda: total(metrics(aports[1]), "mintrl_actor_tasks") == 10, 60,
                 "reassignment to the surviving actor", [learner, actors[1]])
        reassigned = time.monotonic() - t0
        assert list(wait_for(lambda: (sd := sd_actors(lport)) is not None and len(sd) == 1 and sd,
                             30, "the killed actor gone from /sd/actors", [learner]).values()) \
            == [f"127.0.0.1:{aports[1]}"]
        before = received_by_task(lport, [learner, actors[1]])
        wait_for(lambda: all(v > before[t] for t, v in
                             by_task(metrics(lport), "mintrl_transitions_received_total").items()),
                 60, "every task rising after the kill", [learner, actors[1]])
        print(f"reassigned in {reassigned:.1f} s")

        # restart the learner from its checkpoint: counts continue, the actor reconnects. It
        # comes back with its replay on the device (the torch replay, on this CPU): the host
        # replay's checkpoint loads into it, and the Zenoh ingest thread inserts into it
        assert learner.stop() == 0
        assert rundir.learner_state(tmp_path / run) == "stopped"  # exit 0, but not its budget
        ckpt = checkpoint.load(checkpoint.latest(tmp_path / run / "checkpoints"), restore_rng=False)
        updates, sizes = ckpt["sac"]["updates"], ckpt["replay"]["size"]
        learner = Service("learner", [*learner_args, "--resume", "true", "--replay-on", "device"],
                          tmp_path, "learner2").start()
        m = wait_for(lambda: metrics(lport), 60, "restarted learner's metrics", [learner])
        started = wait_for(lambda: "replay on " in learner.log.read_text() and
                           learner.log.read_text(), 30, "the learner's startup line", [learner])
        assert "replay on the host" not in started  # on its device (cpu here, cuda on a GPU)
        assert total(m, "mintrl_learner_run_updates") >= updates  # the run's (counters: 0)
        replay = wait_for(lambda: by_task(metrics(lport), "mintrl_replay_size"), 30, "replay",
                          [learner])
        assert sum(replay.values()) >= int(sizes.sum()) and len(replay) == 10
        wait_for(lambda: total(metrics(lport), "mintrl_learner_env_steps")
                 > int(torch.as_tensor(ckpt["ingest"]["received"]).sum()) + 500,
                 90, "the actor streaming again after the learner restart", [learner, actors[1]])
        wait_for(lambda: total(metrics(lport), "mintrl_learner_run_updates") > updates + 20,
                 90, "updates continuing", [learner, actors[1]])
    finally:
        rec.bus.close()
        for s in [learner, *actors, evaluator]:
            if s.proc is not None:
                s.stop(timeout=30)
