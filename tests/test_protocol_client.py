"""A client of the learner written from docs/protocol.md alone.

It talks to a real learner subprocess with nothing but ``zenoh``, ``msgpack`` and ``numpy``: no
``mintrl`` import, so it checks that the document is enough to write an actor in another language.
Every expectation below (keys, QoS, encoding, rejection reasons) is taken from the document.
"""

import json
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from tests.procs import Service, by_task, free_port, metrics, total, wait_for

pytestmark = pytest.mark.slow

RUN = "protoclient"
TASKS = ["reach-v3", "push-v3"]
OBS_DIM, ACT_DIM = 39, 4
ACTOR = "actor-doc0001"
ROWS = 50

RECEIVED = "mintrl_transitions_received_total"
REJECTED = "mintrl_messages_rejected_total"
LOST = "mintrl_transitions_lost_total"
REPLAY = "mintrl_replay_size"


# ---------------------------------------------------------------- encoding (protocol.md section 3)

def pack(value):
    """One msgpack value; str and bin distinguished (section 3)."""
    return msgpack.packb(value, use_bin_type=True)


def array(a, dtype=None, shape=None, data=None):
    """An array map (section 3.1): dtype, shape, little-endian C-order data."""
    a = np.asarray(a)
    names = {np.dtype(np.float32): "float32", np.dtype(np.bool_): "bool", np.dtype(np.int64): "int64"}
    name = dtype or names.get(a.dtype, str(a.dtype))
    raw = np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
    return {"dtype": name, "shape": list(a.shape) if shape is None else shape,
            "data": raw if data is None else data}


def rows(n, seed=0, act_dim=ACT_DIM):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, OBS_DIM)).astype(np.float32)
    done = np.zeros(n, bool)
    return {"obs": obs,
            "action": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            "reward": rng.uniform(0, 1, n).astype(np.float32),
            "next_obs": obs + np.float32(0.01),
            "terminated": done, "truncated": done.copy(), "success": done.copy()}


def chunk(task, seq, n=ROWS, *, run=RUN, actor=ACTOR, seed=None, arrays=None, **fields):
    """A ``transitions`` message (section 4.1) as a dict; ``fields`` override or add top-level keys."""
    data = rows(n, seed=abs(seq) if seed is None else seed)
    data.update(arrays or {})
    msg = {"v": 1, "kind": "transitions", "run": run, "actor": actor, "task": task, "seq": seq,
           "policy_version": 0}
    msg.update({k: v if isinstance(v, dict) else array(v) for k, v in data.items()})
    msg.update(fields)
    return msg


def transitions_key(task):
    return f"mintrl/{RUN}/transitions/{task}"


# ---------------------------------------------------------------- transport (protocol.md sections 1, 2, 5)

class DocClient:
    def __init__(self, endpoint):
        # section 1: client mode, connect to the learner, multicast scouting off (JSON is JSON5)
        conf = {"mode": "client", "connect": {"endpoints": [endpoint], "timeout_ms": 10000},
                "scouting": {"multicast": {"enabled": False}}}
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        self.token = self.session.liveliness().declare_token(f"mintrl/{RUN}/alive/actor/{ACTOR}")
        self.pubs = {}

    def assign(self, slots=2, current=()):
        req = pack({"v": 1, "kind": "assign_request", "actor": ACTOR, "slots": slots,
                    "current": list(current)})
        replies = self.session.get(f"mintrl/{RUN}/assign", payload=req, target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)
        return [msgpack.unpackb(r.ok.payload.to_bytes(), raw=False) for r in replies if r.ok is not None]

    def put(self, key, payload):
        if key not in self.pubs:
            self.pubs[key] = self.session.declare_publisher(
                key, reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.BLOCK)
        self.pubs[key].put(payload if isinstance(payload, bytes) else pack(payload))

    def close(self):
        for p in self.pubs.values():
            p.undeclare()
        self.token.undeclare()
        self.session.close()


# ---------------------------------------------------------------- the malformed messages (section 6)

def _float64_obs():
    return {"obs": rows(ROWS)["obs"].astype(np.float64)}


def _nan_obs():
    obs = rows(ROWS)["obs"]
    obs[3, 5] = np.nan
    return {"obs": obs}


