"""Unit tests of the learner's parts, and learner + actor wired over the in-process bus."""

import threading
import time

import msgpack
import numpy as np
import pytest
import torch

from mintrl import wire
from mintrl.bus import LocalBus, LocalNetwork
from mintrl.metrics import LearnerMetrics
from mintrl.replay import ReplaySpec, TaskReplay
from services.actor.config import ActorConfig
from services.actor.service import ActorService
from services.learner.config import LearnerConfig
from services.learner.coordinator import TaskCoordinator
from services.learner.ingest import Ingest
from services.learner.ratelimit import UpdateToData
from services.learner.service import LearnerService
from tests.helpers import running

RUN = "unit"


def test_coordinator_covers_every_task_before_a_second_and_shares_fairly():
    c = TaskCoordinator([f"t{i}" for i in range(10)], max_actors_per_task=2)
    c.alive("a")
    c.alive("b")
    assert c.request("a", 10) == list(range(10))  # share = 10 * 2 / 2
    assert c.request("b", 4) == [0, 1, 2, 3]  # second copies of the least covered
    c.alive("c")
    # b holds 4 at most, so a and c cover the other 16: share 8 (not ceil(20 / 3) = 7)
    assert len(c.request("a", 10)) == 8
    assert c.release("b") == [0, 1, 2, 3]


def test_the_fair_share_leaves_no_task_uncovered_when_slots_differ():
    """``ceil(tasks / actors)`` ignored what each actor can host: one of 10 slots and one of 1
    left 4 of 10 tasks without an actor for good (and the learner, paced by the least-filled
    task, stalled), though actors x slots >= tasks, the README's one rule."""
    c = TaskCoordinator([f"t{i}" for i in range(10)])
    c.alive("a")
    c.alive("b")
    assert c.request("b", 1) == [0]
    assert c.request("a", 10) == list(range(1, 10)) and c.uncovered() == []
    assert c.request("b", 1) == [0] and c.request("a", 10) == list(range(1, 10))


def test_a_token_whose_actor_never_asks_stops_counting_in_the_share():
    from services.learner.coordinator import NO_TOKEN_GRACE_S

    now = [0.0]
    c = TaskCoordinator([f"t{i}" for i in range(10)], clock=lambda: now[0])
    for actor in ("a", "b", "stuck"):
        c.alive(actor)
    assert len(c.request("a", 10)) == 4 and len(c.request("b", 10)) == 4  # share ceil(10 / 3)
    assert len(c.uncovered()) == 2  # kept for "stuck", which may ask any moment
    now[0] += NO_TOKEN_GRACE_S + 1  # it never did: a and b share everything
    assert len(c.request("a", 10)) == 5 and len(c.request("b", 10)) == 5
    assert c.uncovered() == []
    c.request("stuck", 10)  # asking at last, it counts again, and the share falls back
    assert len(c.request("a", 10)) == 4


def test_coordinator_reassigns_released_tasks_and_keeps_preferred():
    c = TaskCoordinator([f"t{i}" for i in range(6)])
    c.alive("a")
    c.alive("b")
    assert c.request("a", 6) == [0, 1, 2]
    assert c.request("b", 6) == [3, 4, 5]
    assert c.request("x", 6) == []  # standby: every task has its one actor
    c.release("a")
    c.release("x")
    assert c.request("b", 6) == list(range(6))
    fresh = TaskCoordinator([f"t{i}" for i in range(6)])  # a restarted learner
    fresh.alive("a")
    fresh.alive("b")
    assert fresh.request("b", 3, prefer=[5, 4, 3]) == [3, 4, 5]
    assert fresh.request("a", 3, prefer=[0, 1, 2]) == [0, 1, 2]


def test_preferred_tasks_out_of_range_or_held_elsewhere_are_not_taken():
    """``current`` comes from the actor's request: a task id the suite does not have, or one
    another actor holds, must not be handed out (a second copy, or an index error)."""
    c = TaskCoordinator([f"t{i}" for i in range(4)])
    c.alive("a")
    c.alive("b")
    assert c.request("a", 2, prefer=[1]) == [0, 1]
    assert c.request("b", 2, prefer=[99, -1, 1, 1]) == [2, 3]
    assert c.request("a", 2) == [0, 1] and c.request("b", 2) == [2, 3]


def test_a_bad_assign_request_is_counted_and_answered_with_no_task(tmp_path):
    from tests.helpers import small_learner

    learner = small_learner(tmp_path, RUN)
    try:
        for payload in (b"\xc1", msgpack.packb({"v": 1, "kind": "assign_request", "actor": "a",
                                                "slots": -3})):
            reply = wire.decode_assign(learner._on_assign("k", payload))
            assert reply.tasks == () and reply.reason.startswith("bad request: ")
        assert learner.ingest.rejected == {"decode": 1, "field": 1}
        assert learner.metrics.registry.get_sample_value(
            "mintrl_messages_rejected_total", {"reason": "field"}) == 1
        good = wire.AssignRequest(actor="a", slots=2).encode()
        assert len(wire.decode_assign(learner._on_assign("k", good)).tasks) == 2
    finally:
        learner.close()


