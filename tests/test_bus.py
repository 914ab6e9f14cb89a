"""One behavioural suite for LocalBus and ZenohBus (two sessions in this process, loopback only)."""

from __future__ import annotations

import logging
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from mintrl import wire
from mintrl.bus import (
    Bus,
    BusClosedError,
    BusConfig,
    BusError,
    LocalBus,
    LocalNetwork,
    ZenohBus,
    check_key_expr,
    key_intersects,
)
from tests.procs import free_port

RUN = "bustest"


def wait_for(cond: Callable[[], object], timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def zenoh_pair(mode: str = "client") -> tuple[ZenohBus, ZenohBus, str]:
    """A listening peer (the learner's side) and a ``mode`` session connected to it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = ZenohBus(BusConfig(mode="peer", listen=(endpoint,)))
    b = ZenohBus(BusConfig(mode=mode, connect=(endpoint,)))
    return a, b, endpoint


@pytest.fixture(params=["local", "zenoh", "zenoh_peer"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[Bus, Bus]]:
    """Two buses on one network: ``a`` (the learner's side) and ``b``."""
    if request.param == "local":
        net = LocalNetwork()
        a, b = LocalBus(net), LocalBus(net)
    else:
        a, b, _ = zenoh_pair("client" if request.param == "zenoh" else "peer")
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def connect_pubsub(pub: Callable[[bytes], None], received: list[bytes]) -> None:
    """Put probes until one arrives (zenoh declarations take a moment to propagate)."""
    def arrived() -> bool:
        pub(b"probe")
        return bool(received)
    wait_for(arrived, what="subscription to propagate")
    pub(b"sync")  # one publisher's puts arrive in order: once this is in, every probe is
    wait_for(lambda: bool(received) and received[-1] == b"sync", what="the probes to land")
    received.clear()


def test_pubsub_wildcards_and_order(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    got: list[tuple[str, bytes]] = []
    payloads: list[bytes] = []
    b.subscribe(wire.transitions_wildcard(RUN), lambda k, p: (got.append((k, p)),
                                                              payloads.append(p)))
    pub3 = a.publisher(wire.transitions_key(RUN, 3), block=True)
    connect_pubsub(pub3.put, payloads)
    got.clear()
    pub7 = a.publisher(wire.transitions_key(RUN, 7), block=True)
    a.publisher(wire.params_key(RUN), block=False).put(b"not a transition")
    for i in range(20):
        (pub3 if i % 2 else pub7).put(b"%d" % i)
    wait_for(lambda: len(got) >= 20)
    time.sleep(0.05)
    assert [p for _, p in got] == [b"%d" % i for i in range(20)]
    assert {k for k, _ in got} == {wire.transitions_key(RUN, 3), wire.transitions_key(RUN, 7)}


def test_urgent_publishers_send_at_zenohs_interactive_priority() -> None:
    """The learner's control goes ahead of its params on a link: on a saturated one the small
    control messages queued behind megabytes of params (actors stop on a control 3 s old)."""
    import zenoh

    a, b, _ = zenoh_pair()
    try:
        seen: list[tuple[bytes, object]] = []
        sub = b._session.declare_subscriber(
            f"mintrl/{RUN}/**", lambda s: seen.append((s.payload.to_bytes(), s.priority)))
        urgent = a.publisher(f"mintrl/{RUN}/control", block=False, urgent=True)
        plain = a.publisher(f"mintrl/{RUN}/params", block=False)
        wait_for(lambda: urgent.put(b"u") or any(p == b"u" for p, _ in seen), what="delivery")
        wait_for(lambda: plain.put(b"p") or any(p == b"p" for p, _ in seen), what="delivery")
        got = dict(seen)
        assert got[b"u"] == zenoh.Priority.INTERACTIVE_HIGH and got[b"p"] == zenoh.Priority.DATA
        sub.undeclare()
    finally:
        b.close()
        a.close()


def test_block_publisher_loses_nothing(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    seqs: list[int] = []
    lengths: set[int] = set()

    def slow_consumer(key: str, payload: bytes) -> None:
        if payload == b"probe":
            seqs.append(-1)
            return
        seqs.append(struct.unpack_from("<q", payload)[0])
        lengths.add(len(payload))
        if len(seqs) % 100 == 0:
            time.sleep(0.002)  # a consumer slower than the producer, now and then

    b.subscribe(wire.transitions_key(RUN, 0), slow_consumer)
    pub = a.publisher(wire.transitions_key(RUN, 0), block=True)
    wait_for(lambda: (pub.put(b"probe"), seqs)[1], what="subscription to propagate")
    time.sleep(0.05)
    seqs.clear()
    body = bytes(64 * 1024 - 8)
    for i in range(2000):
        pub.put(struct.pack("<q", i) + body)
    wait_for(lambda: len(seqs) >= 2000, timeout=20, what="2000 messages")
    assert seqs == list(range(2000))
    assert lengths == {64 * 1024}


def test_subscribe_latest_keeps_newest(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    latest = b.subscribe_latest(wire.params_key(RUN))
    assert latest.take() is None
    pub = a.publisher(wire.params_key(RUN), block=False)
    wait_for(lambda: (pub.put(b"probe"), latest.take())[1] is not None, what="route")
    time.sleep(0.05)
    latest.take()
    for i in range(50):
        pub.put(b"%d" % i)
    seen: list[int] = []

    def newest() -> bool:
        value = latest.take()
        if value is not None:
            assert value[0] == wire.params_key(RUN)
            seen.append(int(value[1]))
        return bool(seen) and seen[-1] == 49
    wait_for(newest, what="the newest value")
    assert seen == sorted(seen) and len(seen) < 50  # older values were overwritten
    assert latest.take() is None
    latest.close()


def test_query_round_trip(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    calls: list[tuple[str, bytes]] = []

    def assign(key: str, payload: bytes) -> bytes | None:
        calls.append((key, payload))
        req = wire.decode_assign_request(payload)
        return wire.Assign("MT10", [(0, "reach-v3")] * min(req.slots, 1), 39, 4, 500, 1).encode()

    a.queryable(wire.assign_key(RUN), assign)
    a.queryable(wire.snapshots_wildcard(RUN),
                lambda key, p: (wire.snapshot_key(RUN, 5), b"snap5") if key.endswith("*") else
                (None if key.endswith("/9") else b"snap" + key.rsplit("/", 1)[1].encode()))
    request = wire.AssignRequest("actor-1", 2).encode()
    wait_for(lambda: b.get(wire.assign_key(RUN), request, timeout=1.0), what="queryable")
    replies = b.get(wire.assign_key(RUN), request, timeout=2.0)
    assert len(replies) == 1 and replies[0][0] == wire.assign_key(RUN)
    assert wire.decode_assign(replies[0][1]).tasks == (wire.TaskRef(0, "reach-v3"),)
    assert calls[-1] == (wire.assign_key(RUN), request)
    assert b.get(wire.snapshot_key(RUN, 3), b"", timeout=2.0) == [
        (wire.snapshot_key(RUN, 3), b"snap3")]
    assert b.get(wire.snapshots_wildcard(RUN), b"", timeout=2.0) == [
        (wire.snapshot_key(RUN, 5), b"snap5")]
    t0 = time.monotonic()
    assert b.get(wire.snapshot_key(RUN, 9), b"", timeout=5.0) == []  # handler: no reply
    assert b.get(wire.eval_key(RUN), b"", timeout=5.0) == []  # nobody answers that key
    assert time.monotonic() - t0 < 5.0  # neither waited for its timeout (one would take 5 s)


def test_liveliness(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    early = a.declare_token(wire.alive_key(RUN, "learner", "l1"))
    events: list[tuple[str, bool]] = []
    b.watch_liveliness(wire.alive_wildcard(RUN), lambda k, alive: events.append((k, alive)))
    learner, actor = wire.alive_key(RUN, "learner", "l1"), wire.alive_key(RUN, "actor", "a1")
    wait_for(lambda: (learner, True) in events, what="history of existing tokens")
    token = a.declare_token(actor)
    wait_for(lambda: (actor, True) in events, what="alive")
    token.close()
    wait_for(lambda: (actor, False) in events, what="token closed")
    a.declare_token(wire.alive_key(RUN, "actor", "a2"))
    a.close()  # the whole session goes: every token of it is reported gone
    wait_for(lambda: (learner, False) in events and
             (wire.alive_key(RUN, "actor", "a2"), False) in events, what="session closed")
    early.close()  # closing after the bus is closed is a no-op


def test_callback_errors_are_logged_not_fatal(pair: tuple[Bus, Bus],
                                              caplog: pytest.LogCaptureFixture) -> None:
    a, b = pair
    got: list[bytes] = []

    def flaky(key: str, payload: bytes) -> None:
        if payload == b"boom":
            raise RuntimeError("callback failure")
        got.append(payload)

    b.subscribe(wire.control_key(RUN), flaky)
    b.queryable(wire.assign_key(RUN), lambda k, p: 1 / 0)
    b.queryable(wire.eval_key(RUN), lambda k, p: 5)  # not bytes: logged, no reply
    pub = a.publisher(wire.control_key(RUN), block=True)
    connect_pubsub(pub.put, got)
    with caplog.at_level(logging.ERROR, logger="mintrl.bus"):
        pub.put(b"boom")
        pub.put(b"after")
        wait_for(lambda: got == [b"after"])
        assert a.get(wire.assign_key(RUN), b"", timeout=2.0) == []
        assert a.get(wire.eval_key(RUN), b"", timeout=2.0) == []
    assert "callback failure" in caplog.text and "ZeroDivisionError" in caplog.text
    assert "returned int" in caplog.text
    with pytest.raises(ValueError):
        a.subscribe("mintrl//bad", flaky)
    with pytest.raises(ValueError):
        a.publisher(wire.transitions_wildcard(RUN), block=True)


def test_closed_bus_refuses_work(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    pub = a.publisher(wire.params_key(RUN), block=False)
    latest = a.subscribe_latest(wire.params_key(RUN))
    with a:
        pass  # the context manager closes
    a.close()  # idempotent
    assert latest.take() is None
    latest.close()
    with pytest.raises(BusClosedError):
        pub.put(b"x")
    with pytest.raises(BusClosedError):
        a.subscribe(wire.params_key(RUN), lambda k, p: None)


# ---------------------------------------------------------------------------- specific to one

def test_local_key_expressions() -> None:
    assert key_intersects("a/b/*", "a/b/c") and not key_intersects("a/b/*", "a/b/c/d")
    assert key_intersects("a/**", "a") and key_intersects("a/**", "a/b/c")
    assert key_intersects("**", "x/y") and key_intersects("a/*/c", "a/**")
    assert not key_intersects("a/*", "b/*") and not key_intersects("a/b", "a/c")
    for bad in ["", "a//b", "/a", "a/", "a/b*", "a/**/**", "a/#", "a?b", "a/$*"]:
        with pytest.raises(ValueError):
            check_key_expr(bad)
    with pytest.raises(ValueError):
        LocalBus(LocalNetwork()).publisher("a/*", block=True)


def test_local_close_reports_tokens_gone_once() -> None:
    net = LocalNetwork()
    a, b, c = LocalBus(net), LocalBus(net), LocalBus(net)
    events: list[tuple[str, bool]] = []
    c.watch_liveliness("x/**", lambda k, alive: events.append((k, alive)))
    a.declare_token("x/1")
    b.declare_token("x/1")  # a second token on the same key: still one "alive"
    a.close()
    assert events == [("x/1", True)]
    b.close()
    assert events == [("x/1", True), ("x/1", False)]


def test_zenoh_config_and_errors() -> None:
    with pytest.raises(ValueError):
        BusConfig(mode="broker")
    with pytest.raises(ValueError):
        BusConfig(listen="tcp/127.0.0.1:1")  # type: ignore[arg-type]
    with pytest.raises(BusError):  # a client with nobody to connect to fails at once
        ZenohBus(BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",)))


def _non_daemon_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate()
            if not t.daemon and t is not threading.main_thread()]


def test_zenoh_close_leaves_no_threads() -> None:
    before = set(_non_daemon_threads())
    a, b, _ = zenoh_pair()
    b.subscribe("x/**", lambda k, p: None)
    b.watch_liveliness("x/**", lambda k, alive: None)
    a.queryable("x/q", lambda k, p: b"")
    a.declare_token("x/t")
    a.close()
    b.close()
    wait_for(lambda: not set(_non_daemon_threads()) - before, what="callback threads to end")


CHILD_CLOSE = """
import sys
from mintrl.bus import BusConfig, ZenohBus
a = ZenohBus(BusConfig(listen=(sys.argv[1],)))
b = ZenohBus(BusConfig(mode="client", connect=(sys.argv[1],)))
b.subscribe("x/**", lambda k, p: None)
b.watch_liveliness("x/**", lambda k, alive: None)
a.queryable("x/q", lambda k, p: b"")
a.declare_token("x/t")
a.publisher("x/p", block=True).put(b"hi")
b.close()
a.close()
print("closed")
"""


def test_zenoh_process_exits_after_close() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = subprocess.run([sys.executable, "-c", CHILD_CLOSE, endpoint], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0 and "closed" in out.stdout, out.stderr


CHILD_ACTOR = """
import sys, numpy as np
from mintrl import wire
from mintrl.bus import BusConfig, ZenohBus
endpoint, run, chunks = sys.argv[1], sys.argv[2], int(sys.argv[3])
with ZenohBus(BusConfig(mode="client", connect=(endpoint,))) as bus:
    bus.declare_token(wire.alive_key(run, "actor", "child"))
    request = wire.AssignRequest("child", 1).encode()
    replies = bus.get(wire.assign_key(run), request, timeout=5.0)
    task = wire.decode_assign(replies[0][1]).tasks[0].task
    pub = bus.publisher(wire.transitions_key(run, task), block=True)
    n, z = 200, np.zeros((200, 39), np.float32)
    for seq in range(chunks):
        pub.put(wire.Transitions(run, "child", task, seq, 0, z, np.zeros((n, 4)), np.zeros(n),
                                 z, np.zeros(n, bool), np.zeros(n, bool),
                                 np.zeros(n, bool)).encode())
print("sent")
"""


@pytest.mark.slow
def test_zenoh_subprocess_actor_loses_nothing() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    chunks, seqs = 1000, []
    with ZenohBus(BusConfig(listen=(endpoint,))) as learner:
        def ingest(key: str, payload: bytes) -> None:
            task = wire.parse_transitions_key(RUN, key)
            t = wire.decode_transitions(payload, key_task=task, num_tasks=10, obs_dim=39,
                                        act_dim=4, run=RUN)
            seqs.append(t.seq)
            np.asarray(t.obs).copy()  # what ingest does with the read-only view
        learner.subscribe(wire.transitions_wildcard(RUN), ingest)
        learner.queryable(wire.assign_key(RUN), lambda k, p: wire.Assign(
            "MT10", [(6, "push-v3")], 39, 4, 500, 0).encode())
        out = subprocess.run([sys.executable, "-c", textwrap.dedent(CHILD_ACTOR), endpoint, RUN,
                              str(chunks)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        wait_for(lambda: len(seqs) >= chunks, timeout=20, what="every chunk")
    assert seqs == list(range(chunks))