def _inf_reward():
    reward = rows(ROWS)["reward"]
    reward[7] = np.inf
    return {"reward": reward}


def _short_data():
    """Every array's shape claims 100 rows, the data holds 50 (within the row limit)."""
    r = rows(ROWS)
    return {k: array(v, shape=[100, *v.shape[1:]]) for k, v in r.items()}


def malformed(next_seq):
    """(what, key task, payload, expected reason). Chunks carry the actor's next valid seq so a
    rejected chunk that leaked into the seq state would make the next valid chunk a duplicate."""
    s = next_seq
    no_reward = chunk(0, s)
    del no_reward["reward"]
    return [
        ("garbage bytes", 0, b"\xc1\xc1 not msgpack \xc1", "decode"),
        ("msgpack non-map", 0, pack([1, "transitions", 0]), "decode"),
        ("trailing bytes", 0, pack(chunk(0, s)) + b"\x00", "decode"),
        ("v = 2", 0, chunk(0, s, v=2), "version"),
        ("v = true (a bool, not the integer 1)", 0, chunk(0, s, v=True), "version"),
        ("wrong kind", 0, chunk(0, s, kind="params"), "kind"),
        ("missing reward", 0, no_reward, "field"),
        ("negative seq", 0, chunk(0, -1), "field"),
        ("goal in a run without goals", 0,
         chunk(0, s, arrays={"goal": np.zeros((ROWS, 3), np.float32)}), "field"),
        ("obs float64", 0, chunk(0, s, arrays=_float64_obs()), "dtype"),
        ("obs [n, 38]", 0, chunk(0, s, arrays={"obs": rows(ROWS)["obs"][:, :38]}), "shape"),
        ("reward n-1", 0, chunk(0, s, arrays={"reward": rows(ROWS)["reward"][:-1]}), "shape"),
        ("data shorter than shape", 0, chunk(0, s, arrays=_short_data()), "shape"),
        ("n = 0", 0, chunk(0, s, n=0), "shape"),
        ("NaN in obs", 0, chunk(0, s, arrays=_nan_obs()), "nonfinite"),
        ("+inf in reward", 0, chunk(0, s, arrays=_inf_reward()), "nonfinite"),
        ("task 7", 7, chunk(7, 0), "unknown_task"),
        ("payload task 0 on key 1", 1, chunk(0, s), "key_mismatch"),
        ("wrong run in payload", 0, chunk(0, s, run="otherrun"), "key_mismatch"),
        ("n = 10001", 0, chunk(0, s, n=10001), "too_large"),
        # section 6 names two seq reasons, ``duplicate``/``stale``, without saying which is which;
        # the learner counts both as ``duplicate`` (it never emits ``stale``)
        ("duplicate seq (== last)", 0, chunk(0, s - 1), "duplicate"),
        ("older seq (< last)", 0, chunk(0, s - 2), "duplicate"),
    ]


def _bool_byte_2():
    success = np.zeros(ROWS, np.uint8)
    success[4] = 2
    return {"success": array(success, dtype="bool")}


def _far_too_many_rows():
    """Shapes claim 20000 rows (over the limit), the data holds 50."""
    r = rows(ROWS)
    return {k: array(v, shape=[20000, *v.shape[1:]]) for k, v in r.items()}


def _data_as_str():
    obs = array(rows(ROWS)["obs"])
    obs["data"] = "x" * len(obs["data"])
    return {"obs": obs}


def probes(s):
    """Cases the document leaves open or contradicts itself on: (what, key, payload, allowed reasons)."""
    return [
        # section 6 lists "bool bytes" under both ``field`` and ``dtype``
        ("bool byte 2", transitions_key(0), chunk(0, s, arrays=_bool_byte_2()), {"field", "dtype"}),
        # n > 10000 (too_large) and data length != product(shape) * itemsize (shape) at once
        ("shape says 20000 rows, data 50", transitions_key(0), chunk(0, s, arrays=_far_too_many_rows()),
         {"too_large", "shape"}),
        # a str where bin is required: "wrong type" is ``field``
        ("data as str", transitions_key(0), chunk(0, s, arrays=_data_as_str()), {"field"}),
        # section 2: no leading zeros; section 6: a malformed key is ``key_mismatch``
        ("key transitions/01", f"mintrl/{RUN}/transitions/01", chunk(1, 20), {"key_mismatch"}),
    ]