def test_requests_without_a_liveliness_token_hold_tasks_for_the_grace_period_only():
    """Stray requests (no token behind them), and a request that arrives after its actor's
    token went, once reserved tasks for the rest of the run and shrank every fair share."""
    from services.learner.coordinator import NO_TOKEN_GRACE_S

    now = [0.0]
    c = TaskCoordinator([f"t{i}" for i in range(10)], clock=lambda: now[0])
    for i in range(9):
        assert c.request(f"ghost{i}", 1) == [i]
    c.alive("real")
    assert c.request("real", 10) == [9]  # the ghosts still count, for now
    assert c.alive_count() == 10
    now[0] += NO_TOKEN_GRACE_S + 1
    assert c.alive_count() == 1 and c.uncovered() == list(range(9))
    assert c.request("real", 10) == list(range(10))
    # a late request of an actor whose token is gone: its tasks come back after the grace
    c.alive("a")
    assert c.request("a", 10) == []  # "real" gives up half (share 10 / 2) on its next ask
    kept = c.request("real", 10)
    rest = sorted(set(range(10)) - set(kept))
    assert len(kept) == 5 and c.request("a", 10) == rest
    assert c.release("a") == rest
    assert c.request("a", 10) == rest  # in flight when the token went
    now[0] += NO_TOKEN_GRACE_S + 1
    assert c.request("real", 10) == list(range(10))
    # an actor whose token comes a moment after its first request keeps its tasks
    assert c.request("b", 10) == []
    c.alive("b")
    now[0] += 10 * NO_TOKEN_GRACE_S
    assert len(c.request("real", 10)) == 5 and len(c.request("b", 10)) == 5
    now[0] += 10 * NO_TOKEN_GRACE_S
    assert len(c.assignment()["b"]) == 5 and c.alive_count() == 2


def test_coordinator_lists_the_actors_metrics_for_prometheus_discovery():
    """``/sd/actors``: each actor that said where its /metrics is, while it counts; gone or
    expired actors leave. Two live actors may claim one address (both listed: which one is
    right cannot be told); a live claim replaces one whose token is gone."""
    from services.learner.coordinator import NO_TOKEN_GRACE_S

    now = [0.0]
    c = TaskCoordinator([f"t{i}" for i in range(4)], clock=lambda: now[0])
    for a in ("a", "b", "quiet"):
        c.alive(a)
    c.request("a", 2, metrics="10.0.0.5:7462")
    c.request("b", 2, metrics="10.0.0.6:7462")
    c.request("quiet", 2)  # serves no /metrics
    assert c.targets() == {"a": "10.0.0.5:7462", "b": "10.0.0.6:7462"}
    assert c.sd_groups() == [{"targets": ["10.0.0.5:7462"], "labels": {"actor": "a"}},
                             {"targets": ["10.0.0.6:7462"], "labels": {"actor": "b"}}]
    c.request("b", 2, metrics="10.0.0.6:7463")  # moved: the newest request says where
    c.request("a2", 2, metrics="10.0.0.5:7462")  # a's successor, before a's token went
    assert c.targets() == {"a": "10.0.0.5:7462", "a2": "10.0.0.5:7462", "b": "10.0.0.6:7463"}
    c.release("a")
    c.request("a", 2, metrics="10.0.0.5:7462")  # a late request of the gone one ...
    c.request("a2", 2, metrics="10.0.0.5:7462")  # ... replaced by the live claim
    assert c.targets() == {"a2": "10.0.0.5:7462", "b": "10.0.0.6:7463"}
    c.release("b")
    assert c.targets() == {"a2": "10.0.0.5:7462"}
    now[0] += NO_TOKEN_GRACE_S + 1  # a2 never showed a token
    assert c.targets() == {}
    c.request("b", 2, metrics="10.0.0.6:7463")
    c.request("b", 2)  # its metrics turned off
    assert c.sd_groups() == []


def test_a_bad_metrics_field_is_counted_and_the_actor_still_gets_tasks(tmp_path):
    from tests.helpers import small_learner

    learner = small_learner(tmp_path, RUN)
    try:
        good = wire.AssignRequest("a1", 1, metrics="10.0.0.5:7462").encode()
        assert [t.name for t in wire.decode_assign(learner._on_assign("k", good)).tasks] \
            == ["reach-v3"]
        bad = msgpack.packb({"v": 1, "kind": "assign_request", "actor": "a2", "slots": 1,
                             "metrics": "10.0.0.6"})
        reply = wire.decode_assign(learner._on_assign("k", bad))
        assert [t.name for t in reply.tasks] == ["push-v3"] and reply.reason == ""
        assert learner.ingest.rejected == {"field": 1}
        assert learner.coordinator.targets() == {"a1": "10.0.0.5:7462"}  # a2 not listed
    finally:
        learner.close()


def test_metrics_server_answers_extra_routes_as_json_and_metrics_elsewhere():
    import json
    import urllib.error
    import urllib.request

    from mintrl.config import SettingError
    from mintrl.metrics import serve
    from tests.procs import free_port

    m = LearnerMetrics()
    port = free_port()
    server = serve(m.registry, port, "127.0.0.1", {"/sd/actors": lambda: [{"targets": ["h:1"]}],
                                                   "/broken": lambda: 1 / 0})
    url = f"http://127.0.0.1:{port}"
    try:
        for path in ("/sd/actors", "/sd/actors/"):
            with urllib.request.urlopen(url + path, timeout=10) as r:
                assert r.headers["Content-Type"] == "application/json"
                assert json.loads(r.read()) == [{"targets": ["h:1"]}]
        with urllib.request.urlopen(url + "/metrics", timeout=10) as r:
            assert b"mintrl_learner_updates_total" in r.read()
        for path, data, code in (("/sd/actors", b"x", 405), ("/broken", None, 500)):
            with pytest.raises(urllib.error.HTTPError) as info:
                urllib.request.urlopen(url + path, data=data, timeout=10)
            assert info.value.code == code
        with urllib.request.urlopen(url + "/sd/actors", timeout=10) as r:  # still serving
            assert r.status == 200
    finally:
        server.close()
    with pytest.raises(urllib.error.URLError):  # closed: the port is free again
        urllib.request.urlopen(url + "/metrics", timeout=10)
    again = serve(m.registry, port, "127.0.0.1")  # and can be bound again
    try:  # a port in use is a setting (exit 2, and a Ray actor says "rejected"), not a crash
        with pytest.raises(SettingError, match=f"cannot serve /metrics on 127.0.0.1:{port}"):
            serve(m.registry, port, "127.0.0.1")
    finally:
        again.close()
    serve(m.registry, 0).close()  # port 0: nothing served, nothing to close


