"""Hostile input to the learner's ingest: arbitrary bytes and structurally valid but wrong
messages never raise out of ingest, never change replay, and are counted by reason."""

import threading

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mintrl import wire
from mintrl.metrics import LearnerMetrics
from mintrl.replay import ReplaySpec, TaskReplay
from services.learner.ingest import Ingest
from tests.helpers import msgpack_objects

RUN = "fuzz"
N_TASKS, OBS, ACT = 3, 5, 2
FUZZ = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _ingest():
    replay = TaskReplay(ReplaySpec(num_tasks=N_TASKS, capacity=50, obs_dim=OBS, act_dim=ACT))
    return Ingest(RUN, ["a", "b", "c"], replay, threading.Lock(), LearnerMetrics(), lambda: 0)


def _valid_map(n=4, task=1, seq=0):
    def arr(dtype, shape, fill=0):
        a = np.full(shape, fill, dtype=dtype)
        return {"dtype": np.dtype(dtype).name, "shape": list(shape), "data": a.tobytes()}

    return {"v": 1, "kind": "transitions", "run": RUN, "actor": "f", "task": task, "seq": seq,
            "policy_version": 0, "obs": arr("float32", (n, OBS)),
            "action": arr("float32", (n, ACT)), "reward": arr("float32", (n,)),
            "next_obs": arr("float32", (n, OBS)), "terminated": arr("bool", (n,)),
            "truncated": arr("bool", (n,)), "success": arr("bool", (n,))}


def _assert_untouched(ing, snapshot):
    assert ing.received.tolist() == [0] * N_TASKS
    for k, v in ing.replay.data.items():
        np.testing.assert_array_equal(v, snapshot[k])


def _wire_reason(key, payload):
    """What the decoder itself says of the message (None: valid). Any exception but a
    WireError fails the test: ingest would turn it into a ``decode`` rejection, unseen."""
    try:
        task = wire.parse_transitions_key(RUN, key)
        wire.decode_transitions(payload, key_task=task, run=RUN, num_tasks=N_TASKS,
                                obs_dim=OBS, act_dim=ACT)
    except wire.WireError as e:
        return e.reason
    return None


KEYS = st.sampled_from([wire.transitions_key(RUN, t) for t in range(5)]
                       + ["mintrl/fuzz/transitions/x", "mintrl/other/transitions/0"])
LEAF = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(),
                 st.text(max_size=20), st.binary(max_size=64))
VALUES = st.recursive(LEAF, lambda c: st.lists(c, max_size=4)
                      | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=12)


@FUZZ
@given(KEYS, st.binary(max_size=512))
def test_arbitrary_bytes(key, payload):
    ing = _ingest()
    snap = {k: v.copy() for k, v in ing.replay.data.items()}
    assert ing.handle(key, payload) is False or key.endswith("/1")
    if not ing.received.any():
        _assert_untouched(ing, snap)
    assert set(ing.rejected) <= wire.REASONS | {"duplicate"}
    reason = _wire_reason(key, payload)
    assert ing.rejected == ({reason: 1} if reason else {})


@FUZZ
@given(st.sampled_from(sorted(_valid_map())), VALUES)
def test_valid_message_with_one_field_corrupted(field, value):
    m = _valid_map()
    m[field] = value
    ing = _ingest()
    snap = {k: v.copy() for k, v in ing.replay.data.items()}
    payload = msgpack.packb(m, use_bin_type=True)
    accepted = ing.handle(wire.transitions_key(RUN, 1), payload)
    reason = _wire_reason(wire.transitions_key(RUN, 1), payload)
    assert ing.rejected == ({reason: 1} if reason else {})
    if accepted:  # the corruption happened to be harmless (e.g. same value): one valid chunk
        assert ing.received.tolist() == [0, 4, 0]
    else:
        _assert_untouched(ing, snap)
        assert sum(ing.rejected.values()) == 1
        assert set(ing.rejected) <= wire.REASONS


@FUZZ
@given(st.integers(0, 10**12), st.integers(0, 64))
def test_claimed_shapes_never_allocate(rows, cols):
    m = _valid_map()
    m["obs"] = {"dtype": "float32", "shape": [rows, cols], "data": b"\x00" * 16}
    ing = _ingest()
    assert not ing.handle(wire.transitions_key(RUN, 1), msgpack.packb(m, use_bin_type=True))
    assert ing.received.sum() == 0


@FUZZ
@given(VALUES, st.integers(0, 64))
def test_the_header_walk_counts_what_msgpack_builds(value, cut):
    """The object bound's walk (wire.codec._objects_over) on any packed value: exactly the
    objects msgpack decodes, and no error on the same bytes cut short."""
    from mintrl.wire.codec import _objects_over

    packed = msgpack.packb(value, use_bin_type=True)
    n = msgpack_objects(msgpack.unpackb(packed, raw=False, strict_map_key=False))
    assert not _objects_over(memoryview(packed), n) and _objects_over(memoryview(packed), n - 1)
    _objects_over(memoryview(packed[:max(0, len(packed) - cut)]), n)