# ---------------------------------------------------------------- metrics

def reasons(samples):
    return {dict(k).get("reason"): v for k, v in samples.get(REJECTED, {}).items()}


def counts_are(mport, name, expected):
    got = by_task(metrics(mport), name)
    return got if all(got.get(t, 0) == v for t, v in expected.items()) else None


def wait_counts(mport, expected, learner, timeout=20):
    wait_for(lambda: counts_are(mport, RECEIVED, expected), timeout, f"received {expected}", [learner], 0.1)
    wait_for(lambda: counts_are(mport, REPLAY, expected), timeout, f"replay {expected}", [learner], 0.1)


# ---------------------------------------------------------------- the test

def check_assign(client):
    replies = wait_for(client.assign, 15, "an assign reply", interval=0.5)
    assert len(replies) == 1, replies
    a = replies[0]
    assert a["v"] == 1 and a["kind"] == "assign", a
    assert isinstance(a["suite"], str)
    assert (a["obs_dim"], a["act_dim"]) == (OBS_DIM, ACT_DIM), a
    assert isinstance(a["max_path_length"], int) and a["max_path_length"] >= 1
    assert isinstance(a["seed"], int) and a["seed"] >= 0
    assert "goal_dim" not in a
    names = {t["task"]: t["name"] for t in a["tasks"]}
    assert names == dict(enumerate(TASKS)), a
    return a


def send_valid(client, mport, learner):
    """3 chunks of task 0 (seq 0, 1, 2) and 2 of task 1 (first seq 10: any first value is allowed)."""
    for seq in range(3):
        client.put(transitions_key(0), chunk(0, seq))
    for seq in (10, 11):
        client.put(transitions_key(1), chunk(1, seq))
    expected = {TASKS[0]: 3 * ROWS, TASKS[1]: 2 * ROWS}
    wait_counts(mport, expected, learner)
    return expected


def send_malformed(client, mport, learner, cases):
    before = reasons(metrics(mport))
    for _what, key_task, payload, _reason in cases:
        client.put(transitions_key(key_task), payload)
    want = {}
    for *_, reason in cases:
        want[reason] = want.get(reason, 0) + 1
    n0 = sum(before.values())
    wait_for(lambda: total(metrics(mport), REJECTED) >= n0 + len(cases), 20,
             f"{len(cases)} rejections", [learner], 0.1)
    time.sleep(0.3)  # anything counted late or twice shows up now
    after = reasons(metrics(mport))
    got = {r: after.get(r, 0) - before.get(r, 0) for r in set(after) | set(want)}
    got = {r: v for r, v in got.items() if v}
    assert got == want, f"per-reason rejections: got {got}, documented {want}\n{learner.tail()}"


def probe(client, mport, learner, key, payload):
    """Send one message that must be rejected; the reason it was counted under."""
    before = reasons(metrics(mport))
    client.put(key, payload)
    wait_for(lambda: total(metrics(mport), REJECTED) == sum(before.values()) + 1, 10,
             f"rejection of a probe on {key}", [learner], 0.1)
    after = reasons(metrics(mport))
    (reason,) = [r for r in after if after[r] != before.get(r, 0)]
    return reason


def run_probes(client, mport, learner, next_seq):
    seen = {}
    for what, key, payload, allowed in probes(next_seq):
        seen[what] = probe(client, mport, learner, key, payload)
        assert seen[what] in allowed, f"{what}: counted as {seen[what]!r}, doc allows {allowed}"
    print(f"\nprobe reasons: {seen}")