def test_a_learner_waiting_for_data_says_which_tasks_once_a_minute(caplog, tmp_path):
    """A run paced by a task nobody steps (fewer slots than tasks, an actor that cannot host
    it) waited without a word; after STALL_S the learner names the tasks, once a minute."""
    import logging

    from services.learner.ratelimit import STALL_S, StallReport
    from tests.helpers import small_learner

    stall = StallReport(logging.getLogger("mintrl.test"))
    asked = []

    def why():
        asked.append(1)
        return ["push-v3"], ["push-v3"]
    with caplog.at_level(logging.WARNING, logger="mintrl.test"):
        stall.waiting(0.0, why)
        stall.waiting(STALL_S - 1, why)
        assert not caplog.records and not asked  # nothing looked up before it is a stall
        stall.waiting(STALL_S + 1, why)
        stall.waiting(STALL_S + 2, why)  # once a minute
        stall.updated()
        stall.waiting(STALL_S + 3, why)
    assert len(caplog.records) == 1
    assert "tasks without an actor: push-v3; tasks short of data: push-v3" in caplog.text
    learner = small_learner(tmp_path, RUN)  # what the learner names: tasks without an actor
    try:  # (nobody asked yet: both) and those short of data
        assert learner._waiting_for(learner.schedule.paced(learner.ingest.received)) == (
            ["reach-v3", "push-v3"], ["reach-v3", "push-v3"])
    finally:
        learner.close()


def test_update_to_data_pacing():
    p = UpdateToData(ratio=2.0, warmup=10, lead=4)
    received = np.array([12, 14])  # fresh: 2 and 4
    assert not p.can_update(0, np.array([9, 50]))  # a task still warming up
    assert p.can_update(0, received) and p.can_update(3, received)
    assert not p.can_update(4, received)  # 5 > 2 * min(fresh) = 4
    assert p.allowance(0) == 15 and p.allowance(10) == 20
    assert p.measured(4, received) == pytest.approx(4 / 3)
    b = UpdateToData(ratio=1.0, warmup=1, lead=4, budget_per_task=20)
    assert b.allowance(100) == 20
    assert b.finished(19, np.array([20, 20])) and not b.finished(18, np.array([20, 20]))


@pytest.mark.parametrize(("ratio", "lead"), [(2.0, 4), (1.0, 1), (0.5, 1), (0.25, 2), (0.05, 10),
                                             (0.005, 100)])
def test_update_to_data_pacing_never_deadlocks(ratio, lead):
    """Actors stepping every task exactly up to the allowance always let the next update run
    (with a ratio below 1 / lead the allowance once stopped one step short of it)."""
    p = UpdateToData(ratio=ratio, warmup=10, lead=lead)
    for updates in range(200):
        received = np.full(3, p.allowance(updates))
        assert p.can_update(updates, received), (updates, received)


def _ingest():
    replay = TaskReplay(ReplaySpec(num_tasks=2, capacity=100, obs_dim=3, act_dim=2))
    ing = Ingest(RUN, ["a-v3", "b-v3"], replay, threading.Lock(), LearnerMetrics(), lambda: 7)
    return ing, replay


def _chunk(task=0, seq=0, n=5, actor="x", epoch=0, **override):
    f = {"obs": np.ones((n, 3), np.float32), "action": np.zeros((n, 2), np.float32),
         "reward": np.ones(n, np.float32), "next_obs": np.ones((n, 3), np.float32),
         "terminated": np.zeros(n, bool), "truncated": np.zeros(n, bool),
         "success": np.zeros(n, bool)}
    f.update(override)
    return wire.Transitions(run=RUN, actor=actor, task=task, seq=seq, policy_version=3,
                            epoch=epoch, **f).encode()


def test_ingest_accepts_counts_loss_and_rejects_without_touching_replay():
    ing, replay = _ingest()
    key0, key1 = wire.transitions_key(RUN, 0), wire.transitions_key(RUN, 1)
    assert ing.handle(key0, _chunk(seq=0))
    assert ing.handle(key0, _chunk(seq=3))  # seq 1, 2 never arrived
    assert ing.metrics.transitions_lost.labels("a-v3")._value.get() == 2
    before = {k: v.copy() for k, v in replay.data.items()}
    bad = [
        (key0, b"\x00garbage", "decode"),
        (key0, _chunk(seq=3), "duplicate"),
        (key1, _chunk(task=0, seq=9), "key_mismatch"),
        (wire.transitions_key(RUN, 5), _chunk(task=5), "unknown_task"),
        (key0, _chunk(seq=10, obs=np.full((5, 3), np.nan, np.float32)), "nonfinite"),
        (key0, _chunk(seq=10, reward=np.full(5, 3e38, np.float32)), "range"),
        (key0, _chunk(seq=11, obs=np.ones((5, 4), np.float32), next_obs=np.ones((5, 4), np.float32)),
         "shape"),
        ("mintrl/other/transitions/0", _chunk(seq=12), "key_mismatch"),
    ]
    for key, payload, _reason in bad:
        assert not ing.handle(key, payload)
    assert replay.size.tolist() == [10, 0] and ing.received.tolist() == [10, 0]
    for k, v in replay.data.items():
        np.testing.assert_array_equal(v, before[k])
    expected = {}
    for *_, reason in bad:
        expected[reason] = expected.get(reason, 0) + 1
    assert ing.rejected == expected
    assert ing.handle(key0, _chunk(seq=4))  # and it keeps working


