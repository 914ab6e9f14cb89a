"""Transport benchmark: transitions/s from actor-like publisher processes into the learner's
ingest, and how many were lost.

This process plays the learner's receiving side exactly: a Zenoh peer listening on loopback,
subscribed to ``transitions/*`` with :class:`services.learner.ingest.Ingest` (decode, validate
every field, count ``seq`` gaps, insert into an MT10 :class:`~mintrl.replay.TaskReplay` under the
replay lock); no training runs. For each ``--publishers`` count, that many child processes
connect as Zenoh clients (as actors do) and publish ``transitions`` chunks of ``--chunk`` steps
reliably with congestion control BLOCK, as fast as they can, for ``--seconds``. Each child
encodes one chunk per task and only rewrites its ``seq`` field between puts (the bytes of a
fixed-width integer), so publishers cost little CPU and the figure is the receiving side's.

Reported per count: ``transitions_per_s`` into replay (between the first and the last chunk
received), ``sent``/``received`` transitions, ``lost`` (sent - received, and the ingest's own
seq-gap count), ``rejected``.

    mintrl bench transport --publishers 1,2,4 --seconds 10 --json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from bench.common import at_least, chunk_rows, int_list, port

RUN = "bench"
OBS_DIM, ACT_DIM, TASKS = 39, 4, 10
SEQ_MARK = 0xFFFFFFF0  # encodes as msgpack uint32: 0xce + 4 bytes, patched per message


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--publishers", default="1,2,4", type=int_list, help="publisher process counts")
    p.add_argument("--seconds", type=at_least(float, 0, above=True), default=10.0,
                   help="publishing time per count")
    p.add_argument("--chunk", type=chunk_rows, default=500, help="transitions per message")
    p.add_argument("--capacity", type=at_least(int, 1), default=100_000, help="replay capacity per task")
    p.add_argument("--port", type=port, default=7762)


def chunk_payload(actor: str, task: int, n: int, seed: int = 0) -> tuple[bytearray, int]:
    """An encoded chunk of ``n`` random transitions and the offset of its 4 ``seq`` bytes."""
    from mintrl import wire

    rng = np.random.default_rng(seed)
    msg = wire.Transitions(
        run=RUN, actor=actor, task=task, seq=SEQ_MARK, policy_version=0,
        obs=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        action=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
        reward=rng.standard_normal(n, dtype=np.float32),
        next_obs=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        terminated=np.zeros(n, bool), truncated=np.zeros(n, bool), success=np.zeros(n, bool))
    payload = bytearray(msg.encode())
    mark = b"\xa3seq\xce" + SEQ_MARK.to_bytes(4, "big")
    at = payload.find(mark)
    if at < 0 or payload.find(mark, at + 1) >= 0:
        raise RuntimeError("could not locate the seq field in the encoded chunk")
    return payload, at + 5


# ------------------------------------------------------------------------------ child process

def child(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--ident")
    p.add_argument("--task", type=int)
    p.add_argument("--chunk", type=int)
    p.add_argument("--seconds", type=float)
    p.add_argument("--connect")
    a = p.parse_args(argv)
    from mintrl import wire
    from mintrl.service_main import NO_SHM_POOL, open_client_bus

    bus = open_client_bus((a.connect,), zenoh_json5=NO_SHM_POOL)  # as actors send
    pub = bus.publisher(wire.transitions_key(RUN, a.task), block=True)
    payload, at = chunk_payload(a.ident, a.task, a.chunk, seed=a.task)
    time.sleep(1.0)  # let the subscription reach this client
    sent, end = 0, time.perf_counter() + a.seconds
    while time.perf_counter() < end:
        payload[at:at + 4] = sent.to_bytes(4, "big")
        pub.put(bytes(payload))
        sent += 1
    time.sleep(0.5)
    bus.close()
    print(json.dumps({"ident": a.ident, "messages": sent, "transitions": sent * a.chunk}))
    return 0


# ------------------------------------------------------------------------------ parent

class _Timed:
    """Wraps ``Ingest.handle``: keeps the time of the first and last accepted chunk."""

    def __init__(self, handle: Any) -> None:
        self.handle = handle
        self.first = self.last = 0.0
        self.lock = threading.Lock()

    def __call__(self, key: str, payload: bytes) -> None:
        ok = self.handle(key, payload)
        now = time.perf_counter()
        if ok:
            with self.lock:
                self.first = self.first or now
                self.last = now


def _one(n: int, args: argparse.Namespace, ingest: Any, bus: Any, endpoint: str
         ) -> dict[str, Any]:
    from mintrl import wire

    received0 = int(ingest.received.sum())
    rejected0 = sum(ingest.rejected.values())
    timed = _Timed(ingest.handle)
    sub = bus.subscribe(wire.transitions_wildcard(RUN), timed)
    procs = [subprocess.Popen(
        [sys.executable, "-m", "bench.transport", "--child", "--ident", f"pub{n}-{i}",
         "--task", str(i % TASKS), "--chunk", str(args.chunk), "--seconds", str(args.seconds),
         "--connect", endpoint], stdout=subprocess.PIPE, text=True) for i in range(n)]
    outs = [json.loads(p.communicate(timeout=args.seconds + 120)[0].strip().splitlines()[-1])
            for p in procs]
    time.sleep(0.5)
    sub.close()
    sent = sum(o["transitions"] for o in outs)
    received = int(ingest.received.sum()) - received0
    span = max(timed.last - timed.first, 1e-9)
    return {"publishers": n, "transitions_per_s": received / span, "seconds": span,
            "messages_per_s": received / args.chunk / span, "sent": sent,
            "received": received, "lost": sent - received,
            "rejected": sum(ingest.rejected.values()) - rejected0}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from mintrl.bus import BusConfig, ZenohBus
    from mintrl.envs import make_suite
    from mintrl.metrics import LearnerMetrics
    from mintrl.replay import ReplaySpec, TaskReplay
    from services.learner.ingest import Ingest

    endpoint = f"tcp/127.0.0.1:{args.port}"
    replay = TaskReplay(ReplaySpec(num_tasks=TASKS, capacity=args.capacity, obs_dim=OBS_DIM,
                                   act_dim=ACT_DIM))
    metrics = LearnerMetrics()
    ingest = Ingest(RUN, make_suite("MT10").names, replay, threading.Lock(), metrics, lambda: 0)
    bus = ZenohBus(BusConfig(mode="peer", listen=(endpoint,)))
    try:
        rows = [_one(int(n), args, ingest, bus, endpoint) for n in args.publishers]
    finally:
        bus.close()
    lost_seq = sum(s.value for m in metrics.transitions_lost.collect() for s in m.samples
                   if s.name.endswith("_total"))
    best = rows[-1]
    return {"chunk": args.chunk, "transitions_per_s": best["transitions_per_s"],
            "publishers": best["publishers"], "lost": sum(r["lost"] for r in rows),
            "lost_seq_gaps": lost_seq, "rejected": sum(r["rejected"] for r in rows),
            "replay_bytes": replay.nbytes(),
            "replay_bytes_expected": TASKS * args.capacity * replay.spec.bytes_per_transition(),
            "by_publishers": {str(r["publishers"]): r for r in rows}}


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(child(sys.argv[2:]))
    from bench.cli import main

    sys.exit(main(["transport", *sys.argv[1:]]))