def doc_vector(name):
    """The hex bytes under ``<!-- vector: name -->`` in docs/protocol.md."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    block = text.split(f"<!-- vector: {name} -->", 1)[1].split("```")[1]
    return bytes.fromhex(block)


def test_encoder_matches_doc_vectors():
    """This client's encoder reproduces the document's worked examples byte for byte."""
    example = pack(array(np.array([[1.0, -2.5]], np.float32)))
    assert example == bytes.fromhex("83 a5 64 74 79 70 65 a7 66 6c 6f 61 74 33 32 a5 73 68 61 70 65"
                                    " 92 01 02 a4 64 61 74 61 c4 08 00 00 80 3f 00 00 20 c0")
    assert len(example) == 39
    f32 = np.float32
    one_row = {"v": 1, "kind": "transitions", "run": "demo", "actor": "a1", "task": 1, "seq": 0,
               "policy_version": 3, "obs": array(np.array([[0.5, -1.0]], f32)),
               "action": array(np.array([[0.25]], f32)), "reward": array(np.array([1.5], f32)),
               "next_obs": array(np.array([[0.75, -1.0]], f32)),
               "terminated": array(np.array([False])), "truncated": array(np.array([False])),
               "success": array(np.array([True]))}
    assert pack(one_row) == doc_vector("transitions")
    assert len(doc_vector("transitions")) == 353
    control = {"v": 1, "kind": "control", "run": "demo", "state": "run", "allowance": [1000, 0],
               "version": 3, "updates": 250, "warmup": 0, "received": [0, 0]}
    assert pack(control) == doc_vector("control")
    assert len(doc_vector("control")) == 90


def test_doc_only_client(tmp_path):
    t0 = time.monotonic()
    port, mport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    learner = Service("learner", ["--run", RUN, "--suite", "custom", "--tasks", ",".join(TASKS),
                                  "--method", "mint", "--listen", endpoint, "--metrics-port", mport,
                                  "--runs-dir", tmp_path, "--hidden", 32, "--depth", 1,
                                  "--batch-per-task", 8, "--warmup-steps", 100000,
                                  "--checkpoint-minutes", 0], tmp_path).start()
    client = None
    try:
        wait_for(lambda: metrics(mport), 120, "learner metrics", [learner], 0.2)
        t_up = time.monotonic()
        client = DocClient(endpoint)
        time.sleep(1.0)
        check_assign(client)

        expected = send_valid(client, mport, learner)
        t_valid = time.monotonic()

        send_malformed(client, mport, learner, malformed(next_seq=3))
        run_probes(client, mport, learner, next_seq=3)
        t_bad = time.monotonic()

        assert learner.alive(), learner.tail()
        assert counts_are(mport, RECEIVED, expected), by_task(metrics(mport), RECEIVED)
        assert counts_are(mport, REPLAY, expected), by_task(metrics(mport), REPLAY)
        assert total(metrics(mport), LOST) == 0, metrics(mport).get(LOST)

        # the service keeps working: the next seq is accepted
        client.put(transitions_key(0), chunk(0, 3))
        expected[TASKS[0]] += ROWS
        wait_counts(mport, expected, learner)

        # a seq gap (4 skipped): the chunk is stored, the gap counted as lost transitions
        client.put(transitions_key(0), chunk(0, 5, n=20))
        expected[TASKS[0]] += 20
        wait_counts(mport, expected, learner)
        lost = wait_for(lambda: by_task(metrics(mport), LOST).get(TASKS[0]), 5, "lost transitions",
                        [learner], 0.1)
        print(f"\nlost after skipping one seq (chunks of {ROWS}, then 20 rows): {lost}")
        # the learner counts the missing seqs (chunks), not rows; the doc only says "counts gaps as
        # lost transitions"
        assert lost == 1, lost
        assert by_task(metrics(mport), LOST).get(TASKS[1], 0) == 0

        # section 8: unknown fields are ignored, the chunk is accepted
        client.put(transitions_key(1), chunk(1, 12, extra_field={"anything": [1, 2]}, note="hi"))
        expected[TASKS[1]] += ROWS
        wait_counts(mport, expected, learner)
        assert learner.alive(), learner.tail()
        t_end = time.monotonic()
        print(f"timings: learner up {t_up - t0:.1f}s, valid accepted {t_valid - t_up:.1f}s, "
              f"malformed rejected {t_bad - t_valid:.1f}s, rest {t_end - t_bad:.1f}s")
    finally:
        if client is not None:
            client.close()
        rc = learner.stop()
        print(f"learner exit code {rc}")