def test_a_seq_far_ahead_is_rejected_and_the_stream_goes_on():
    from services.learner.ingest import MAX_SEQ_GAP

    ing, replay = _ingest()
    key0 = wire.transitions_key(RUN, 0)
    assert ing.handle(key0, _chunk(seq=1))
    assert not ing.handle(key0, _chunk(seq=2**64 - 1))
    assert not ing.handle(key0, _chunk(seq=2 + MAX_SEQ_GAP))
    assert ing.rejected == {"field": 2}
    assert ing.metrics.transitions_lost.labels("a-v3")._value.get() == 0
    assert ing.handle(key0, _chunk(seq=2)) and ing.handle(key0, _chunk(seq=1 + MAX_SEQ_GAP))
    assert ing.metrics.transitions_lost.labels("a-v3")._value.get() == MAX_SEQ_GAP - 2
    assert replay.size.tolist() == [15, 0]


def test_seq_0_restarts_a_stream_and_other_repeats_stay_duplicates():
    """An actor restarted under its id, or a learner resumed from a checkpoint while its actors
    start again, sends seq 0 again: accepted (no loss counted); any other repeat is dropped."""
    ing, replay = _ingest()
    key0 = wire.transitions_key(RUN, 0)
    for seq in range(3):
        assert ing.handle(key0, _chunk(seq=seq))
    resumed, replay2 = _ingest()
    resumed.load_state_dict(ing.state_dict())
    for i, (seq, accepted) in enumerate([(0, True), (1, True), (1, False), (0, True), (1, True)]):
        assert resumed.handle(key0, _chunk(seq=seq)) is accepted, i
    assert resumed.rejected == {"duplicate": 1}
    assert replay2.size.tolist() == [20, 0] and resumed.received.tolist() == [15 + 20, 0]
    lost = resumed.metrics.transitions_lost.labels("a-v3")._value
    assert lost.get() == 0
    assert resumed.handle(key0, _chunk(seq=3)) and lost.get() == 1  # a gap still counts


def test_a_restarted_stream_whose_first_chunks_did_not_count_is_taken():
    """An actor restarted under its id whose seq-0 chunk was refused (NaN) or lost: its next
    chunks lie far below the old stream's last and start the stream afresh; before, each was
    a duplicate until the new stream passed 5000. Repeats near the last stay duplicates."""
    from services.learner.ingest import RESTART_BELOW

    ing, replay = _ingest()
    key0 = wire.transitions_key(RUN, 0)
    assert ing.handle(key0, _chunk(seq=5000))
    assert not ing.handle(key0, _chunk(seq=5000 - RESTART_BELOW))  # a late repeat
    assert not ing.handle(key0, _chunk(seq=0, obs=np.full((5, 3), np.nan, np.float32)))
    assert all(ing.handle(key0, _chunk(seq=s)) for s in range(1, 6))
    assert not ing.handle(key0, _chunk(seq=3))  # within the new life, a repeat is one
    assert ing.rejected == {"duplicate": 2, "nonfinite": 1}
    assert replay.size.tolist() == [30, 0] and ing.received.tolist() == [30, 0]
    assert ing.metrics.transitions_lost.labels("a-v3")._value.get() == 0


def test_a_resumed_learner_takes_a_stream_restarted_since_its_checkpoint():
    """The actor restarted after the checkpoint (its new stream at seq 20 when the learner
    resumes with the old stream's last, 499): its first chunk starts the stream afresh, where
    every chunk up to 499 was a duplicate, for as long as the old stream had run. A stream
    that went on is counted as before: its gap is what the lost learner life held."""
    ing, _ = _ingest()
    key0, key1 = wire.transitions_key(RUN, 0), wire.transitions_key(RUN, 1)
    assert ing.handle(key0, _chunk(seq=499)) and ing.handle(key1, _chunk(task=1, seq=7))
    resumed, replay = _ingest()
    resumed.load_state_dict(ing.state_dict())
    assert resumed.handle(key0, _chunk(seq=20)) and resumed.handle(key0, _chunk(seq=21))
    assert not resumed.handle(key0, _chunk(seq=21))  # within this life, a repeat is one
    assert resumed.handle(key1, _chunk(task=1, seq=10))
    assert not resumed.handle(key1, _chunk(task=1, seq=9))
    assert resumed.rejected == {"duplicate": 2}
    assert resumed.metrics.transitions_lost.labels("a-v3")._value.get() == 0
    assert resumed.metrics.transitions_lost.labels(resumed.task_names[1])._value.get() == 2
    assert replay.size.tolist() == [10, 5]


