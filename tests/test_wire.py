"""Protocol v1: key expressions, round trips, and one test per rejection reason."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mintrl import wire
from mintrl.wire import WireError
from tests.helpers import msgpack_objects

RUN, N, OBS, ACT, TASKS = "run_1", 5, 3, 2, 4
KW: dict[str, Any] = {"key_task": 1, "num_tasks": TASKS, "obs_dim": OBS, "act_dim": ACT}


def make_transitions(n: int = N, goal: bool = False, task: int = 1) -> wire.Transitions:
    rng = np.random.default_rng(n)
    return wire.Transitions(
        run=RUN, actor="actor-7.host", task=task, seq=41, policy_version=3,
        obs=rng.standard_normal((n, OBS)), action=rng.uniform(-1, 1, (n, ACT)),
        reward=rng.standard_normal(n), next_obs=rng.standard_normal((n, OBS)),
        terminated=np.zeros(n, bool), truncated=np.arange(n) == n - 1,
        success=rng.random(n) < 0.5, goal=rng.standard_normal((n, 3)) if goal else None)


def body() -> dict[str, Any]:
    """A valid transitions map to break in one place."""
    return msgpack.unpackb(make_transitions().encode())


def pack(m: Any) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def reject(payload: bytes, reason: str, **overrides: Any) -> WireError:
    with pytest.raises(WireError) as info:
        wire.decode_transitions(payload, **{**KW, **overrides})
    assert info.value.reason == reason, info.value
    return info.value


# ---------------------------------------------------------------------------- keys

def test_keys() -> None:
    assert wire.run_prefix(RUN) == "mintrl/run_1"
    assert wire.transitions_key(RUN, 3) == "mintrl/run_1/transitions/3"
    assert wire.transitions_wildcard(RUN) == "mintrl/run_1/transitions/*"
    assert wire.params_key(RUN) == "mintrl/run_1/params"
    assert wire.control_key(RUN) == "mintrl/run_1/control"
    assert wire.eval_key(RUN) == "mintrl/run_1/eval"
    assert wire.assign_key(RUN) == "mintrl/run_1/assign"
    assert wire.snapshot_key(RUN, 12) == "mintrl/run_1/snapshots/12"
    assert wire.snapshots_wildcard(RUN) == "mintrl/run_1/snapshots/*"
    assert wire.alive_key(RUN, "actor", "a-1") == "mintrl/run_1/alive/actor/a-1"
    assert wire.alive_wildcard(RUN) == "mintrl/run_1/alive/**"
    assert wire.alive_wildcard(RUN, "actor") == "mintrl/run_1/alive/actor/*"
    assert wire.parse_transitions_key(RUN, wire.transitions_key(RUN, 17)) == 17
    assert wire.parse_snapshot_key(RUN, wire.snapshot_key(RUN, 0)) == 0
    assert wire.parse_alive_key(RUN, wire.alive_key(RUN, "learner", "h.1")) == ("learner", "h.1")


@pytest.mark.parametrize("run", ["", "a/b", "x" * 65, "a*", "ü", "a b", None])
def test_bad_run_names(run: Any) -> None:
    with pytest.raises(ValueError, match="run name"):
        wire.params_key(run)


@pytest.mark.parametrize("key", [
    "mintrl/run_1/transitions/", "mintrl/run_1/transitions/x", "mintrl/run_1/transitions/01",
    "mintrl/run_1/transitions/1/2", "mintrl/other/transitions/1", "mintrl/run_1/params", "",
])
def test_bad_transitions_keys(key: str) -> None:
    with pytest.raises(WireError) as info:
        wire.parse_transitions_key(RUN, key)
    assert info.value.reason == "key_mismatch"


def test_bad_keys_arguments() -> None:
    with pytest.raises(ValueError):
        wire.transitions_key(RUN, -1)
    with pytest.raises(ValueError):
        wire.alive_key(RUN, "actor", "a/b")
    with pytest.raises(WireError):
        wire.parse_alive_key(RUN, "mintrl/run_1/alive/actor")


# ---------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("goal", [False, True])
def test_transitions_round_trip(goal: bool) -> None:
    t = make_transitions(goal=goal)
    d = wire.decode_transitions(t.encode(), **KW, goal_dim=3 if goal else None, run=RUN)
    assert (d.run, d.actor, d.task, d.seq, d.policy_version, d.n) == (RUN, t.actor, 1, 41, 3, N)
    for name in wire.Transitions.ARRAYS:
        if getattr(t, name) is None:
            assert getattr(d, name) is None
            continue
        got = getattr(d, name)
        assert got.dtype == (np.bool_ if name in ("terminated", "truncated", "success")
                             else np.float32)
        np.testing.assert_array_equal(got, np.asarray(getattr(t, name)).astype(got.dtype))
        assert not got.flags.writeable  # views over the payload: ingest copies


def test_params_round_trip() -> None:
    tensors = {"layers.0.weight": np.arange(6, dtype=np.float32).reshape(2, 3),
               "steps": np.array([1, 2], np.int64), "mask": np.array([[True]]),
               "scalar": np.float32(2.5), "empty": np.zeros((0, 4), np.float32)}
    net = {"kind": "mint", "in_dim": 39, "out_dim": 8, "num_tasks": 10, "hidden": 160,
           "depth": 3, "act_dim": 4, "log_std_min": -20.0, "log_std_max": 2.0}
    p = wire.decode_params(wire.Params(RUN, 9, net, tensors, env_steps=1234).encode(), run=RUN)
    assert (p.run, p.version, p.net, p.env_steps) == (RUN, 9, net, 1234)
    assert set(p.tensors) == set(tensors)
    for name, value in tensors.items():
        np.testing.assert_array_equal(p.tensors[name], value)
        assert p.tensors[name].shape == np.shape(value)
    assert p.tensors["steps"].dtype == np.int64


def test_small_messages_round_trip() -> None:
    c = wire.Control(RUN, "run", [10, 20, 0, 5], version=3, updates=400)
    assert wire.decode_control(c.encode(), num_tasks=4, run=RUN) == c
    assert c.allowance == (10, 20, 0, 5)
    c2 = wire.Control(RUN, "stop", (1, 2), received=[1, 1], warmup=100)
    assert wire.decode_control(c2.encode()) == c2
    e = wire.Eval(RUN, 5, 12_000, 50, {"reach-v3": 0.5}, {"reach-v3": -3.25}, 0.5, 1.7e9,
                  extras={"eval_seconds": 12.5})
    assert wire.decode_eval(e.encode(), run=RUN) == e
    assert wire.Eval.from_dict(e.to_dict()) == e
    r = wire.AssignRequest("actor-1", 3)
    assert wire.decode_assign_request(r.encode()) == r
    r2 = wire.AssignRequest("actor-1", 3, current=[2, 0])
    assert wire.decode_assign_request(r2.encode()).current == (2, 0)
    assert r2.metrics == "" and b"metrics" not in r2.encode()  # optional: absent when none
    for where in ("10.0.0.7:7462", "actor-host.example:9200", "[fd00::7]:7462"):
        r3 = wire.AssignRequest("actor-1", 3, metrics=where)
        assert wire.decode_assign_request(r3.encode()) == r3
    a = wire.Assign("MT10", [{"task": 0, "name": "reach-v3"}, (4, "push-v3")], 39, 4, 500, 7)
    assert a.tasks[1] == wire.TaskRef(4, "push-v3")
    assert wire.decode_assign(a.encode()) == a
    empty = wire.Assign("MT10", [], 39, 4, 500, 7, reason="no free task", goal_dim=3)
    assert wire.decode_assign(empty.encode()) == empty


@pytest.mark.parametrize("bad", ["10.0.0.7", "h:0", "h:65536", "-h:1", "a b:1", "h:1/x", 7462,
                                 "x" * 300 + ":1", "[::::]:1", "[..]:1", "[1.2.3.4:99]:80",
                                 "999.1.1.1:80", "a..b:80", "[fe80::1%eth0]:80"])
def test_assign_request_metrics_must_be_host_and_port(bad):
    """Dropped (never a target handed to Prometheus) and said why, the rest of the request
    kept: the learner counts it and still assigns tasks."""
    payload = pack({"v": 1, "kind": "assign_request", "actor": "a", "slots": 1, "metrics": bad})
    req = wire.decode_assign_request(payload)
    assert (req.actor, req.slots, req.metrics) == ("a", 1, "")
    assert req.metrics_error.startswith("metrics=")
    if isinstance(bad, str):
        with pytest.raises(ValueError, match="is not HOST:PORT"):
            wire.AssignRequest("a", 1, metrics=bad).encode()


def test_encode_rejects_inconsistent_chunks() -> None:
    t = make_transitions()
    with pytest.raises(ValueError):
        dataclasses.replace(t, reward=np.zeros(N + 1)).encode()
    with pytest.raises(ValueError):
        dataclasses.replace(t, run="bad/run").encode()
    with pytest.raises(ValueError):
        wire.Control(RUN, "pause", [1]).encode()


def _vectors() -> dict[str, bytes]:
    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    blocks = re.findall(r"<!-- vector: (\w+) -->\n```\n(.*?)```", text, re.S)
    return {name: bytes.fromhex(hexdump) for name, hexdump in blocks}


def test_protocol_doc_test_vectors() -> None:
    vectors = _vectors()
    control = wire.Control("demo", "run", [1000, 0], version=3, updates=250)
    assert vectors["control"] == control.encode()
    assert wire.decode_control(vectors["control"]) == control
    t = wire.decode_transitions(vectors["transitions"], key_task=1, num_tasks=2, obs_dim=2,
                                act_dim=1)
    assert (t.run, t.actor, t.task, t.seq, t.policy_version) == ("demo", "a1", 1, 0, 3)
    assert t.obs.tolist() == [[0.5, -1.0]] and t.next_obs.tolist() == [[0.75, -1.0]]
    assert (t.action.tolist(), t.reward.tolist()) == ([[0.25]], [1.5])
    assert (t.terminated.tolist(), t.truncated.tolist(), t.success.tolist()) == (
        [False], [False], [True])
    assert dataclasses.replace(t).encode() == vectors["transitions"]
    assert msgpack.unpackb(msgpack.packb(wire.encode_array(np.array([[1.0, -2.5]], np.float32)))
                           )["data"] == bytes.fromhex("0000803f000020c0")


# ---------------------------------------------------------------------------- rejections

def test_garbage_bytes() -> None:
    reject(b"\xc1\xff\x00garbage", "decode")
    reject(pack([1, 2, 3]), "decode")
    reject(b"", "decode")


@pytest.mark.parametrize("data", [b"", b"x", b"0123456789abcdef"])
def test_extension_types_are_refused_even_empty(data: bytes) -> None:
    # an unknown field holding an extension value: ext 8 with an empty body passed max_ext_len=0
    reject(pack({**body(), "x": msgpack.ExtType(5, data)}), "decode")
    reject(pack({**body(), "x": [1, msgpack.ExtType(7, data)]}), "decode")


def test_wrong_version_and_kind() -> None:
    reject(pack({**body(), "v": 2}), "version")
    reject(pack({**body(), "v": True}), "version")
    reject(pack({k: v for k, v in body().items() if k != "v"}), "version")
    reject(pack({**body(), "kind": "params"}), "kind")


@pytest.mark.parametrize("name", ["run", "actor", "task", "seq", "policy_version", "obs",
                                  "action", "reward", "next_obs", "terminated", "truncated",
                                  "success"])
def test_missing_field(name: str) -> None:
    m = body()
    del m[name]
    reject(pack(m), "field")


@pytest.mark.parametrize("name,value", [("seq", -1), ("seq", 1.0), ("policy_version", "3"),
                                        ("actor", 5), ("actor", "a/b"), ("run", "x y"),
                                        ("task", True), ("obs", b"raw")])
def test_wrong_typed_field(name: str, value: Any) -> None:
    reject(pack({**body(), name: value}), "field")


def test_wrong_dtype() -> None:
    m = body()
    m["reward"]["dtype"] = "float64"
    reject(pack(m), "dtype")
    m = body()
    m["terminated"]["data"] = b"\x02" * N  # a bool byte that is neither 0 nor 1
    reject(pack(m), "dtype")


def test_wrong_shape() -> None:
    m = body()
    m["action"]["shape"] = [N, ACT + 1]
    reject(pack(m), "shape")
    reject(make_transitions().encode(), "shape", obs_dim=OBS + 1)
    m = body()
    m["obs"]["data"] = m["obs"]["data"][:-4]  # shape right, data short
    reject(pack(m), "shape")


def test_inconsistent_n() -> None:
    m = body()
    m["reward"] = wire.encode_array(np.zeros(N - 1, np.float32))
    reject(pack(m), "shape")


def test_zero_and_too_many_rows() -> None:
    m = body()
    m["obs"] = wire.encode_array(np.zeros((0, OBS), np.float32))
    reject(pack(m), "shape")
    with pytest.raises(ValueError):
        make_transitions(n=wire.MAX_CHUNK + 1).encode()
    m = body()
    m["obs"]["shape"] = [wire.MAX_CHUNK + 1, OBS]
    reject(pack(m), "too_large")
    make_transitions(n=wire.MAX_CHUNK).encode()  # the limit itself is fine


def test_huge_claimed_shape_is_not_allocated() -> None:
    m = body()
    m["obs"]["shape"] = [10**12, OBS]
    assert reject(pack(m), "too_large")
    m = body()
    m["obs"]["shape"] = [N, 10**12]
    reject(pack(m), "shape")
    spec = {"dtype": "float32", "shape": [10**6, 10**6], "data": b"\0" * 16}
    p = {"v": 1, "kind": "params", "run": RUN, "version": 1, "net": {}, "tensors": {"w": spec}}
    with pytest.raises(WireError) as info:
        wire.decode_params(pack(p))
    assert info.value.reason == "shape"
    # a msgpack header that claims 2**32-1 array elements in 5 bytes
    reject(b"\xdd\xff\xff\xff\xff", "decode")
    reject(b"\xdf\xff\xff\xff\xff", "decode")


def test_payload_over_limit() -> None:
    reject(b"\0" * (wire.MAX_TRANSITIONS_BYTES + 1), "too_large")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", ["obs", "action", "reward", "next_obs"])
def test_nonfinite(name: str, bad: float) -> None:
    t = make_transitions()
    value = np.array(getattr(t, name), np.float32)
    value.flat[-1] = bad
    reject(dataclasses.replace(t, **{name: value}).encode(), "nonfinite")


@pytest.mark.parametrize(("name", "bad"), [("obs", 2e6), ("next_obs", -1e7), ("reward", 3e38),
                                          ("action", 1.0001), ("action", -1e30)])
def test_finite_values_out_of_range(name: str, bad: float) -> None:
    """Finite but out of range: values like these, once stored, made every later update's
    loss overflow (the guard then rolls back every window, for every task)."""
    t = make_transitions()
    value = np.array(getattr(t, name), np.float32)
    value.flat[0] = bad
    reject(dataclasses.replace(t, **{name: value}).encode(), "range")
    value.flat[0] = math.nan  # NaN is still reported as such
    reject(dataclasses.replace(t, **{name: value}).encode(), "nonfinite")


def test_values_at_the_bounds_are_accepted() -> None:
    t = make_transitions()
    obs = np.array(t.obs, np.float32)
    obs.flat[0], obs.flat[1] = wire.MAX_VALUE, -wire.MAX_VALUE
    action = np.array(t.action, np.float32)
    action.flat[0], action.flat[1] = 1.0, -1.0
    got = wire.decode_transitions(dataclasses.replace(t, obs=obs, action=action).encode(), **KW)
    np.testing.assert_array_equal(got.obs, obs)
    np.testing.assert_array_equal(got.action, action)


def test_nonfinite_scalars_in_eval() -> None:
    e = wire.Eval(RUN, 5, 1, 50, {"reach-v3": 0.5}, {"reach-v3": math.nan}, 0.5, 1.0)
    with pytest.raises(WireError) as info:
        wire.decode_eval(e.encode())
    assert info.value.reason == "nonfinite"


def test_unknown_task_and_key_mismatch() -> None:
    reject(make_transitions(task=TASKS).encode(), "unknown_task", key_task=TASKS)
    reject(make_transitions(task=2).encode(), "key_mismatch")
    reject(make_transitions().encode(), "key_mismatch", run="other")
    assert wire.decode_transitions(make_transitions(task=2).encode(), **{**KW, "key_task": None})


def test_the_first_failing_check_in_the_documented_order_names_the_reason() -> None:
    """docs/protocol.md: too_large (bytes), decode, version, kind, too_large (rows), field,
    unknown_task, key_mismatch, then the arrays."""
    reject(b"\xc1" * (wire.MAX_TRANSITIONS_BYTES + 1), "too_large")  # before decode
    m = {**body(), "v": 2}
    m["obs"]["shape"] = [wire.MAX_CHUNK + 1, OBS]
    reject(pack(m), "version")  # before the rows
    m = {**body(), "actor": "bad/id"}
    m["obs"]["shape"] = [wire.MAX_CHUNK + 1, OBS]
    reject(pack(m), "too_large")  # before field
    m = {k: v for k, v in body().items() if k != "run"}
    reject(pack({**m, "task": TASKS + 5}), "field", key_task=TASKS + 5)  # before unknown_task
    reject(pack({**body(), "seq": -1, "task": 2}), "field")  # before key_mismatch
    reject(pack({**body(), "task": TASKS}), "unknown_task", key_task=2)  # before key_mismatch
    m = body()
    m["reward"]["dtype"] = "float64"
    reject(pack({**m, "task": 2}), "key_mismatch")  # before the arrays
    reject(pack({**m, "run": "other"}), "key_mismatch", run=RUN)
    m = body()
    del m["reward"]
    m["obs"]["dtype"] = "int64"
    reject(pack(m), "dtype")  # the arrays in order, obs first


def test_control_acks_round_trip_and_an_actor_reads_its_own_only() -> None:
    c = wire.Control(RUN, "run", (10, 20, 30), received=(1, 2, 3),
                     acks={"actor-1": {0: (4, 7), 2: (0, 2**63 - 1)}, "actor-2": {1: (9, 1)},
                           "actor-3": {}})
    assert wire.decode_control(c.encode(), num_tasks=3) == c
    assert _map(c)["acks"] == {"actor-1": [0, 4, 7, 2, 0, 2**63 - 1], "actor-2": [1, 9, 1],
                               "actor-3": []}
    own = wire.decode_control(c.encode(), actor="actor-1")
    assert own.acks == {"actor-1": {0: (4, 7), 2: (0, 2**63 - 1)}}
    assert wire.decode_control(c.encode(), actor="actor-9").acks == {}  # acks, none of its
    assert wire.decode_control(wire.Control(RUN, "run", (1,)).encode()).acks is None
    # another actor's malformed entry does not cost an actor its control message
    body = {**_map(c), "acks": {"actor-1": [0, 4, 7], "actor-2": [7]}}
    assert wire.decode_control(pack(body), actor="actor-1").acks == {"actor-1": {0: (4, 7)}}
    _control_refused(pack(body), "field")
    with pytest.raises(ValueError, match="no allowance"):
        wire.Control(RUN, "run", (1, 2), acks={"a": {2: (0, 1)}}).encode()
    with pytest.raises(ValueError):
        wire.Control(RUN, "run", (1, 2), acks={"bad id": {0: (0, 1)}}).encode()


def test_a_chunks_epoch_is_optional_and_round_trips() -> None:
    plain = make_transitions()
    assert "epoch" not in _map(plain) and wire.decode_transitions(plain.encode(), **KW).epoch == 0
    t = dataclasses.replace(plain, epoch=2**63 - 1)
    assert wire.decode_transitions(t.encode(), **KW).epoch == 2**63 - 1
    reject(pack({**_map(plain), "epoch": -1}), "field")
    reject(pack({**_map(plain), "epoch": "1"}), "field")
    err = reject(pack({**_map(t), "reward": None}), "field")  # refused past its header:
    assert err.stream == (t.actor, t.task, t.seq, t.epoch)  # its stream is named for the ack


@pytest.mark.parametrize("acks", [
    [], {"a": [0, 1]}, {"a": [0, -1, 1]}, {"a": [0, 1.0, 1]}, {"a": [0, True, 1]},
    {"a": [2, 0, 1]}, {"a": [0, 1, 1, 0, 2, 1]}, {"a": {"0": 1}}, {"bad id": [0, 1, 1]},
    {"a": "0,1,1"},
])
def test_malformed_acks_are_refused(acks) -> None:
    body = {**_map(wire.Control(RUN, "run", (1, 2))), "acks": acks}
    _control_refused(pack(body), "field")
    _control_refused(pack(body), "field", actor="a")  # its own entry is checked, and the keys


def _control_refused(payload: bytes, reason: str, **kw: Any) -> None:
    with pytest.raises(WireError) as info:
        wire.decode_control(payload, **kw)
    assert info.value.reason == reason, info.value


def test_goal_presence_must_match() -> None:
    reject(make_transitions(goal=True).encode(), "field")
    reject(make_transitions().encode(), "field", goal_dim=3)
    reject(make_transitions(goal=True).encode(), "shape", goal_dim=4)


def test_small_message_rejections() -> None:
    c = wire.Control(RUN, "run", [1, 2])
    cases = [
        (lambda: wire.decode_control(c.encode(), num_tasks=3), "shape"),
        (lambda: wire.decode_control(pack({**_map(c), "state": "pause"})), "field"),
        (lambda: wire.decode_control(pack({**_map(c), "allowance": [1, -1]})), "field"),
        (lambda: wire.decode_control(c.encode(), run="other"), "key_mismatch"),
        (lambda: wire.decode_control(pack({**_map(c), "received": [1]})), "shape"),
        (lambda: wire.decode_control(pack({**_map(c), "received": []})), "shape"),
        (lambda: wire.decode_control(pack({**_map(c), "allowance": [0] * (wire.MAX_TASKS + 1),
                                           "received": None})), "too_large"),
        (lambda: wire.decode_control(pack({**_map(c), "x" * 257: 1})), "field"),
        (lambda: wire.decode_control(pack({**_map(c), 7: 1})), "decode"),  # msgpack: str keys
        (lambda: wire.decode_eval(pack({**wire.Eval(RUN, 1, 1, 1, {}, {}, 1.0, 1.0).to_dict(),
                                        "success": {f"t{i}": 0.5 for i in
                                                    range(wire.MAX_TASKS + 1)}})), "too_large"),
        (lambda: wire.decode_assign(pack({"v": 1, "kind": "assign", "suite": "MT10",
                                          "tasks": [{"task": 0, "name": "t"}] * (
                                              wire.MAX_TASKS + 1), "obs_dim": 3, "act_dim": 1,
                                          "max_path_length": 5, "seed": 0})), "too_large"),
        (lambda: wire.decode_assign_request(pack({"v": 1, "kind": "assign_request",
                                                  "actor": "a", "slots": 0})), "field"),
        (lambda: wire.decode_eval(pack({**wire.Eval(RUN, 1, 1, 1, {"t": 1.5}, {}, 1.0, 1.0)
                                        .to_dict()})), "field"),
        (lambda: wire.decode_assign(pack({"v": 1, "kind": "assign", "suite": "MT10",
                                          "tasks": [{"task": 0}], "obs_dim": 3, "act_dim": 1,
                                          "max_path_length": 5, "seed": 0})), "field"),
    ]
    for fn, reason in cases:
        with pytest.raises(WireError) as info:
            fn()
        assert info.value.reason == reason, info.value


def _map(msg: Any) -> dict[str, Any]:
    return msgpack.unpackb(msg.encode())


def test_wire_error_vocabulary() -> None:
    assert str(WireError("shape", "x")) == "shape: x"
    assert isinstance(WireError("decode", ""), ValueError)
    with pytest.raises(ValueError):
        WireError("whatever", "x")


# ---------------------------------------------------------------------------- properties

DECODERS = [
    lambda p: wire.decode_transitions(p, **KW),
    lambda p: wire.decode_transitions(p, **KW, goal_dim=3),
    wire.decode_params, wire.decode_control, wire.decode_eval,
    wire.decode_assign_request, wire.decode_assign,
]
FIELD_NAMES = ["v", "kind", "run", "actor", "task", "seq", "policy_version", "obs", "action",
               "reward", "next_obs", "terminated", "truncated", "success", "goal", "version",
               "net", "tensors", "state", "allowance", "updates", "env_steps", "success",
               "episodes_per_task", "returns", "mean_success", "time", "slots", "suite",
               "tasks", "obs_dim", "act_dim", "max_path_length", "seed", "reason", "dtype",
               "shape", "data", "name", "goal_dim", "received", "warmup", "current"]
KINDS = ["transitions", "params", "control", "eval", "assign_request", "assign"]
scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
           | st.sampled_from([1, 0, -1, 3, N, OBS, ACT, "float32", "bool", "int64", "run"])
           | st.sampled_from(KINDS) | st.text(max_size=8) | st.binary(max_size=64))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.sampled_from(FIELD_NAMES) | st.text(max_size=4),
                                        inner, max_size=5), max_leaves=20)


def _only_wire_errors(payload: bytes) -> None:
    for decode in DECODERS:
        with contextlib.suppress(WireError):
            decode(payload)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=256))
def test_arbitrary_bytes_only_raise_wire_error(payload: bytes) -> None:
    _only_wire_errors(payload)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(FIELD_NAMES), values, max_size=12),
       st.sampled_from(KINDS), st.booleans())
def test_arbitrary_maps_only_raise_wire_error(m: dict[str, Any], kind: str, v1: bool) -> None:
    if v1:
        m = {**m, "v": 1, "kind": kind}
    _only_wire_errors(pack(m))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(FIELD_NAMES), values, st.sampled_from(["obs", "reward", "success", None]))
def test_mutated_valid_messages_only_raise_wire_error(name: str, value: Any,
                                                      inner: str | None) -> None:
    valid = [make_transitions(), make_transitions(goal=True),
             wire.Params(RUN, 1, {"kind": "mint"}, {"w": np.ones((2, 2), np.float32)}),
             wire.Control(RUN, "run", [1, 2, 3, 4]),
             wire.Eval(RUN, 1, 2, 3, {"t": 0.5}, {"t": 1.0}, 0.5, 1.0),
             wire.AssignRequest("a", 1), wire.Assign("MT10", [(0, "reach-v3")], 3, 2, 5, 0)]
    for msg in valid:
        m = msgpack.unpackb(msg.encode())
        if inner is not None and isinstance(m.get(inner), dict):
            m[inner] = {**m[inner], name: value}
        else:
            m[name] = value
        _only_wire_errors(pack(m))


def test_an_empty_array_with_dimensions_numpy_cannot_hold_is_a_wire_error():
    """``[0, 2**63]`` has no elements, so its (empty) data has the right length; numpy's reshape
    then raised a plain ValueError, which no caller expects from the wire."""
    for shape in ([0, 2**63 - 1], [0, 2**40, 2**40]):
        with pytest.raises(WireError, match="shape"):
            wire.decode_array({"dtype": "float32", "shape": shape, "data": b""})


def test_a_control_without_received_decodes_as_nothing_received():
    body = {"v": 1, "kind": "control", "run": "demo", "state": "run", "allowance": [5, 7],
            "version": 0, "updates": 0}
    assert wire.decode_control(pack(body)).received == (0, 0)
    assert wire.Control("demo", "run", [5, 7]).received == (0, 0)


def _bomb(field_bytes: bytes, prefix: dict[str, Any]) -> bytes:
    """``prefix`` packed as a map with one more field, ``field_bytes`` (raw msgpack)."""
    head = msgpack.packb(prefix)
    assert head[0] == 0x80 + len(prefix)  # a fixmap: one more entry is one more in its header
    return bytes([head[0] + 1]) + head[1:] + msgpack.packb("junk") + field_bytes


def test_payload_of_tiny_objects_is_refused_before_it_is_built() -> None:
    """An unknown field of 60 x 1,024 arrays of 1,024 empty maps (one byte each, 63 MB): built
    as Python objects it would take about 4.5 GB; the decoder counts MAX_OBJECTS headers and
    builds nothing. (A transitions payload's containers hold 1,024 entries at most: a longer
    one is refused as ``decode``.)"""
    import tracemalloc

    n = wire.MAX_TRANSITIONS_CONTAINER
    inner = b"\xdc" + n.to_bytes(2, "big") + b"\x80" * n
    middle = b"\xdc" + n.to_bytes(2, "big") + inner * n
    payload = _bomb(b"\xdc" + (60).to_bytes(2, "big") + middle * 60, body())
    assert wire.MAX_OBJECTS < len(payload) <= wire.MAX_TRANSITIONS_BYTES
    tracemalloc.start()
    try:
        assert reject(payload, "too_large")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200 * 2**20, peak  # objects of MAX_OBJECTS at most, not 4.5 GB
    long = b"\xdd" + (n + 1).to_bytes(4, "big") + b"\x80" * (n + 1)
    assert reject(_bomb(long, body()), "decode")  # a longer container: refused as it starts
    # strings count too: short ones take three bytes each, lists of them the rest
    strs = b"\xdd" + (131_072).to_bytes(4, "big") + b"\xa2ab" * 131_072
    with pytest.raises(WireError) as info:
        wire.decode_eval(_bomb(b"\x94" + strs * 4, wire.Eval(RUN, 1, 1, 1, {}, {}, 1.0, 1.0)
                               .to_dict()))
    assert info.value.reason == "too_large"


def test_unfinished_containers_count_too() -> None:
    """200 nested lists, each 131,071 ones and then the next list (26 MB, a legal params size):
    a count of the containers as they finish saw none until the innermost closed, after all
    26 M values were built (210 MB of list slots); the header walk stops after 524,288."""
    import tracemalloc

    n = 131_072
    payload = _bomb(b"".join(b"\xdd" + n.to_bytes(4, "big") + b"\x01" * (n - 1)
                             for _ in range(200)) + b"\x90",
                     msgpack.unpackb(wire.Params(RUN, 1, {}, {}).encode()))
    assert wire.MAX_OBJECTS < len(payload) <= wire.MAX_PARAMS_BYTES
    tracemalloc.start()
    try:
        with pytest.raises(WireError) as info:
            wire.decode_params(payload, run=RUN)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert info.value.reason == "too_large"
    assert peak < 20 * 2**20, peak


def test_object_walk_counts_every_msgpack_type() -> None:
    """The header walk's count equals the objects msgpack builds, for every header type
    (fixint to 64-bit ints, floats, str/bin/ext of each length field, fixext, nil, bools,
    arrays and maps of each count size)."""
    from mintrl.wire.codec import _objects_over

    scalars = [None, True, False, 0, 127, -1, -32, -33, 255, 65535, 2**31, 2**32, -200, -70_000,
               -2**40, 2**63, 1.5,
               "", "a" * 31, "a" * 255, "a" * 65535, "a" * 65536, b"", b"b" * 255, b"b" * 256,
               b"b" * 65536,
               msgpack.ExtType(1, b"")] + [msgpack.ExtType(1, b"e" * k)
                                           for k in (1, 2, 3, 4, 8, 16, 17, 255, 256, 65536)]
    obj = {"scalars": scalars, "long": [scalars] * 6 + list(range(70_000)),
           "wide": {f"k{i}": [i] for i in range(20)}, "maps": [{}] * 3}
    objects = msgpack_objects(obj)
    assert objects > 70_000 + 7 * len(scalars)
    packed = memoryview(msgpack.packb(obj))
    assert not _objects_over(packed, objects)
    assert _objects_over(packed, objects - 1)
    for cut in range(0, 4000, 3):  # a payload cut short anywhere ends the walk, no error
        assert not _objects_over(packed[:cut], objects)
    singles = memoryview(msgpack.packb([1.5, "abcdefgh"], use_single_float=True))  # float32
    assert singles[1] == 0xCA and not _objects_over(singles, 3) and _objects_over(singles, 2)
    wide = msgpack.packb({f"k{i}": i for i in range(70_000)})  # a map32
    assert not _objects_over(memoryview(wide), 140_001) and _objects_over(memoryview(wide), 140_000)


def test_largest_legal_small_messages_still_decode() -> None:
    """Every per-task field at MAX_TASKS entries stays inside the object bound."""
    names = {f"t{i}": 0.5 for i in range(wire.MAX_TASKS)}
    e = wire.Eval(RUN, 1, 1, 1, names, names, 0.5, 1.0)
    assert len(e.encode()) > wire.MAX_OBJECTS  # the bound is counted for this one
    assert wire.decode_eval(e.encode()) == e
    c = wire.Control(RUN, "run", [10**15] * wire.MAX_TASKS, received=[10**15] * wire.MAX_TASKS)
    assert len(c.encode()) > wire.MAX_OBJECTS
    assert wire.decode_control(c.encode(), num_tasks=wire.MAX_TASKS).allowance == c.allowance
    a = {"v": 1, "kind": "assign", "suite": "MT10", "obs_dim": 3, "act_dim": 1,
         "max_path_length": 5, "seed": 0,
         "tasks": [{"task": i, "name": f"task-{i}"} for i in range(wire.MAX_TASKS)]}
    assert len(wire.decode_assign(pack(a)).tasks) == wire.MAX_TASKS


# ---------------------------------------------------------------------------- each check's reason

@pytest.mark.parametrize(("bad", "reason"), [(math.nan, "nonfinite"), (2e6, "range")])
def test_a_goal_out_of_bounds_is_refused(bad: float, reason: str) -> None:
    t = make_transitions(goal=True)
    goal = np.array(t.goal, np.float32)
    goal[0, 1] = bad
    reject(dataclasses.replace(t, goal=goal).encode(), reason, goal_dim=3)


def _params_map() -> dict[str, Any]:
    p = wire.Params(RUN, 4, {"kind": "mint"}, {"W1": np.ones((2, 3), np.float32)}, env_steps=9)
    return msgpack.unpackb(p.encode())


@pytest.mark.parametrize(("change", "reason"), [
    (lambda m: m["tensors"]["W1"].update(data=np.full(6, np.nan, np.float32).tobytes()),
     "nonfinite"),
    (lambda m: m["tensors"]["W1"].update(data=np.full(6, np.inf, np.float32).tobytes()),
     "nonfinite"),
    (lambda m: m["tensors"].update({"a/b": m["tensors"]["W1"]}), "field"),
    (lambda m: m["tensors"]["W1"].update(shape=[3, 3]), "shape"),
    (lambda m: m["tensors"]["W1"].update(dtype="float64"), "dtype"),
    (lambda m: m.update(version=-1), "field"),
    (lambda m: m.update(env_steps="many"), "field"),
    (lambda m: m.update(net=[1, 2]), "field"),
    (lambda m: m.update(run="other"), "key_mismatch"),
    (lambda m: m.update(v=2), "version"),
])
def test_each_params_check_refuses_with_its_reason(change, reason: str) -> None:
    m = _params_map()
    assert wire.decode_params(pack(m), run=RUN).version == 4  # the unbroken one decodes
    change(m)
    with pytest.raises(WireError) as info:
        wire.decode_params(pack(m), run=RUN)
    assert info.value.reason == reason, info.value


def _assign_map() -> dict[str, Any]:
    return {"v": 1, "kind": "assign", "suite": "MT10", "obs_dim": 39, "act_dim": 4,
            "max_path_length": 500, "seed": 0, "goal_dim": 4, "reward_version": "v2",
            "tasks": [{"task": 0, "name": "reach-v3"}]}


@pytest.mark.parametrize(("field", "value"), [
    ("obs_dim", 0), ("obs_dim", wire.MAX_DIM + 1), ("act_dim", 0), ("goal_dim", 0),
    ("goal_dim", wire.MAX_DIM + 1), ("max_path_length", 0), ("seed", -1), ("seed", 1.5),
    ("reward_version", "v3"), ("suite", 7), ("tasks", {"task": 0}),
    ("tasks", [{"task": wire.MAX_TASKS, "name": "x"}]), ("tasks", [{"task": 0}]),
    ("tasks", [{"task": 0, "name": "x" * (wire.MAX_NAME_LEN + 1)}]), ("tasks", [7]),
])
def test_each_assign_check_refuses_with_field(field: str, value: Any) -> None:
    m = _assign_map()
    assert wire.decode_assign(pack(m)).goal_dim == 4
    m[field] = value
    with pytest.raises(WireError) as info:
        wire.decode_assign(pack(m))
    assert info.value.reason == "field", info.value