def test_ingest_keeps_the_last_seq_of_the_streams_used_most_recently_only():
    """Actors take a new id per start (and a client may invent ids): the last-seq map is bounded,
    forgetting the stream that sent least recently; a forgotten stream starts afresh."""
    ing, replay = _ingest()
    ing.max_streams = 3
    key0 = wire.transitions_key(RUN, 0)
    for actor in "abc":
        assert ing.handle(key0, _chunk(seq=1, actor=actor))
    assert ing.handle(key0, _chunk(seq=2, actor="a"))  # a is now the most recent
    assert ing.handle(key0, _chunk(seq=1, actor="d"))  # b goes
    assert list(ing.last_seq) == [("c", 0), ("a", 0), ("d", 0)]
    assert not ing.handle(key0, _chunk(seq=2, actor="a"))  # a's duplicate is still seen
    assert ing.handle(key0, _chunk(seq=1, actor="b"))  # b starts afresh (c goes)
    assert list(ing.last_seq) == [("a", 0), ("d", 0), ("b", 0)]
    restored, _ = _ingest()
    restored.load_state_dict(ing.state_dict())
    assert list(restored.last_seq.items()) == list(ing.last_seq.items())  # order kept
    smaller, _ = _ingest()
    smaller.max_streams = 2  # e.g. a checkpoint from before the bound: trimmed on load
    smaller.load_state_dict(ing.state_dict())
    assert list(smaller.last_seq) == [("d", 0), ("b", 0)]
    assert replay.size.tolist() == [30, 0] and ing.rejected == {"duplicate": 1}


def test_ingest_acks_each_stream_heard_lately_up_to_its_last_chunk_counted_or_refused(monkeypatch):
    """What control acks: per (actor, task) the last seq counted, or refused since (a refused
    chunk never counts: its actor may step it again), with the sending process's epoch, for
    the streams heard in the last ACK_WINDOW_S; none at all once more than MAX_ACKS were
    (actors then time their chunks)."""
    from services.learner import acks as acks_mod

    now = [100.0]
    monkeypatch.setattr(acks_mod.time, "monotonic", lambda: now[0])
    ing, _ = _ingest()
    key0, key1 = wire.transitions_key(RUN, 0), wire.transitions_key(RUN, 1)
    assert ing.acks.snapshot() == {}
    assert ing.handle(key0, _chunk(seq=0, epoch=5)) and ing.handle(key0, _chunk(seq=1, epoch=5))
    assert ing.handle(key1, _chunk(task=1, seq=4, actor="b"))
    assert not ing.handle(key0, _chunk(seq=1, epoch=5))  # a duplicate moves nothing
    assert ing.acks.snapshot() == {"x": {0: (1, 5)}, "b": {1: (4, 0)}}
    nan = np.full((5, 3), np.nan, np.float32)
    assert not ing.handle(key0, _chunk(seq=2, obs=nan, epoch=5))
    assert not ing.handle(key0, _chunk(seq=3, obs=nan, epoch=6))  # a stray process's: no ack
    assert not ing.handle(key0, _chunk(seq=2 + ingest_mod_gap(), epoch=5))  # a bad seq: no ack
    assert not ing.handle(wire.transitions_key(RUN, 5), _chunk(task=5, seq=9))  # no such task
    assert ing.acks.snapshot() == {"x": {0: (2, 5)}, "b": {1: (4, 0)}}  # past the refused NaN
    assert ing.received.tolist() == [10, 5]
    now[0] += acks_mod.ACK_WINDOW_S - 1
    assert ing.handle(key1, _chunk(task=1, seq=5, actor="b"))
    assert ing.handle(key0, _chunk(task=0, seq=0, actor="b"))
    now[0] += 2  # x heard 11 s ago, b 2 s ago
    assert ing.acks.snapshot() == {"b": {1: (5, 0), 0: (0, 0)}}
    assert ing.handle(key1, _chunk(task=1, seq=0, actor="b", epoch=9))  # b restarted
    assert ing.acks.snapshot() == {"b": {1: (0, 9), 0: (0, 0)}}
    monkeypatch.setattr(acks_mod, "MAX_ACKS", 2)
    assert ing.handle(key0, _chunk(seq=7, actor="c"))  # three streams heard: too many to ack
    assert ing.acks.snapshot() is None
    now[0] += acks_mod.ACK_WINDOW_S + 1  # until the window holds two again
    assert ing.handle(key0, _chunk(seq=8, actor="c")) and ing.acks.snapshot() == {"c": {0: (8, 0)}}
    resumed, _ = _ingest()
    resumed.load_state_dict(ing.state_dict())
    assert resumed.acks.snapshot() == {}  # acks are of this learner's life: nothing it has not counted


def test_a_chunk_of_another_epoch_starts_its_stream_afresh():
    """A process restarted under its id whose seq 0 was lost: its seqs 1-40 lay at or below
    the predecessor's last (40) and were all refused as duplicates (2,000 rows at chunks of 50).
    A chunk of another epoch than the stream's last counted one now starts it afresh; a late
    chunk of the predecessor's is taken too (it never counted). Epoch 0 (a client that sends
    none) keeps the seq rules."""
    ing, _ = _ingest()
    key0 = wire.transitions_key(RUN, 0)
    assert all(ing.handle(key0, _chunk(seq=s, epoch=5)) for s in range(41))
    assert all(ing.handle(key0, _chunk(seq=s, epoch=9)) for s in range(1, 41))  # its 0 was lost
    assert ing.handle(key0, _chunk(seq=41, epoch=5))  # the predecessor's late last chunk
    assert ing.acks.snapshot() == {"x": {0: (41, 5)}}
    assert ing.handle(key0, _chunk(seq=41, epoch=9))
    assert not ing.handle(key0, _chunk(seq=41, epoch=9))  # within an epoch, repeats are repeats
    assert not ing.handle(key0, _chunk(seq=3, epoch=0))  # no epoch: the seq rules
    assert ing.rejected == {"duplicate": 2} and ing.received.tolist() == [5 * 83, 0]


def test_a_refusal_replaces_an_expired_ack_of_another_epoch(monkeypatch):
    from services.learner import acks as acks_mod

    now = [100.0]
    monkeypatch.setattr(acks_mod.time, "monotonic", lambda: now[0])
    book = acks_mod.AckBook()
    book.counted(("a", 0), 40, 5)
    book.refused(("a", 0), 3, 9)  # another process's, while the entry is live: moves nothing
    assert book.snapshot() == {"a": {0: (40, 5)}}
    now[0] += acks_mod.ACK_WINDOW_S + 1
    book.refused(("a", 0), 3, 9)
    assert book.snapshot() == {"a": {0: (3, 9)}} and book.epoch_of(("a", 0)) == 9


def ingest_mod_gap() -> int:
    from services.learner.ingest import MAX_SEQ_GAP

    return MAX_SEQ_GAP


def _gauge(learner, name):
    return learner.metrics.registry.get_sample_value(name)


def _learner_and_actor(tmp_path, slots=2, **learner):
    """A small reach-v3 learner and one actor, wired over one in-process bus."""
    net = LocalNetwork()
    learner = {"checkpoint_minutes": 0, **learner}
    cfg = LearnerConfig(run=RUN, suite="custom", tasks=("reach-v3",), hidden=16, depth=1,
                        batch_per_task=8, warmup_steps=30, lead_steps=10, param_period=2,
                        metrics_port=0, runs_dir=str(tmp_path), **learner)
    service = LearnerService(cfg, LocalBus(net))
    service.wire_up()
    actor = ActorService(ActorConfig(run=RUN, slots=slots, chunk_size=5), LocalBus(net))
    actor.wire_up()
    return service, actor


def test_learner_and_actor_over_the_in_process_bus(tmp_path):
    from mintrl.bus import LocalBus

    learner, actor = _learner_and_actor(tmp_path)
    controls, rows = [], {}  # the actor's chunks: seq -> rows
    listener = LocalBus(learner.bus.network)
    listener.subscribe(wire.control_key(RUN), lambda k, b: controls.append(wire.decode_control(b)))
    listener.subscribe(wire.transitions_wildcard(RUN), lambda k, b: rows.__setitem__(
        *(lambda m: (m.seq, m.n))(wire.decode_transitions(b, key_task=0, num_tasks=1, obs_dim=39,
                                                          act_dim=4))))
    with running(learner, actor):
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and learner.state.updates < 40:
            time.sleep(0.1)
        assert learner.state.updates >= 40
        assert [h.name for h in actor.loop.hosted] == ["reach-v3"]
        assert actor.params.version > 0
        assert learner.ingest.rejected == {}
        assert _gauge(learner, "mintrl_learner_update_compiled") == 0  # auto, hidden 16: eager
        assert learner.state.phases is not None and not learner.state.phases.compiled
    # control acks the actor's chunks, each acked one already in that message's received
    acked = [(c.acks[actor.ident][0][0], c.received[0]) for c in list(controls)
             if c.acks and actor.ident in c.acks]
    assert {c.acks[actor.ident][0][1] for c in list(controls) if c.acks and actor.ident in c.acks} \
        == {actor.loop.epoch}
    assert len(acked) >= 5 and len({seq for seq, _ in acked}) >= 3
    assert all(sum(n for s, n in rows.items() if s <= seq) <= received for seq, received in acked)
    from mintrl import checkpoint  # closing saved the final state

    saved = checkpoint.load(checkpoint.latest(tmp_path / RUN / "checkpoints"), restore_rng=False)
    assert saved["sac"]["updates"] == learner.state.updates >= 40
    assert saved["ingest"]["received"].tolist() == learner.ingest.received.tolist()


def test_a_stopped_learner_checkpoints_every_transition_it_took(tmp_path):
    """The learner stops while its actor goes on: it holds the actor (allowance = received),
    takes what is still sent, then stops ingest, so the last checkpoint holds everything it
    received (the chunks that came while the checkpoint was written used to be in replay only)."""
    import threading

    from mintrl import checkpoint
    from mintrl.bus import LocalBus

    learner, actor = _learner_and_actor(tmp_path)
    controls = []
    LocalBus(learner.bus.network).subscribe(wire.control_key(RUN), lambda k, b: controls.append(
        wire.decode_control(b)))
    with running(actor):
        thread = threading.Thread(target=learner.run, daemon=True)
        thread.start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and learner.state.updates < 20:
            time.sleep(0.05)
        assert learner.state.updates >= 20
        learner.stop_event.set()
        thread.join(60)
        assert not thread.is_alive()
        received = learner.ingest.received.tolist()
        time.sleep(1.0)  # the actor runs on; nothing more reaches replay
        assert learner.ingest.received.tolist() == received
        saved = checkpoint.load(checkpoint.latest(tmp_path / RUN / "checkpoints"),
                                restore_rng=False)
        assert saved["ingest"]["received"].tolist() == received
        assert saved["replay"]["inserted"].tolist() == received
        last = controls[-1]  # and the last control lets the actors step no further
        assert list(last.allowance) == received == list(last.received)
    learner.close()


def test_a_failing_loop_saves_its_last_good_state_and_still_fails(tmp_path, monkeypatch):
    """An update raises after leaving the state half-changed (a NaN in the actor): the learner
    saves the guard's last good copy, with every transition taken and the update count it had
    reached, marks itself ``failed`` and re-raises (exit 1, and a restart resumes from there)."""
    from mintrl import checkpoint, rundir
    from services.learner import service as service_mod

    learner, actor = _learner_and_actor(tmp_path)
    real, calls = service_mod.update_on_device, []

    def failing(state, batch):
        calls.append(1)
        if len(calls) == 25:
            with torch.no_grad():
                next(state.nets.actor.parameters()).fill_(float("nan"))
            raise RuntimeError("an update failed")
        return real(state, batch)

    monkeypatch.setattr(service_mod, "update_on_device", failing)
    errors = []

    def run():
        try:
            learner.run()
        except RuntimeError as e:
            errors.append(e)

    with running(actor):
        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        thread.join(90)
        assert not thread.is_alive()
    learner.close()
    assert [str(e) for e in errors] == ["an update failed"]
    assert rundir.learner_state(tmp_path / RUN) == "failed"
    saved = checkpoint.load(checkpoint.latest(tmp_path / RUN / "checkpoints"), restore_rng=False)
    assert saved["sac"]["updates"] == learner.state.updates == 24
    actor_tensors = [v for k, v in saved["sac"]["nets"].items() if k.startswith("actor.")]
    assert actor_tensors and all(bool(torch.isfinite(t).all()) for t in actor_tensors)
    assert saved["replay"]["inserted"].tolist() == learner.ingest.received.tolist()


def test_control_goes_on_while_a_checkpoint_is_written(tmp_path, monkeypatch):
    """A checkpoint of a full replay takes seconds; actors stop stepping when their control is
    3 s old. The learner's loop keeps control going out while it writes a periodic one."""
    import threading

    from mintrl import checkpoint
    from mintrl.bus import LocalBus

    learner, _actor = _learner_and_actor(tmp_path, checkpoint_minutes=0.01)  # every 0.6 s
    seen = []
    handle = LocalBus(learner.bus.network).subscribe(wire.control_key(RUN),
                                                    lambda k, b: seen.append(time.monotonic()))
    real, saves = checkpoint.save, []

    def slow_save(*a, **k):
        t0 = time.monotonic()
        time.sleep(3.0)  # CONTROL_STALE_S: without the repeat, actors would stop
        saves.append((t0, time.monotonic()))
        return real(*a, **k)

    monkeypatch.setattr(checkpoint, "save", slow_save)
    thread = threading.Thread(target=learner.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not saves and time.monotonic() < deadline:
        time.sleep(0.05)
    learner.stop_event.set()
    thread.join(30)
    handle.close()
    learner.close()
    assert saves, "no periodic checkpoint"
    t0, t1 = saves[0]
    during = [t for t in seen if t0 <= t <= t1]
    gaps = [b - a for a, b in zip([t0, *during], [*during, t1], strict=True)]
    # every control period (0.1 s) on a quiet machine; half the actors' staleness at worst
    assert len(during) >= 4 and max(gaps) < 1.5, gaps


def test_an_assignment_the_actor_cannot_build_keeps_its_tasks(tmp_path, monkeypatch, caplog):
    """A task or seed this actor cannot build envs for (another Meta-World version, a seed out
    of range) is logged; the actor keeps hosting and stepping what it had."""
    from services.actor import service as actor_service
    from services.actor.loop import HostedTask

    learner, actor = _learner_and_actor(tmp_path, slots=1)
    actor.ask()
    assert [h.name for h in actor.loop.hosted] == ["reach-v3"]
    hosted, assign = list(actor.loop.hosted), actor.assign

    def cannot(*a, **k):
        raise ValueError("seed must be in [0, 2**32)")

    class Other:  # a task the reply does not name: it would be closed once reach-v3 is built
        closed = False

        def reset(self):
            return np.zeros(39, np.float32)

        def close(self):
            Other.closed = True

    monkeypatch.setattr(actor_service, "make_task_env", cannot)
    other = HostedTask(7, "other-v3", Other())
    actor.loop.hosted = [other]
    actor.ask()  # reach-v3 cannot be built: task 7 stays, its env open
    assert actor.loop.hosted == [other] and not Other.closed and actor.assign is assign
    assert "cannot host the assigned tasks (ValueError: seed must be in" in caplog.text
    actor.loop.hosted = hosted
    for h in hosted:
        h.env.close()
    learner.close()
    actor.close()


@pytest.mark.slow
def test_learner_runs_its_update_compiled_when_asked(tmp_path):
    torch._dynamo.reset()
    learner, actor = _learner_and_actor(tmp_path, slots=1, compile="on")
    with running(learner, actor):
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and learner.state.updates < 20:
            time.sleep(0.1)
        assert learner.state.updates >= 20
        assert actor.params.version > 0
    assert learner.state.phases.compiled, learner.state.phases.errors()
    assert _gauge(learner, "mintrl_learner_update_compiled") == 1
    assert (_gauge(learner, "mintrl_learner_compile_seconds")
            == learner.state.phases.compile_seconds > 0)
    assert learner.state.phases.logged == (True, learner.state.phases.compiles)  # and it was logged


def _learner_with_data(tmp_path, net, run=RUN):
    cfg = LearnerConfig(run=run, suite="custom", tasks=("reach-v3",), hidden=16, depth=1,
                        batch_per_task=8, warmup_steps=10, param_period=2, metrics_port=0,
                        runs_dir=str(tmp_path), checkpoint_minutes=0)
    learner = LearnerService(cfg, LocalBus(net))
    learner.wire_up()
    rng, n = np.random.default_rng(0), 40
    learner.ingest.handle(wire.transitions_key(run, 0), wire.Transitions(
        run=run, actor="a", task=0, seq=0, policy_version=0,
        obs=rng.standard_normal((n, 39)).astype(np.float32),
        action=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        reward=rng.standard_normal(n).astype(np.float32),
        next_obs=rng.standard_normal((n, 39)).astype(np.float32),
        terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
        success=np.zeros(n, bool)).encode())
    return learner


def test_step_feeds_the_thread_tuner_and_exports_its_thread_count(tmp_path):
    from mintrl.sac.threads import ThreadTuner

    learner = _learner_with_data(tmp_path, LocalNetwork())
    calls: list[int] = []
    learner.tuner = ThreadTuner(candidates=(1, 2), period=4, probe=2, set_threads=calls.append)
    try:
        for _ in range(8):
            assert learner.step()
        assert learner.tuner.history, "a probe finished: 1 and 2 threads were each timed"
        assert set(learner.tuner.history[0][1]) == {1, 2}
        assert calls[:3] == [2, 1, 2] and learner.metrics.threads._value.get() == learner.tuner.threads
    finally:
        learner.close()


def test_params_are_encoded_and_put_off_the_update_thread(tmp_path):
    net = LocalNetwork()
    learner = _learner_with_data(tmp_path, net)
    got: list[wire.Params] = []
    watcher = LocalBus(net)
    watcher.subscribe(wire.params_key(RUN), lambda _k, p: got.append(wire.decode_params(p)))
    update_thread = threading.get_ident()
    put_threads = set()
    put = learner.publisher._put

    def slow_put(payload: bytes) -> None:
        put_threads.add(threading.get_ident())
        time.sleep(0.2)
        put(payload)

    learner.publisher._put = slow_put
    try:
        for _ in range(6):  # 3 publishes, latest wins while one is being put
            assert learner.step()
        assert learner.publisher.flush(10)
        assert update_thread not in put_threads
        assert got[-1].version == learner.state.updates == learner.version
        assert learner.metrics.params_version._value.get() == learner.state.updates
        n = len(got)
        learner.publish_params()  # no new update: the cached bytes again (late joiners)
        assert learner.publisher.flush(10)
        assert len(got) == n + 1 and got[-1].version == learner.version
        assert learner.step() and learner.step()
    finally:
        learner.close()  # drains: the last publish goes out before the bus closes
        watcher.close()
    assert got[-1].version == learner.state.updates


def test_params_publisher_latest_wins_and_close_drains():
    from services.learner.publisher import ParamsPublisher

    gate, putting, sent, versions = threading.Event(), threading.Event(), [], []

    def put(payload: bytes) -> None:
        putting.set()
        gate.wait(10)
        sent.append(wire.decode_params(payload).version)

    pub = ParamsPublisher(put, on_sent=versions.append)
    msg = {v: wire.Params(run=RUN, version=v, net={"kind": "x"}, tensors={}) for v in (1, 2, 3)}
    pub.resend()  # nothing sent yet: nothing to re-send
    pub.submit(msg[1])
    assert putting.wait(10)  # 1 is being put (blocked), 2 waits, 3 replaces it
    pub.submit(msg[2])
    pub.submit(msg[3])
    assert not pub.flush(0.05)
    gate.set()
    pub.close(timeout=5)
    assert sent == [1, 3] and versions == [1, 3] and pub.version == 3
    assert not pub._thread.is_alive()


def test_a_restored_learner_keeps_no_mapping_of_its_checkpoint(tmp_path):
    """The checkpoint is read mapped (the replay's rows go straight from the file's pages into
    replay), and nothing of it stays mapped: the optimisers keep the moments they are given, and
    a kept mapping would hold a pruned checkpoint's disk space for the rest of the run."""
    import gc

    from tests.helpers import random_transitions, small_learner

    learner = small_learner(tmp_path, RUN)
    for task in (0, 1):
        assert learner.ingest.handle(wire.transitions_key(RUN, task),
                                     random_transitions(RUN, task, 0))
    for _ in range(3):
        assert learner.step()
    path = learner.save_checkpoint()
    moments = learner.state.critic_opt.state_dict()["state"]
    learner.close()

    resumed = small_learner(tmp_path, RUN)
    assert resumed.restore() and resumed.state.updates == 3
    gc.collect()
    with open("/proc/self/maps") as f:
        assert not [line for line in f if path.name in line]
    again = resumed.state.critic_opt.state_dict()["state"]
    assert again.keys() == moments.keys() and again
    for k, saved in moments.items():
        for name, t in saved.items():
            torch.testing.assert_close(again[k][name], t, msg=f"{k} {name}")
    np.testing.assert_array_equal(resumed.replay.data["obs"], learner.replay.data["obs"])
    assert resumed.step()
    resumed.close()


def test_host_memory_counts_the_copy_a_checkpoint_takes(monkeypatch):
    """A checkpoint copies the filled replay under the ingest lock: a replay that fits once
    but not twice would be killed at its first checkpoint after it was half full."""
    from mintrl.replay import ReplaySpec
    from services.learner import settings

    spec = ReplaySpec(num_tasks=10, capacity=100_000, obs_dim=39, act_dim=4)
    replay = 10 * 100_000 * spec.bytes_per_transition()
    monkeypatch.setattr(settings, "available_memory", lambda: int(1.5 * replay))
    with pytest.raises(ValueError, match="a replay and its checkpoint's copy, 0.62 GiB for a "
                                         "replay of 0.31 GiB, does not fit in 90%"):
        settings.check_host_memory(spec)
    settings.check_host_memory(spec, on_device=True)  # only the copy is on the host
    monkeypatch.setattr(settings, "available_memory", lambda: int(2.3 * replay))
    settings.check_host_memory(spec)
    monkeypatch.setattr(settings, "available_memory", lambda: None)  # not readable: no check
    settings.check_host_memory(spec)
